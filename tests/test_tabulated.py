"""Tabulated reliefs (vsjax._relief.Tabulated): the table against the analytic
reliefs it was made from, its visible-normal sampling, its files, and the walk.

References: the analytic Beckmann and GGX D, Lambda and G1 of `_relief.py`
(Walter et al. 2007, Heitz 2014); the visible-normal density D_v(m) = G1(v)
max(0, v.m) D(m) / v_z integrated over bins by Gauss-Legendre quadrature with the
azimuthal integral in closed form; the walk with the analytic relief (its own
tests compare it with the single-scattering model and Mitsuba).

Tolerances (measured on tables of 0.05-degree steps up to 89.9 degrees, 2026):
D within 1e-2 relative wherever D > 1e-6 D(0) (largest seen 2.1e-3, Beckmann
0.05, from linear interpolation in theta); Lambda within 2e-2 relative where
Lambda > 1e-2 (largest seen 7e-3: GGX 0.3, whose slope tail beyond 89.9 degrees
the table cannot hold) and G1 within 1e-3 absolute (largest seen 2.8e-4); sampled
normals pass a KS test on theta_m and a chi-square test on (theta_m, phi_m)
bins at p > 1e-3 (seeded); the walk agrees bin by bin within 4 combined
standard errors.
"""

import functools
import math
import os
import zlib

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import vsjax
from vsjax._relief import Tabulated

FINE = np.linspace(0.0, 89.9, 1799)  # 0.05-degree steps
RELIEFS = {"beckmann": vsjax.Beckmann, "ggx": vsjax.GGX}
ALPHAS = (0.05, 0.1, 0.3)
SURFACE_ONLY = dict(thickness=1.0, n=1.495, mu=1e-9, kappa=1.0, g=0.0)
GRID = vsjax.AngularGrid(theta_edges=tuple(float(t) for t in range(0, 91, 5)),
                         phi_edges=(0.0, 10.0, 30.0, 60.0, 90.0, 135.0, 180.0))


@functools.lru_cache(maxsize=None)
def _pair(name, alpha):
    relief = RELIEFS[name](alpha)
    return relief, Tabulated.from_relief(relief, FINE)


@pytest.mark.parametrize("alpha", ALPHAS)
@pytest.mark.parametrize("name", ["beckmann", "ggx"])
def test_table_agrees_with_the_analytic_relief(name, alpha):
    relief, tab = _pair(name, alpha)
    nu_m = jnp.asarray(np.cos(np.radians(np.linspace(0.0, 89.0, 4001))))
    d_ref, d_tab = np.asarray(relief.D(nu_m)), np.asarray(tab.D(nu_m))
    seen = d_ref > 1e-6 * d_ref[0]
    assert np.max(np.abs(d_tab[seen] / d_ref[seen] - 1)) < 1e-2
    assert np.all(d_tab >= 0)
    nu = jnp.asarray(np.linspace(1e-3, 1.0, 2000))
    lam_ref, lam_tab = np.asarray(relief.smith_lambda(nu)), np.asarray(tab.smith_lambda(nu))
    big = lam_ref > 1e-2
    assert np.max(np.abs(lam_tab[big] / lam_ref[big] - 1)) < 2e-2
    assert np.max(np.abs(np.asarray(tab.G1(nu)) - np.asarray(relief.G1(nu)))) < 1e-3
    assert float(tab.G1(jnp.asarray(1.0))) == 1.0


def _projected_mass(relief):
    """Integral of D cos(theta_m) d omega: Gauss-Legendre on 9000 cells of 0.01 degree."""
    x, w = np.polynomial.legendre.leggauss(4)
    edges = np.radians(np.linspace(0.0, 90.0, 9001))
    lo, hi = edges[:-1, None], edges[1:, None]
    t = 0.5 * (lo + hi) + 0.5 * (hi - lo) * x
    d = np.asarray(relief.D(jnp.asarray(np.cos(t))))
    return float(np.sum(2 * math.pi * d * np.cos(t) * np.sin(t) * 0.5 * (hi - lo) * w))


def test_table_is_normalised_and_alpha_is_the_rms_slope():
    theta = np.linspace(0.0, 60.0, 1201)
    beckmann = vsjax.Beckmann(0.2)
    raw = 1234.5 * np.asarray(beckmann.D(jnp.asarray(np.cos(np.radians(theta)))))
    tab = Tabulated(theta, raw)
    assert abs(_projected_mass(tab) - 1) < 1e-5
    np.testing.assert_allclose(np.asarray(tab.density), raw / 1234.5, rtol=1e-5)
    assert abs(float(tab.alpha) / 0.2 - 1) < 1e-3
    # a table that does not start at 0 is constant below its first angle
    coarse = Tabulated([2.0, 10.0, 20.0], [5.0, 2.0, 0.0])
    assert abs(_projected_mass(coarse) - 1) < 1e-5
    d = np.asarray(coarse.D(jnp.asarray(np.cos(np.radians([0.0, 1.0, 2.0, 15.0, 25.0])))))
    assert d[0] == d[1] == d[2] and d[3] > 0 and d[4] == 0


def _azimuth_integral(a, b, lo, hi):
    """Integral of max(0, a cos(phi) + b) over phi in [lo, hi] (0 <= lo <= hi <= pi, a >= 0)."""
    phi0 = np.where(b >= a, math.pi, np.arccos(np.clip(-b / np.maximum(a, 1e-300), -1, 1)))
    top = np.maximum(np.minimum(hi, phi0), lo)
    return a * (np.sin(top) - np.sin(lo)) + b * (top - lo)


def _visible_bins(relief, theta_v, n_theta_bins, phi_edges):
    """Probabilities of (theta_m, |phi_m|) bins under D_v for a view at theta_v
    (radians), theta_m bins at equal probability; returns (theta edges, probs)."""
    fine = np.linspace(0.0, 0.5 * math.pi, 4001)
    x, w = np.polynomial.legendre.leggauss(16)
    lo, hi = fine[:-1, None], fine[1:, None]
    t = 0.5 * (lo + hi) + 0.5 * (hi - lo) * x
    wt = 0.5 * (hi - lo) * w
    d = np.asarray(relief.D(jnp.asarray(np.cos(t))))
    a, b = math.sin(theta_v) * np.sin(t), math.cos(theta_v) * np.cos(t)
    g1 = float(relief.G1(jnp.asarray(math.cos(theta_v))))
    scale = 2 * g1 * d * np.sin(t) * wt / math.cos(theta_v)  # both signs of phi
    per_phi = np.stack([(scale * _azimuth_integral(a, b, p0, p1)).sum(axis=1)
                        for p0, p1 in zip(phi_edges[:-1], phi_edges[1:])], axis=1)  # (fine cells, phi bins)
    cdf = np.concatenate([[0.0], np.cumsum(per_phi.sum(axis=1))])
    assert abs(cdf[-1] - 1) < 1e-4  # D_v is normalised
    cut = np.unique(np.searchsorted(cdf, np.linspace(0, 1, n_theta_bins + 1)[1:-1] * cdf[-1]))
    cut = cut[(cut > 0) & (cut < len(fine) - 1)]
    idx = np.concatenate([[0], cut, [len(fine) - 1]])
    probs = np.stack([per_phi[i:j].sum(axis=0) for i, j in zip(idx[:-1], idx[1:])])
    return fine[idx], probs, (fine, cdf)


_sample = eqx.filter_jit(lambda relief, *args: relief.sample_visible(*args))


@pytest.mark.parametrize("view", [0.0, 30.0, 60.0, 70.0, 80.0])
@pytest.mark.parametrize("alpha", ALPHAS)
@pytest.mark.parametrize("name", ["beckmann", "ggx"])
def test_visible_normals_follow_the_analytic_density(name, alpha, view):
    relief, tab = _pair(name, alpha)
    N = 200_000
    rng = np.random.default_rng(zlib.crc32(f"{name} {alpha} {view}".encode()))
    tv = math.radians(view)
    mx, my, mz = (np.asarray(c) for c in _sample(
        tab, jnp.full(N, math.sin(tv)), jnp.zeros(N), jnp.full(N, math.cos(tv)),
        jnp.asarray(rng.random(N)), jnp.asarray(rng.random(N))))
    assert np.all(mx * math.sin(tv) + mz * math.cos(tv) >= 0)  # only visible facets
    theta_m = np.arccos(np.clip(mz, -1, 1))
    phi_m = np.abs(np.arctan2(my, mx))
    phi_edges = np.linspace(0.0, math.pi, 9)
    t_edges, probs, (fine, cdf) = _visible_bins(relief, tv, 20, phi_edges)
    ks = stats.kstest(theta_m, lambda x: np.interp(x, fine, cdf / cdf[-1]))
    assert ks.pvalue > 1e-3, ks
    counts, _, _ = np.histogram2d(theta_m, phi_m, bins=[t_edges, phi_edges])
    expected = N * probs / probs.sum()
    live = expected > 5
    assert counts[~live].sum() <= 5 + expected[~live].sum() * 2
    chi2 = float(np.sum((counts[live] - expected[live]) ** 2 / expected[live]))
    p = stats.chi2.sf(chi2, int(live.sum()) - 1)
    assert p > 1e-3, (chi2, int(live.sum()))


def test_a_new_table_of_the_same_size_does_not_recompile():
    theta = np.linspace(0.0, 80.0, 801)

    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def look(relief, v):
        m = relief.sample_visible(v, jnp.zeros_like(v), jnp.sqrt(1 - v * v), v, v)
        return m[2] + relief.G1(v)

    v = jnp.asarray(np.linspace(0.1, 0.9, 5))
    for relief in (vsjax.Beckmann(0.1), vsjax.GGX(0.3), vsjax.Beckmann(0.05)):
        look(Tabulated.from_relief(relief, theta), v)


@pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1",
                    reason="40 s: run with VSJAX_SLOW=1 (the CI budget; the next test compares the two reliefs through a plate)")
def test_walk_brdf_matches_the_analytic_relief():
    """Only the front relief reflects (kappa = 1): the BRDF with the tabulated
    Beckmann relief equals that with the analytic one (independent seeds)."""
    _, tab = _pair("beckmann", 0.3)
    photons = 50_000
    for incidence in (30.0, 70.0):
        args = dict(**SURFACE_ONLY, incidence=incidence, photons=photons, steps=50, grid=GRID)
        a = vsjax.forward(**args, front=vsjax.Rough(tab), seed=1)
        b = vsjax.forward(**args, front=vsjax.Rough(vsjax.Beckmann(0.3)), seed=2)
        assert abs(float(a.R + a.T + a.A + a.residual + a.lost) - 1) < 1e-12
        se = np.hypot(np.asarray(a.brdf_stderr), np.asarray(b.brdf_stderr))
        diff = np.abs(np.asarray(a.brdf) - np.asarray(b.brdf))
        assert np.all(diff <= 4 * se), (incidence, np.max(diff / np.where(se > 0, se, 1)))
        assert abs(float(a.R - b.R)) < 4 * math.hypot(float(a.R_stderr), float(b.R_stderr))


def test_each_face_keeps_its_own_table():
    """Front and back with different tables (of different sizes) compile, run
    in float32 and conserve energy, and a thin plate (optical thickness 0.5)
    reflects and transmits as with the analytic reliefs on each face: the back
    relief shapes the BTDF, so a face that took the other's table would show."""
    front = Tabulated.from_relief(vsjax.Beckmann(0.05), np.linspace(0.0, 30.0, 601))
    back = Tabulated.from_relief(vsjax.Beckmann(0.4), np.linspace(0.0, 85.0, 851))
    plate = dict(thickness=1.0, n=1.495, mu=2.0, kappa=0.01, g=0.5, incidence=20.0, photons=20_000,
                 grid=GRID, precision="float32")
    a = vsjax.forward(**plate, front=vsjax.Rough(front), back=vsjax.Rough(back), seed=3)
    assert float(a.lost) == 0 and float(a.A) > 0
    assert abs(float(a.R + a.T + a.A + a.residual) - 1) < 1e-5
    b = vsjax.forward(**plate, front=vsjax.Rough(vsjax.Beckmann(0.05)), back=vsjax.Rough(vsjax.Beckmann(0.4)), seed=4)
    for key in ("brdf", "btdf"):
        se = np.hypot(np.asarray(getattr(a, f"{key}_stderr")), np.asarray(getattr(b, f"{key}_stderr")))
        diff = np.abs(np.asarray(getattr(a, key)) - np.asarray(getattr(b, key)))
        assert np.all(diff <= 4 * se), (key, np.max(diff / np.where(se > 0, se, 1)))
    for key in ("R", "T"):
        se = math.hypot(float(getattr(a, f"{key}_stderr")), float(getattr(b, f"{key}_stderr")))
        assert abs(float(getattr(a, key) - getattr(b, key))) < 4 * se


def test_file_round_trip(tmp_path):
    _, tab = _pair("ggx", 0.1)
    path = tmp_path / "relief.csv"
    tab.to_file(path)
    back = Tabulated.from_file(path)
    np.testing.assert_allclose(np.asarray(back.theta_m), np.asarray(tab.theta_m), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(back.density), np.asarray(tab.density), rtol=1e-14)
    assert float(back.alpha) == pytest.approx(float(tab.alpha), rel=1e-12)
    # comments, a header, blank lines and any positive scale
    text = "# measured relief\ntheta_m_deg,density\n\n0, 10  # peak\n5,5\n# gap\n10,1\n20,0\n"
    (tmp_path / "hand.csv").write_text(text)
    hand = Tabulated.from_file(tmp_path / "hand.csv")
    np.testing.assert_allclose(hand.theta_m_deg, [0, 5, 10, 20])
    np.testing.assert_allclose(np.asarray(hand.density) / float(hand.density[0]), [1, 0.5, 0.1, 0])
    assert abs(_projected_mass(hand) - 1) < 1e-5


@pytest.mark.parametrize("text, row, problem", [
    ("0,1\n1,1\n1,0.5\n", 3, "does not increase"),
    ("0,1\n2,1\n1,0.5\n", 3, "does not increase"),
    ("0,1\n1,-0.5\n2,0\n", 2, "negative"),
    ("# only two\n0,1\n1,0.5\n", None, "need at least 3"),
    ("0,1\n1,1\n90,0\n", 3, "outside [0, 90)"),
    ("-1,1\n1,1\n2,0\n", 1, "outside [0, 90)"),
    ("0,1\n1,abc\n2,0\n", 2, "not a number"),
    ("0,1\n1,1,3\n2,0\n", 2, "expected 2"),
    ("0,1\n1,nan\n2,0\n", 2, "not finite"),
    ("0,0\n1,0\n2,0\n", None, "zero in every row"),
])
def test_malformed_files_are_named(tmp_path, text, row, problem):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        Tabulated.from_file(path)
    msg = str(info.value)
    assert str(path) in msg and problem in msg
    if row is not None:
        assert f"row {row}:" in msg


def test_bad_tables_are_rejected():
    for theta, density in (([0, 1], [1, 1]), ([0, 1, 1], [1, 1, 1]), ([0, 1, 2], [1, -1, 1]),
                           ([0, 45, 90], [1, 1, 1]), ([0, 1, 2], [0, 0, 0]), ([0, 1, 2], [1, 1])):
        with pytest.raises(ValueError):
            Tabulated(theta, density)
