"""The inverse procedure: the optimiser wrapper, the kappa profile, the Gamma
interval, round trips, resumption.

Tolerances: a fit to Monte Carlo data is limited by the MC noise of the model
and of the data; `_fit.linearized_uncertainty` turns the standard errors into
parameter standard deviations (`*_mc`), and the round trips allow 4 of them
(with the data's MC noise added in quadrature).  Plates are thin (h/mu 2-5) to
keep walks short for CI.
"""

import dataclasses
import math
import os
from types import SimpleNamespace

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

import vsjax
from vsjax import _fit
from vsjax._fit import (
    SIGNIFICANCE, FitSettings, Walked, _linearized, _profiled_points, _significantly_better, evaluate, fit_chi2, fit_wavelength,
    nelder_mead,
)
from vsjax._objective import (
    SHAPE_PHOTONS, SHAPE_STREAM, build_scene, goniometer_for, model_values, normal_btdf_rings, phi_at_kappa, profile_kappa,
    scene_tally, shape_residuals, shape_rings,
)
from vsjax._interface import Smooth
from vsjax._sweep import PROFILE_REPEATS, _interval_from_parabola, _profile_value, btdf_chi2, fit_dataset
from vsjax._synth import synthesize
from vsjax._instrument import Goniometer

PLATES = {"a": 0.2, "b": 0.3, "c": 0.5}
TRUTH = dict(mu=0.1, kappa=0.01, g=0.7, gamma=1.5)
SMALL = FitSettings(photons=2000, photons_start=500, steps=400, restarts=0, rtol=3e-3)
DATA_PHOTONS = 20_000


# --- the optimiser on functions with known minima --------------------------------

_CENTRE = jnp.asarray([0.3, -1.2, 2.0])
_HESSIAN = jnp.asarray([[4.0, 1.5, 0.0], [1.5, 2.0, 0.7], [0.0, 0.7, 1.0]])


def _quadratic(theta, args):
    d = theta - _CENTRE
    return d @ _HESSIAN @ d, jnp.zeros(())


def _rosenbrock(theta, args):
    x, y = theta[0], theta[1]
    return (1 - x) ** 2 + 100 * (y - x * x) ** 2, jnp.zeros(())


def test_nelder_mead_finds_the_minimum_of_a_coupled_quadratic():
    # guards the optimistix 0.1.0 defect: a one-array y0 gets a degenerate simplex
    theta, f, evaluations, ok = nelder_mead(_quadratic, None, np.zeros(3), 0.5, 1e-8, max_steps=2000)
    assert ok
    np.testing.assert_allclose(theta, np.asarray(_CENTRE), atol=1e-5)
    assert f < 1e-9 and evaluations > 4


def test_nelder_mead_finds_the_rosenbrock_minimum():
    theta, f, _, ok = nelder_mead(_rosenbrock, None, np.array([-1.2, 1.0]), 0.2, 1e-10, max_steps=4000)
    assert ok
    np.testing.assert_allclose(theta, [1.0, 1.0], atol=1e-4)


def test_significantly_better_needs_the_data_noise_and_the_mc_jitter():
    """chi^2 must drop by SIGNIFICANCE^2 plus SIGNIFICANCE sqrt(2) times the MC
    standard deviation of chi^2; that standard deviation, 2 sqrt(sum r^2
    sigma_mc^2 / sigma^4), is checked against the spread of chi^2 over 2e4
    draws of the MC noise (1.6 percent sampling error on a standard deviation;
    the formula drops the second-order term, 0.3 percent here)."""
    rel = np.full(24, 0.07)
    scene = SimpleNamespace(rel_uncertainty=rel, shape=None)
    base = np.linspace(-1.0, 1.0, 24) * 0.07
    no_mc = rel.copy()

    def scaled(chi2):
        return base * math.sqrt(chi2 / np.sum((base / no_mc) ** 2)), no_mc

    assert _significantly_better(scene, scaled(10.0), scaled(10.0 - SIGNIFICANCE**2 - 0.01))
    assert not _significantly_better(scene, scaled(10.0), scaled(10.0 - SIGNIFICANCE**2 + 0.01))
    # with MC noise in sigma the bar rises by the jitter of chi^2
    mc = np.full(24, 0.01)
    sigma = np.sqrt(rel**2 + mc**2)
    r = base * 3
    jitter = 2 * math.sqrt(np.sum(r**2 * mc**2 / sigma**4))
    draws = np.random.default_rng(5).normal(size=(20_000, 24)) * mc
    spread = np.std(np.sum(((r + draws) / sigma) ** 2, axis=1))
    assert abs(spread / jitter - 1) < 0.05, (spread, jitter)
    c = np.sum((r / sigma) ** 2)
    bar = SIGNIFICANCE**2 + SIGNIFICANCE * math.sqrt(2) * jitter
    lower = lambda d: r * math.sqrt((c - d) / c)  # chi^2 lower by d, jitter no larger
    assert _significantly_better(scene, (r, sigma), (lower(bar + 0.01), sigma))
    assert not _significantly_better(scene, (r, sigma), (lower(bar - 0.01), sigma))
    assert not _significantly_better(scene, (r, sigma), (None, None))  # failed walks are never better


def test_information_noise_and_a_valley_lost_in_it():
    """`_fit._information_noise` against the spread of sum a b / var over 2e4
    draws of two independent noisy derivative estimates (1.6 percent sampling
    error on a standard deviation; 3 of them allowed), and its variance
    estimate unbiased over 4000 draws (0.9 percent sampling error, measured on
    4e4 draws; 3 of them allowed).  Then `_uncertainty`: without noise the
    sigma of (J^T S^-1 J)^-1; a valley whose cross-product information is
    within INFO_MARGIN of its noise is reported at the cap and not determined
    (measured over 2000 draws: 98 percent of them, so at least 45 of 50),
    while the plain cross product claims information in 41 percent (at least
    10 of 50, 3 binomial sigma below)."""
    rng = np.random.default_rng(3)
    n = 24
    var = np.full(n, 0.007**2)
    t = np.linspace(0.0, 1.0, n)
    s = 0.005 * (1 + 0.5 * np.sin(7 * t))  # the valley's derivative, per residual
    tau = 0.03  # a secant's noise, as at the standard preset (roundtrip set 5)
    a = s + tau * rng.normal(size=(20_000, n))
    b = s + tau * rng.normal(size=(20_000, n))
    spread = np.std(np.sum(a * b / var, axis=1))
    exact = math.sqrt(np.sum((2 * s**2 * tau**2 + tau**4) / var**2))
    assert abs(spread / exact - 1) < 0.05, (spread, exact)
    est = _fit._information_noise(a[:4000].T, b[:4000].T, var)
    assert abs(np.mean(est**2) / exact**2 - 1) < 0.03, (np.mean(est**2), exact**2)

    # R/R_E, T/T_E in (log mu, logit kappa, atanh g): a strong column, kappa's, and the valley
    strong, kap = 2 * t - 1, -0.5 * (1 + t**2)
    scene = SimpleNamespace(R_E=np.ones(n // 2), T_E=np.ones(n // 2), rel_uncertainty=np.full(n, 0.07), shape=None)
    mc = np.full(n // 2, 0.007)
    pinned = np.stack([20 * s, kap, strong], axis=1)  # no direction near the cap
    same = _fit._uncertainty(scene, (pinned, pinned), mc, mc, 0.1, 0.01, 0.5, 1.5)  # no noise: no margin
    cov = np.linalg.inv(pinned.T @ (pinned / var[:, None]))
    assert same["mu_mc"] == pytest.approx(0.1 * math.sqrt(cov[0, 0]), rel=1e-9)
    assert same["g_mc"] == pytest.approx(0.75 * math.sqrt(cov[2, 2]), rel=1e-9)
    exact_J = np.stack([s, kap, strong], axis=1)
    capped, lucky = 0, 0
    for _ in range(50):
        Ja, Jb = (exact_J + np.stack([tau * rng.normal(size=n), np.zeros(n), np.zeros(n)], axis=1) for _ in "ab")
        F = Ja.T @ (Jb / var[:, None])
        lucky += np.linalg.eigvalsh(0.5 * (F + F.T))[0] > 1.0  # the plain cross product: some information
        u = _fit._uncertainty(scene, (Ja, Jb), mc, mc, 0.1, 0.01, 0.5, 1.5)
        # at the cap mu's sigma is about mu x _SIGMA_CAP (the valley is mostly log mu): half of it is the bar
        capped += u["mu_mc"] > 0.1 * 0.5 * _fit._SIGMA_CAP and not u["determined"]
    assert lucky >= 10 and capped >= 45, (lucky, capped)


def test_valley_direction_profiles_kappa_and_a_refuting_scan_widens_the_valley():
    """`_valley_direction` on a Jacobian with a known mu-g valley: with kappa's
    column nearly zero (low absorption) the 3-D weakest direction is kappa's
    own, the profiled one is the valley, and its curvature is the valley's
    sum w (J u)^2.  `_valley_sigma`: a scan of Phi that agrees with the
    linearised curvature leaves it (None); a flat-floored one, or one whose
    curvature is within two of its standard deviations of zero, widens the
    valley (to sqrt(jitter / curvature), to the cap); and `_uncertainty` then
    reports mu's MC sigma at the scan's, with kappa following."""
    n = 24
    t = np.linspace(0.0, 1.0, n)
    a, e = 2 * t - 1, np.sin(9 * t)  # mu's column; the valley's leftover, orthogonal-ish
    alpha, eps = 4.0, 1e-2
    J = np.stack([a, 1e-4 * (1 + t), alpha * a + eps * e], axis=1)  # g's column nearly alpha x mu's
    scene = SimpleNamespace(R_E=np.ones(n // 2), T_E=np.ones(n // 2), rel_uncertainty=np.full(n, 0.07), shape=None,
                            weight=np.ones(n // 2))
    mc = np.full(n // 2, 0.007)
    weakest3 = _fit._uncertainty(scene, (J, J), mc, mc, 0.1, 1e-4, 0.5, 1.5)["weakest"]
    assert abs(weakest3[1]) > 0.99  # kappa's own
    d, curvature = _fit._valley_direction(scene, (J, J), mc, mc)
    expect = np.array([alpha, -1.0]) / math.hypot(alpha, 1.0)
    assert np.allclose(d, expect, atol=1e-3), d
    F = J.T @ (J / (0.07**2 + 0.007**2))
    u = np.array([d[0], -(F[1, [0, 2]] @ d) / F[1, 1], d[1]])
    assert curvature == pytest.approx(float(np.sum((J @ u) ** 2)), rel=1e-9)

    ts = np.concatenate([_fit._VALLEY_OFFSETS[0], [0.0], _fit._VALLEY_OFFSETS[1]])
    jitter = 1e-4
    assert _fit._valley_sigma(ts, 0.05 * ts**2 + 1e-3, jitter, 0.04) is None  # as steep as linearised
    assert _fit._valley_sigma(ts, 0.002 * ts**2 + 1e-3, jitter, 0.04) == pytest.approx(math.sqrt(jitter / 0.002))
    assert _fit._valley_sigma(ts, np.full(7, 1e-3), jitter, 0.04) == _fit._SIGMA_CAP  # flat: no minimum
    assert _fit._valley_sigma(ts, 0.002 * (ts - 2) ** 2, jitter, 0.04) == _fit._SIGMA_CAP  # vertex beyond the scan

    kappa = 1e-3
    J2 = np.stack([a, -0.5 * (1 + t**2), alpha * a + 0.5 * e], axis=1)  # a valley pinned to ~0.2 in total
    plain = _fit._uncertainty(scene, (J2, J2), mc, mc, 0.1, kappa, 0.5, 1.5)
    d2, _ = _fit._valley_direction(scene, (J2, J2), mc, mc)
    wide = _fit._uncertainty(scene, (J2, J2), mc, mc, 0.1, kappa, 0.5, 1.5, _fit.Valley(d2, 0.5))
    assert plain["mu_mc"] < 0.1 * 0.1  # the MC part alone pins it well
    # the scan's sigma along the valley; the linearised variance across it adds the rest (under 2 and 5 percent)
    assert wide["mu_mc"] == pytest.approx(0.1 * 0.5 * abs(d2[0]), rel=0.02)
    assert wide["g_mc"] == pytest.approx(0.75 * 0.5 * abs(d2[1]), rel=0.05) and wide["kappa_mc"] > plain["kappa_mc"]
    # the total grows by the MC part's growth (the data's part is the linearisation's)
    assert wide["mu"] ** 2 - plain["mu"] ** 2 == pytest.approx(wide["mu_mc"] ** 2 - plain["mu_mc"] ** 2, rel=1e-6)
    assert plain["determined"] and wide["determined"]  # 0.5 is under the cap
    assert not _fit._uncertainty(scene, (J2, J2), mc, mc, 0.1, kappa, 0.5, 1.5, _fit.Valley(d2, _fit._SIGMA_CAP))["determined"]


# --- a tiny dataset ---------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_data():
    """R, T and a coarse BRDF/BTDF of three thin plates, three wavelengths, seed 1."""
    truth = dict(TRUTH, mu=lambda w: 0.1 * (w / 560.0))
    gon = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
    return synthesize(
        truth, [540.0, 560.0, 580.0], PLATES, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0), btdf_incidences=(0.0, 10.0),
        photons=DATA_PHOTONS, steps=400, seed=1, precision="float32",
    )


def test_profile_kappa_is_the_minimum_over_kappa(sphere_data):
    scene = build_scene(sphere_data, 560.0, photons=2000, steps=400, gamma_fixed_hg=True)
    tally = scene_tally(scene, jnp.asarray(0.1), jnp.asarray(0.7), jnp.asarray(1.5), jnp.asarray(2000, jnp.int32))
    kappa, f = profile_kappa(scene, tally)
    grid = np.geomspace(1e-6, 0.9, 101)
    brute = np.asarray([float(phi_at_kappa(scene, tally, k)) for k in grid])
    assert float(f) <= brute.min() + 1e-12
    k_best = grid[np.argmin(brute)]
    assert abs(math.log(float(kappa) / k_best)) < 0.2


def test_configurations_have_independent_streams_and_parameters_common_ones(sphere_data):
    """Two plates of the same thickness are separate measurements: their walks
    differ (a shared MC error across configurations biased noise-free fits),
    while each configuration keeps its photons when mu changes, so a 0.01 percent
    step in mu moves R by far less than its standard error (independent walks:
    by sqrt(2) of it)."""
    ds = sphere_data.sel(plate=["a", "a"]).assign_coords(plate=["a", "a2"])
    scene = build_scene(ds, 560.0, photons=2000, steps=400, gamma_fixed_hg=True, angles=(10.0,))
    R0, se = model_values_at(scene, 0.1)
    assert R0.shape == (2,) and R0[0] != R0[1]
    assert abs(R0[0] - R0[1]) < 5 * math.sqrt(2) * se[0]
    R1, _ = model_values_at(scene, 0.10001)
    assert np.all(np.abs(R1 - R0) < 0.2 * se)


def model_values_at(scene, mu):
    tally = scene_tally(scene, jnp.asarray(mu), jnp.asarray(0.7), jnp.asarray(1.5), jnp.asarray(2000, jnp.int32))
    R, _, R_se, _ = model_values(scene, tally, jnp.asarray(0.01))
    return np.asarray(R), np.asarray(R_se)


def test_shape_rings_are_the_forward_btdf_ring_means(sphere_data):
    """The joint fit's BTDF rings (in the compiled objective) are the ring
    means of `vsjax.forward`'s normal-incidence BTDF on the same stream, plus the
    direct beam's share: the same walks, so equal to rounding."""
    scene = build_scene(sphere_data, 560.0, photons=500, steps=400, gamma_fixed_hg=True, shape_plate="a")
    mu, kappa, g = 0.1, 0.01, 0.7
    f, err = eqx.filter_jit(shape_rings)(scene, mu, g, 1.5, kappa, jnp.asarray(500, jnp.int32))
    gon = goniometer_for(sphere_data)
    e = vsjax.forward(0.2, 1.495, mu, kappa, g, 1.5, 0.0, photons=SHAPE_PHOTONS * 500, steps=400, precision="float32",
                      grid=gon.grid(), stream=SHAPE_STREAM)
    A, delta, f_E, _ = normal_btdf_rings(sphere_data, "a", 560.0, gon)
    np.testing.assert_allclose(np.asarray(f), A @ np.asarray(e.btdf, float).ravel() + delta * float(e.T_direct), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(scene.shape.f_E), f_E)
    assert np.all(np.asarray(err) > 0) and f_E.size >= 3
    # the paper's scale factor is profiled out: a rescaled measurement has the same residuals
    scaled = sphere_data.assign(BTDF=sphere_data["BTDF"] * 1.7)
    other = build_scene(scaled, 560.0, photons=500, steps=400, gamma_fixed_hg=True, shape_plate="a")
    np.testing.assert_allclose(np.asarray(shape_residuals(other.shape, f)), np.asarray(shape_residuals(scene.shape, f)),
                               rtol=1e-9, atol=1e-12)
    for bad, match in (("z", "not a plate"), (None, "normal-incidence BTDF")):
        ds = sphere_data if bad else sphere_data.drop_vars("BTDF")
        with pytest.raises(ValueError, match=match):
            build_scene(ds, 560.0, photons=500, steps=400, shape_plate=bad or "a")


def test_gamma_interval_from_a_parabola():
    grid = (1.5, 2.0, 2.5, 3.0, 3.5)
    a = 40.0
    chi2 = [a * (g - 2.3) ** 2 + 30 for g in grid]
    best, (lo, hi), determined, _ = _interval_from_parabola(grid, chi2)
    assert determined
    assert best == pytest.approx(2.3, abs=1e-9)
    assert (lo, hi) == pytest.approx((2.3 - a**-0.5, 2.3 + a**-0.5), abs=1e-9)
    # flat: the data do not pin Gamma, and the interval is the whole grid
    best, (lo, hi), determined, note = _interval_from_parabola(grid, [30.0 + 1e-3 * g for g in grid])
    assert not determined and (lo, hi) == (1.5, 3.5) and "mean cosine" in note
    # the vertex below the grid (chi^2 still falling at 1.5): not determined,
    # and the interval is what chi^2 does not exclude: 10 at 1.5, 40 at 2.0
    # (excluded, but Gamma between them is not), and beyond
    chi2 = [a * (g - 1.0) ** 2 for g in grid]
    best, (lo, hi), determined, note = _interval_from_parabola(grid, chi2)
    assert not determined and best == 1.5 and (lo, hi) == (1.5, 2.0) and "excludes Gamma outside 1.5-2" in note
    # with MC noise of 11 per value 2.0 is within 1 + 2 sqrt(2) 11 of the minimum, 2.5 is not
    assert _interval_from_parabola(grid, chi2, noise=11.0)[1] == (1.5, 2.5)
    # the same the other way round, in any grid order
    assert _interval_from_parabola(grid[::-1], [a * (g - 4.0) ** 2 for g in grid[::-1]])[1:3] == ((3.0, 3.5), False)


def test_gamma_interval_is_local_and_scaled_by_the_misfit():
    """A chi^2 that climbs steeply towards small Gamma (as the BTDF's does) is
    not a parabola over the grid: the vertex comes from the lowest point and
    its neighbours, in any grid order; with chi2_min/dof = 4.04 the interval
    is where chi^2 rises by that much (the Birge ratio)."""
    grid = (3.5, 1.5, 2.0, 3.0, 2.5)  # unsorted, as after a refinement point
    a, dof = 40.0, 10
    chi2 = [a * (g - 2.6) ** 2 + 40 + (1e4 if g < 1.75 else 0.0) for g in grid]
    best, (lo, hi), determined, note = _interval_from_parabola(grid, chi2)
    assert determined and best == pytest.approx(2.6, abs=1e-9)
    assert hi - lo == pytest.approx(2 * a**-0.5, abs=1e-9)
    best, (lo, hi), determined, note = _interval_from_parabola(grid, chi2, dof)
    assert determined and "chi2_min/dof" in note
    assert hi - lo == pytest.approx(2 * (min(chi2) / dof / a) ** 0.5, abs=1e-9)


def test_gamma_interval_accounts_for_the_profiles_noise():
    """The same chi^2 profile with MC noise of its own: noise small against the
    rise across the grid widens the interval (in quadrature, by about the
    vertex's linearized spread); noise that could flatten the parabola leaves
    Gamma undetermined (the case of the bundled PMMA's quick search: rises of
    5-30 against a noise of ~20 per value)."""
    grid = (1.5, 2.0, 2.5, 3.0, 3.5)
    a, x0 = 40.0, 2.3
    chi2 = [a * (g - x0) ** 2 + 30 for g in grid]
    _, (lo0, hi0), _, _ = _interval_from_parabola(grid, chi2)
    noise = 0.5
    best, (lo, hi), determined, note = _interval_from_parabola(grid, chi2, noise=noise)
    assert determined and "MC noise" in note and best == pytest.approx(x0, abs=1e-9)
    # the vertex x1 - slope / (2 a) through 2.0, 2.5, 3.0 (h = 0.5): sd(slope) =
    # noise / (sqrt(2) h), sd(a) = noise sqrt(6) / (2 h^2), at the vertex 2.3
    h, s = 0.5, 2 * a * (2.5 - x0)
    sd = math.hypot(noise / (math.sqrt(2) * h) / (2 * a), s / (2 * a * a) * noise * math.sqrt(6) / (2 * h * h))
    half0 = (hi0 - lo0) / 2
    assert (hi - lo) / 2 == pytest.approx(math.hypot(half0, sd), rel=0.1)
    best, (lo, hi), determined, note = _interval_from_parabola(grid, chi2, noise=20.0)
    assert not determined and (lo, hi) == (1.5, 3.5) and "MC noise" in note and "mean cosine" in note
    # the redraws are on a fixed stream: the same answer every time
    assert _interval_from_parabola(grid, chi2, noise=3.0) == _interval_from_parabola(grid, chi2, noise=3.0)


def test_profile_repeats_are_independent_streams_of_both_criteria(sphere_data):
    """The Gamma profile's noise comes from chi^2 at a fit re-evaluated on other
    streams: for the joint objective (a scene with the shape) and for the
    paper's BTDF criterion (no shape) the repeats differ from the fit's own
    value and from each other, and are reproducible."""
    fit = SimpleNamespace(mu=0.1, kappa=0.01, g=0.7, gamma=1.5)
    settings = FitSettings(photons=500, photons_start=500, steps=400)
    for shape_plate in ("a", None):
        scene = build_scene(sphere_data, 560.0, photons=500, steps=400, gamma_fixed_hg=True, shape_plate=shape_plate)
        own = fit_chi2(scene, fit, 500)[0][0] if shape_plate else btdf_chi2(
            sphere_data, "a", 560.0, fit, 1.5, settings, Smooth(), Smooth())[0]
        args = (scene, fit, 500, sphere_data, "a", 560.0, 1.5, settings, Smooth(), Smooth())
        c, reps, _ = _profile_value(*args)
        assert c == own  # the fit's own stream, as the single evaluation gives it
        assert len(set(reps + [own])) == PROFILE_REPEATS + 1 and np.all(np.isfinite(reps)), (shape_plate, own, reps)
        assert _profile_value(*args)[1] == reps


def _fake_search(monkeypatch, profile, noise=0.1, grid=(1.5, 2.0, 2.5, 3.0, 3.5), mean_cosine=0.8):
    """`search_gamma` with the inner fits replaced by a known chi^2 profile
    (and its repeats by values `noise` apart): the search's own logic alone."""
    from vsjax import _sweep

    monkeypatch.setattr(_sweep, "fit_wavelength", lambda scene, gamma, cur, settings, warm=False: SimpleNamespace(
        mu=0.1, kappa=0.01, g=0.7, gamma=gamma, mean_cosine=mean_cosine))
    monkeypatch.setattr(_sweep, "_profile_value", lambda scene, fit, *a: (
        profile(fit.gamma), [profile(fit.gamma) + d * noise for d in (-1, 0, 1)], 20))
    scene = SimpleNamespace(shape="a")
    ds = xr.Dataset({"thickness_mm": ("plate", [0.2])}, coords={"plate": ["a"]})
    gs, _ = _sweep.search_gamma(ds, 560.0, lambda g: scene, dict(mu=0.1, kappa=0.01, g=0.7), SMALL, 1.5, None, None, grid)
    return gs


def test_gamma_grid_extends_where_chi2_still_falls_at_its_end(monkeypatch):
    """A minimum below the grid (Gamma 1.3 on 1.5-3.5, as a thin plate would
    show it): chi^2 falls towards 1.5 by far more than its noise, so the grid
    grows to 1.0 and the parabola's vertex is the truth; without the extension
    the interval reaches the grid's end and Gamma is undetermined.  A fall
    within the noise does not extend it, and the extension stops at
    `GAMMA_LIMITS` and after `EXTEND_STEPS` steps."""
    from vsjax import _sweep

    gs = _fake_search(monkeypatch, lambda g: 40 * (g - 1.3) ** 2 + 30)
    assert gs.determined and gs.gamma == pytest.approx(1.3, abs=1e-9), gs
    assert 1.0 in gs.grid and min(gs.grid) == 1.0 and "extended to 1" in gs.note, gs
    monkeypatch.setattr(_sweep, "EXTEND_STEPS", 0)
    assert not _fake_search(monkeypatch, lambda g: 40 * (g - 1.3) ** 2 + 30).determined
    monkeypatch.setattr(_sweep, "EXTEND_STEPS", 2)
    # towards the high end too
    gs = _fake_search(monkeypatch, lambda g: 40 * (g - 3.7) ** 2 + 30)
    assert gs.determined and gs.gamma == pytest.approx(3.7, abs=1e-9) and max(gs.grid) == 4.0, gs
    # a fall towards the end within the noise: no extension
    gs = _fake_search(monkeypatch, lambda g: 30 - 0.1 * g, noise=1.0)
    assert sorted(gs.grid) == [1.5, 2.0, 2.5, 3.0, 3.5] and not gs.determined, gs
    # far below: two steps (1.0, 0.5, the lower limit), then it stops, undetermined
    gs = _fake_search(monkeypatch, lambda g: 40 * (g - 0.1) ** 2 + 30, mean_cosine=0.3)
    assert min(gs.grid) == _sweep.GAMMA_LIMITS[0] and len(gs.grid) == 7 and not gs.determined, gs
    # but not to a Gamma where no GHG function has the fits' mean cosine (below
    # Gamma 1 it is at most Gamma / (2 - Gamma): 1/3 at 0.5; 0.8 needs g 0.98 at 1)
    gs = _fake_search(monkeypatch, lambda g: 40 * (g - 0.1) ** 2 + 30, mean_cosine=0.8)
    assert min(gs.grid) == 1.0 and not gs.determined and "no GHG function there has the mean cosine 0.800" in gs.note, gs


def test_anchored_fit_holds_the_neighbours_g_and_follows_mu(sphere_data):
    """A sweep's warm start: from the optimum of 540 nm (here its truth), the
    anchored fit at 580 nm (mu 7.4 percent larger) keeps g and lands on the
    truth's mu within 4 MC standard deviations of mu at fixed g (from central
    differences of the walks, model and data noise together); the plain warm
    fit from the same start moves g."""
    settings = SMALL
    scene = build_scene(sphere_data, 580.0, photons=settings.photons, steps=400, gamma_fixed_hg=True)
    start = dict(mu=TRUTH["mu"] * 540.0 / 560.0, kappa=TRUTH["kappa"], g=TRUTH["g"])
    fit = fit_wavelength(scene, 1.5, start, settings, anchored=True)
    plain = fit_wavelength(scene, 1.5, start, settings, warm=True)
    assert fit.g == pytest.approx(TRUTH["g"], abs=1e-12) and fit.status == "converged", fit.stages
    # the free descent starts at the held one's optimum, whose two points it does not walk again
    assert fit.stages[1]["step"] == "g free" and fit.stages[1]["evaluations"] % 3 == 1, fit.stages
    assert abs(plain.g - TRUTH["g"]) > 1e-4, plain.stages
    mu_580 = TRUTH["mu"] * 580.0 / 560.0
    # sigma of log mu at fixed g, kappa free: the Fisher matrix of (log mu, log kappa)
    h = 0.1
    log_m = lambda mu, kappa: np.log(np.concatenate(evaluate(scene, mu, kappa, TRUTH["g"], 1.5, settings.photons)[1:3]))
    _, R, T, Rs, Ts, _, _ = evaluate(scene, mu_580, TRUTH["kappa"], TRUTH["g"], 1.5, settings.photons)
    J = np.stack([(log_m(mu_580 * math.exp(h), TRUTH["kappa"]) - log_m(mu_580 * math.exp(-h), TRUTH["kappa"])) / (2 * h),
                  (log_m(mu_580, TRUTH["kappa"] * math.exp(h)) - log_m(mu_580, TRUTH["kappa"] * math.exp(-h))) / (2 * h)], axis=1)
    eps = np.concatenate([Rs / R, Ts / T]) * math.sqrt(1 + settings.photons / DATA_PHOTONS)
    sigma = math.sqrt(np.linalg.inv(J.T @ (J / eps[:, None] ** 2))[0, 0])
    assert abs(math.log(fit.mu / mu_580)) < 4 * sigma, (fit.mu, mu_580, sigma)
    assert abs(math.log(fit.mu / start["mu"])) > 4 * sigma  # the start was not within reach already


def test_the_jacobian_at_a_walked_point_takes_its_walks_bit_for_bit(sphere_data, monkeypatch):
    """`_linearized` at a point a descent walked takes the centre's tally and
    kappa from `Walked` (eight walks instead of nine): the same values and
    Jacobians, bit for bit, as walking the centre again."""
    scene = build_scene(sphere_data, 560.0, photons=2000, steps=400, gamma_fixed_hg=True)
    theta = np.array([math.log(0.11), math.atanh(0.68)])
    walked = Walked()
    _profiled_points(scene, 1.5, 2000, theta[None], walked)
    assert list(walked) == [Walked.key(2000, theta)]
    points, walks_at = [], _fit.walks_at
    monkeypatch.setattr(_fit, "walks_at", lambda s, gm, thetas, *a, **k: points.append(len(thetas)) or walks_at(s, gm, thetas, *a, **k))
    fresh, looked_up = _linearized(scene, 1.5, 2000, theta), _linearized(scene, 1.5, 2000, theta, walked=walked)
    assert points == [9, 8]
    assert fresh[0] == looked_up[0]
    for a, b in zip((*fresh[1], *fresh[2]), (*looked_up[1], *looked_up[2])):
        np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1", reason="31 s: run with VSJAX_SLOW=1 (the CI budget; the README "
                    "test fits its example back within the reported sigma, the adding-doubling test within 4 MC sigma)")
def test_round_trip_within_the_mc_uncertainty(sphere_data):
    """Gamma fixed at the truth: the fit lands within 4 linearized MC standard
    deviations (model and data noise together) of the generating values."""
    settings = FitSettings(photons=8000, photons_start=2000, steps=400, restarts=1, rtol=2e-3)
    scene = build_scene(sphere_data, 560.0, photons=settings.photons, steps=400, gamma_fixed_hg=True)
    assert scene.measured is None  # integral values: the sphere source
    fit = fit_wavelength(scene, 1.5, None, settings)
    data_to_model = math.sqrt(1 + settings.photons / DATA_PHOTONS)
    for name in ("mu", "kappa", "g"):
        sigma = fit.uncertainty[f"{name}_mc"] * data_to_model
        assert abs(getattr(fit, name) - TRUTH[name]) < 4 * sigma, (name, getattr(fit, name), sigma)
    # the reported uncertainty with the declared 7 percent accuracy is larger
    assert fit.uncertainty["mu"] > fit.uncertainty["mu_mc"]
    assert fit.status == "converged" and np.isfinite(fit.phi)


@pytest.mark.many_walks
def test_resume_after_interruptions_in_the_gamma_search_and_between_wavelengths(sphere_data, tmp_path, monkeypatch):
    """A run interrupted inside the Gamma search (after two of its inner fits),
    resumed and interrupted again after its first wavelength, then resumed to
    the end: no finished grid value or wavelength is fitted again, and the
    result is an uninterrupted run's (the same search, the same fits)."""
    from vsjax import _sweep

    kw = dict(settings=dataclasses.replace(SMALL, photons=500, photons_start=250), central_starts=1,
              wavelengths=[560.0, 580.0], gamma_grid=(1.5, 2.5, 3.5))
    calls, stop = [], dict(at=None)
    inner = _sweep.fit_wavelength

    def counted(*a, **k):  # fit_wavelength(scene, gamma, ...), interrupted at call `stop["at"]`
        if len(calls) == stop["at"]:
            raise KeyboardInterrupt
        calls.append(a[1])
        return inner(*a, **k)

    def stop_after_first(k, nm):
        raise KeyboardInterrupt

    monkeypatch.setattr(_sweep, "fit_wavelength", counted)
    full = fit_dataset(sphere_data, out=str(tmp_path / "full.nc"), **kw)
    full_calls, out = list(calls), str(tmp_path / "part.nc")
    digest = full.attrs["settings_hash"]
    # 1. inside the search, after its first two grid values
    calls.clear()
    stop["at"] = 2
    with pytest.raises(KeyboardInterrupt):
        fit_dataset(sphere_data, out=out, **kw)
    assert calls == [1.5, 2.5]
    done, gs, pending = _sweep._load_done(out, digest)
    assert not done and gs is None and [p["gamma"] for p in pending[560.0]] == [1.5, 2.5]
    # 2. resumed: the third grid value and the 560 nm fit, then stopped
    calls.clear()
    stop["at"], log = None, []
    with pytest.raises(KeyboardInterrupt):
        fit_dataset(sphere_data, out=out, progress=log.append, on_wavelength=stop_after_first, **kw)
    assert calls == full_calls[2:4], (calls, full_calls)
    assert sum("fitted before the interruption" in m for m in log) == 2
    done, gs, pending = _sweep._load_done(out, digest)
    assert list(done) == [0] and gs is not None and not pending  # 560 nm (index 0 of 560, 580) and its search
    # 3. resumed to the end: only 580 nm
    calls.clear()
    log = []
    resumed = fit_dataset(sphere_data, out=out, progress=log.append, **kw)
    assert calls == full_calls[4:] and any("resuming: 1 of 2" in m for m in log), (calls, full_calls)
    assert resumed.attrs["gamma_search"] == full.attrs["gamma_search"]
    for k in ("mu", "kappa", "g", "gamma", "phi"):
        np.testing.assert_array_equal(resumed[k].values, full[k].values)
    assert bool(resumed["done"].all()) and _sweep.SEARCH_POINTS not in resumed.attrs


def test_resume_refuses_other_settings(sphere_data, tmp_path):
    out, tiny = str(tmp_path / "r.nc"), dataclasses.replace(SMALL, photons=500, photons_start=250)
    fit_dataset(sphere_data, gamma=1.5, settings=tiny, central_starts=1, wavelengths=[560.0], out=out)
    with pytest.raises(ValueError, match="other data or settings"):
        fit_dataset(sphere_data, gamma=2.0, settings=tiny, central_starts=1, wavelengths=[560.0], out=out)


def test_bad_fit_input_names_the_field(sphere_data):
    with pytest.raises(ValueError, match="photons"):
        FitSettings(photons=0)
    with pytest.raises(ValueError, match="method"):
        FitSettings(method="simplex")
    with pytest.raises(ValueError, match="wavelengths"):
        fit_dataset(sphere_data, gamma=1.5, wavelengths=[999.0])
    with pytest.raises(ValueError, match="angles"):
        build_scene(sphere_data, 560.0, angles=(10.0, 70.0))
    with pytest.raises(ValueError, match="gamma"):
        fit_dataset(sphere_data, gamma=-1.0)
    with pytest.raises(ValueError, match="joint_shape"):
        fit_dataset(sphere_data, gamma=1.5, joint_shape="yes")
    with pytest.raises(ValueError, match="shape_weight"):
        build_scene(sphere_data, 560.0, shape_plate="a", shape_weight=0.0)
    with pytest.raises(ValueError, match="anchored = True needs method = 'gauss-newton'"):  # refused before any walk
        fit_wavelength(build_scene(sphere_data, 560.0, photons=10, steps=10), 1.5, settings=FitSettings(method="profile"),
                       anchored=True)


# --- against an independent code: adding-doubling (iadpython) ----------------------

IAD_TRUTH = dict(mu=0.1, kappa=0.1, g=0.5)
IAD_PLATES = {"b1": 0.1, "b2": 0.2, "b4": 0.4}  # optical thicknesses 1, 2, 4


@pytest.mark.many_walks
def test_fit_of_adding_doubling_integrals():
    """Integral-only data (R, T of 3 plates x 4 angles, smooth faces, Gamma 1.5)
    computed by iadpython (tests/iad_reference.py) are fitted back to the
    generating (mu, kappa, g) within 4 linearized MC standard deviations (the
    adding-doubling values are exact to ~1e-5, so the model's MC noise is all
    there is).  With 2e4 photons that is 5-8 percent; the README's table gives
    the errors against photons (the issue's 2 percent needs ~1e5)."""
    from iad_reference import iad_rt_converged

    angles = (10.0, 20.0, 30.0, 45.0)
    R = np.full((3, 1, 4), np.nan)
    T = np.full((3, 1, 4), np.nan)
    for i, h in enumerate(IAD_PLATES.values()):
        for k, a in enumerate(angles):
            x = iad_rt_converged(1 - IAD_TRUTH["kappa"], h / IAD_TRUTH["mu"], IAD_TRUTH["g"], 1.495, a)
            R[i, 0, k], T[i, 0, k] = x["R"], x["T"]
    ds = vsjax.make_dataset(dict(IAD_PLATES), [560.0], incidence_deg=np.asarray(angles), R=R, T=T, n=1.495,
                            provenance="iadpython 0.5.3 adding-doubling")
    settings = FitSettings(photons=20_000, photons_start=4000, steps=400, restarts=0, rtol=2e-3)
    scene = build_scene(ds, 560.0, photons=settings.photons, steps=400, gamma_fixed_hg=True)
    fit = fit_wavelength(scene, 1.5, None, settings)
    for name in ("mu", "kappa", "g"):
        sigma = fit.uncertainty[f"{name}_mc"]
        assert sigma < 0.05 * IAD_TRUTH[name]  # so the test can tell a 20 percent error
        assert abs(getattr(fit, name) - IAD_TRUTH[name]) < 4 * sigma, (name, getattr(fit, name), sigma)
