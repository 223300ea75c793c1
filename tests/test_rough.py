"""Rough faces (vsjax._relief, vsjax._interface.Rough) in the walk.

References: the analytic single-scattering microfacet model (Walter et al. 2007,
separable Smith G), integrated over the exit bins in tests/microfacet_reference.py,
which is itself checked against Mitsuba 3's roughdielectric; the smooth-face
engine in the limit alpha -> 0.  Tolerances: 4 standard errors of the MC
tally plus the reference's quadrature error.
"""

import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsjax
from vsjax import _interface, _relief
from vsjax._walk import Walk, walk

import microfacet_reference as ref

# kappa = 1 and a mean free path far below the thickness: what enters is absorbed
# at once, so only the front face's relief reflects (and the light it refracts
# inward is the transmitted part, absorbed)
SURFACE_ONLY = dict(thickness=1.0, n=1.495, mu=1e-9, kappa=1.0, g=0.0)
GRID = vsjax.AngularGrid(theta_edges=tuple(float(t) for t in range(0, 91, 5)),
                         phi_edges=(0.0, 10.0, 30.0, 60.0, 90.0, 135.0, 180.0))
RELIEFS = {"beckmann": vsjax.Beckmann, "ggx": vsjax.GGX}


# cases that repeat another's claim, left to VSJAX_SLOW=1 (the 15-minute CI
# budget): the BRDF near normal incidence (30 and 60 degrees stay), and GGX's
# smooth limit (the same face code as Beckmann's; GGX's sampling keeps its
# analytic checks)
_SLOW = pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1", reason="15-20 s, a repeated claim: run with VSJAX_SLOW=1")


def _closed(e, atol=1e-9):
    total = float(e.R + e.T + e.A + e.residual + e.lost)
    assert abs(total - 1) < atol
    return e


@pytest.mark.parametrize("name", ["beckmann", "ggx"])
@pytest.mark.parametrize("incidence", [pytest.param(10.0, marks=_SLOW), 30.0, 60.0])
def test_single_scattering_brdf_matches_the_analytic_model(name, incidence):
    """A rough face over a fully absorbing interior reproduces the single-
    scattering microfacet BRDF D G F / (4 cos cos) in every bin away from
    grazing, its hemispherical integral, and the energy the model loses."""
    alpha = 0.2
    face = vsjax.Rough(RELIEFS[name](alpha), single_scattering=True)
    photons = 100_000
    e = _closed(vsjax.forward(**SURFACE_ONLY, incidence=incidence, photons=photons, steps=50, grid=GRID, front=face))
    want = ref.binned_scattering(incidence, 1.0, 1.495, alpha, name, GRID.theta_edges, GRID.phi_edges)
    theta_hi = np.asarray(GRID.theta_edges[1:])
    rows = theta_hi <= 80  # away from grazing
    mc = np.asarray(e.brdf)[rows]
    expected, err = want.reflected[rows], want.reflected_error[rows]
    # binomial standard error of each bin from the expected fraction (the MC's
    # own estimate is 0 in bins that no photon happened to reach)
    p = want.reflected_fraction[rows]
    se = np.sqrt(p * (1 - p) / photons) / want.projected_solid_angle[rows]
    bad = np.abs(mc - expected) > 4 * se + err
    assert not bad.any(), (mc[bad], expected[bad], se[bad])
    totals = ref.hemispherical_totals(incidence, 1.0, 1.495, alpha, name)
    binomial = lambda q: math.sqrt(q * (1 - q) / photons)
    assert abs(float(e.R) - totals.reflectance) < 4 * binomial(totals.reflectance) + totals.reflectance_error
    # what the model transmits is absorbed here; what it loses is `lost`
    assert abs(float(e.lost) - totals.loss) < 4 * binomial(totals.loss) + totals.transmittance_error


@pytest.mark.parametrize("name", ["beckmann", pytest.param("ggx", marks=_SLOW)])
def test_roughness_to_zero_is_the_smooth_face(name):
    """alpha -> 0 gives the smooth-face R and T of the PMMA plate, and the
    specular fraction of a bare face, within 4 combined standard errors."""
    face = vsjax.Rough(RELIEFS[name](1e-4))
    plate = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75, photons=5000)
    for incidence in (0.0, 45.0):
        rough = _closed(vsjax.forward(**plate, incidence=incidence, front=face, back=face))
        smooth = vsjax.forward(**plate, incidence=incidence)
        for key in ("R", "T"):
            se = math.hypot(float(getattr(rough, f"{key}_stderr")), float(getattr(smooth, f"{key}_stderr")))
            assert abs(float(getattr(rough, key)) - float(getattr(smooth, key))) < 4 * se
    bare = _closed(vsjax.forward(**SURFACE_ONLY, incidence=30.0, photons=20_000, front=face))
    mirror = vsjax.forward(**SURFACE_ONLY, incidence=30.0, photons=100)
    assert float(bare.R_specular) == 0  # a rough face has no mirror reflection ...
    assert abs(float(bare.R) - float(mirror.R_specular)) < 4 * float(bare.R_stderr)  # ... but the same total


def test_energy_is_conserved_with_multiple_bounces():
    """No absorption: everything that enters leaves (R + T + residual = 1 to
    rounding); a rough face alone returns all light (no `lost`)."""
    face = vsjax.Rough(vsjax.GGX(0.5))
    e = vsjax.forward(1.55, 1.495, 0.155, 0.0, 0.75, incidence=60.0, photons=4000, front=face,
                      back=vsjax.Rough(vsjax.Beckmann(0.3)))
    assert float(e.A) == 0 and float(e.lost) == 0
    assert abs(float(e.R + e.T + e.residual) - 1) < 1e-12
    bare = vsjax.forward(**SURFACE_ONLY, incidence=60.0, photons=4000, front=face)
    assert float(bare.lost) == 0 and abs(float(bare.R + bare.A) - 1) < 1e-12


def test_brdf_reciprocity():
    """f(i -> o) = f(o -> i) for the relief with its multiple bounces, in the
    plane of incidence (bins of 4 degrees), within 4 combined standard errors."""
    face = vsjax.Rough(vsjax.GGX(0.3))
    edges = tuple(float(t) for t in range(0, 89, 4))
    grid = vsjax.AngularGrid(theta_edges=edges, phi_edges=(0.0, 8.0, 172.0, 180.0))
    angles = (18.0, 42.0, 66.0)  # bin centres
    f, se = {}, {}
    for a in angles:
        e = vsjax.forward(**SURFACE_ONLY, incidence=a, photons=200_000, steps=50, grid=grid, front=face)
        f[a], se[a] = np.asarray(e.brdf), np.asarray(e.brdf_stderr)
    row = {a: edges.index(a - 2.0) for a in angles}
    checked = 0
    for i in angles:
        for o in angles:
            if i < o:
                for col in (0, 2):  # forward and backward sides of the plane
                    a, b = f[i][row[o], col], f[o][row[i], col]
                    assert abs(a - b) < 4 * math.hypot(se[i][row[o], col], se[o][row[i], col]), (i, o, col, a, b)
                    checked += 1
    assert checked == 6


def test_smooth_scene_traces_no_relief_code(monkeypatch):
    """A smooth scene compiles only smooth physics: tracing its walk never
    touches the relief sampling or the facet scattering."""

    def forbidden(*args, **kwargs):
        raise AssertionError("relief code traced in a smooth scene")

    monkeypatch.setattr(_relief.AbstractRelief, "sample_visible", forbidden)
    monkeypatch.setattr(_interface, "facet_scatter", forbidden)
    monkeypatch.setattr(vsjax._walk, "facet_scatter", forbidden)
    config = Walk(n_photons=100, n_steps=10)
    eqx.filter_make_jaxpr(walk)(config, jnp.asarray(1.0), jnp.asarray(1.5), jnp.asarray(1.0),
                                vsjax.HenyeyGreenstein(jnp.asarray(0.5)), jax.random.key(0), jnp.asarray(0.1))


def test_visible_normals_follow_the_visible_distribution():
    """Sampled facet normals have the mean of D_v(m) = G1(v) max(0, v.m) D(m) / v_z
    (Gauss-Legendre quadrature over the hemisphere), for both reliefs, at 0 and
    70 degrees, and only visible facets are drawn."""
    rng = np.random.default_rng(0)
    N = 200_000
    x, w = np.polynomial.legendre.leggauss(400)
    t = 0.25 * math.pi * (x + 1)  # theta_m in (0, pi/2)
    p = math.pi * (x + 1)  # phi_m in (0, 2 pi)
    wt = 0.25 * math.pi * w
    wp = math.pi * w
    T, P = np.meshgrid(t, p, indexing="ij")
    M = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)])
    W = np.outer(wt, wp) * np.sin(T)
    for relief in (vsjax.Beckmann(0.3), vsjax.GGX(0.3)):
        D = np.asarray(relief.D(jnp.asarray(np.cos(T))))
        for theta in (0.0, 70.0):
            v = np.array([math.sin(math.radians(theta)), 0.0, math.cos(math.radians(theta))])
            u1, u2 = jnp.asarray(rng.random(N)), jnp.asarray(rng.random(N))
            m = np.stack([np.asarray(c) for c in relief.sample_visible(
                jnp.full(N, v[0]), jnp.zeros(N), jnp.full(N, v[2]), u1, u2)])
            g1 = float(relief.G1(jnp.asarray(v[2])))
            density = g1 * np.maximum(0, np.tensordot(v, M, 1)) * D / v[2] * W
            assert abs(density.sum() - 1) < 1e-4  # D_v is normalised
            for c in (0, 2):
                want = float((M[c] * density).sum())
                assert abs(m[c].mean() - want) < 5 * m[c].std() / math.sqrt(N)
            assert np.all(m[0] * v[0] + m[2] * v[2] >= -1e-12)


def test_beckmann_visible_slope_solves_its_cdf():
    """The slope along the view solves C(p) = u C(c) (c = cot theta, see
    `Beckmann._unit_visible_slopes`), against scipy's brentq in float64 at the
    same (float-rounded) inputs, for c from 1e-3 to 1e6 and u from 1e-6 to
    1 - 1e-6.  Bounds: float64 to 1e-8 (measured 2.3e-10); float32 to the
    rounding of the CDF, which the old 12-step Newton-bisection also reached
    (99.9 percent within 8e-6, the rest within 1e-3 where the CDF is flat)."""
    from scipy.optimize import brentq
    from scipy.special import erf

    rng = np.random.default_rng(3)
    n = 2000
    c = np.exp(rng.uniform(math.log(1e-3), math.log(1e6), n))
    u = rng.uniform(1e-6, 1 - 1e-6, n)
    for dt, worst, most in ((jnp.float64, 1e-8, 1e-8), (jnp.float32, 2e-3, 2e-5)):
        nu_in, u_in = jnp.asarray(c / np.sqrt(1 + c * c), dt), jnp.asarray(u, dt)
        p, _ = eqx.filter_jit(vsjax.Beckmann(1.0)._unit_visible_slopes)(nu_in, u_in, u_in)
        nu_, u_ = np.asarray(nu_in, float), np.asarray(u_in, float)
        c_ = np.minimum(nu_ / np.maximum(np.sqrt(np.maximum(1 - nu_ * nu_, 0)), 1e-12), 1e6)
        want = []
        for ci, ui in zip(c_, u_):
            cdf = lambda p, ci=ci: 0.5 * ci * (1 + erf(p)) + math.exp(-p * p) / (2 * math.sqrt(math.pi))
            target = ui * cdf(min(ci, 6.0))
            want.append(brentq(lambda p: cdf(p) - target, -6.0, min(ci, 6.0), xtol=1e-15, rtol=1e-15))
        err = np.abs(np.asarray(p, float) - np.array(want))
        assert err.max() < worst and np.quantile(err, 0.999) < most, (dt, err.max(), np.quantile(err, 0.999))


@pytest.mark.parametrize("name", ["beckmann", "ggx"])
def test_single_scattering_btdf_from_inside_matches_the_analytic_model(name):
    """The transmitted distribution: a beam enters an empty plate through a
    smooth front at normal incidence and meets a rough back face from inside
    (n = 1.495 -> 1).  What leaves the back on the first pass is (1 - R_F)
    times the single-scattering microfacet BTDF (Walter et al. 2007, power
    transport; tests/microfacet_reference.py, itself checked against Mitsuba's
    roughdielectric).  Light the relief reflects comes back only after a second
    reflection at the front (R_F ~ 0.04 of the back's ~0.04 reflection), about
    0.2 percent of T spread over the hemisphere; the bins compared hold at least
    5 percent of the peak, where that is below 1 percent of the bin's value,
    allowed for in the tolerance."""
    alpha = 0.2
    n = 1.495
    back = vsjax.Rough(RELIEFS[name](alpha), single_scattering=True)
    photons = 200_000
    e = _closed(vsjax.forward(1e-6, n, 1e3, 0.0, 0.0, incidence=0.0, photons=photons, steps=50, grid=GRID,
                              back=back))
    r_front = float(vsjax.fresnel_r(jnp.asarray(1.0), jnp.asarray(1.0), jnp.asarray(n)))
    want = ref.binned_scattering(0.0, n, 1.0, alpha, name, GRID.theta_edges, GRID.phi_edges)
    f_ref = (1 - r_front) * want.transmitted  # azimuth-symmetric at normal incidence
    mc = np.asarray(e.btdf)
    keep = f_ref >= 0.05 * f_ref.max()
    p = ((1 - r_front) * want.transmitted_fraction)[keep]
    se = np.sqrt(p * (1 - p) / photons) / want.projected_solid_angle[keep]
    tol = 4 * se + want.transmitted_error[keep] + 0.01 * f_ref[keep]
    bad = np.abs(mc[keep] - f_ref[keep]) > tol
    assert keep.sum() >= 6 and not bad.any(), (mc[keep][bad], f_ref[keep][bad], se[bad])
