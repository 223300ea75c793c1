"""The posterior: the Chebyshev emulator, the likelihood, emcee, resumption.

Plates are thin (h/mu 2-5) and walks short, to keep CI fast.  Tolerances:
the emulator's discrepancy from walks is bounded by its own MC error and the
check walks' (each about the node walks' relative standard error), so 3 of
them; the tenfold test uses an exact model (the emulator itself as the truth)
so that the posterior's width is set by the declared noise alone.
"""

import dataclasses
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from vsjax._instrument import Goniometer
from vsjax._objective import build_scene
from vsjax._posterior import (
    Emulator, Likelihood, Prior, SampleSettings, _basis, _chebyshev, _lobatto, basis_indices, box_edges_touched, build_emulator,
    emulator_box, fit_series, from_u, halton, sample, to_u, to_x, validate_emulator, walk_points, widened,
)
from vsjax._sampling import _predictive
from vsjax._synth import Noise, add_noise, synthesize
from vsjax.report import plot_predictive

PLATES = {"a": 0.2, "b": 0.3, "c": 0.5}
TRUTH = dict(mu=0.1, kappa=0.01, g=0.7, gamma=2.0)
TINY = SampleSettings(photons=1000, steps=400, points=40, degree=3, kappa_nodes=5, kappa_degree=4, validation=8, walkers=16,
                      thin=2, chunk=100, max_steps=200, target_ess=10_000)


@pytest.fixture(scope="module")
def data():
    gon = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))
    ds = synthesize(TRUTH, [560.0], PLATES, goniometer=gon, brdf_incidences=(10.0, 20.0, 30.0, 45.0), btdf_incidences=(0.0,),
                    photons=10_000, steps=400, seed=3, precision="float32")
    return add_noise(ds, Noise(rel=0.07, scale_max=0.03, seed=1))


@pytest.fixture(scope="module")
def emulated(data):
    scene = build_scene(data, 560.0, photons=TINY.photons, steps=TINY.steps, seed=0, precision="float32")
    prior = Prior(mu=(0.06, 0.16), kappa=(1e-3, 0.05), g=(0.5, 0.85), gamma=(1.2, 3.0))
    emu = build_emulator(scene, emulator_box(prior, TRUTH), TINY, prior)
    emu, report = validate_emulator(emu, scene, prior, TINY)
    return scene, prior, emu, report


def test_series_reproduces_a_polynomial_of_its_degree():
    """Least squares on scattered points recovers a series of the basis exactly,
    and the Emulator evaluates it at the similarity coordinates of x."""
    rng = np.random.default_rng(0)
    index = basis_indices(3, 3)
    assert len(index) == 20 and index.sum(1).max() == 3
    true = rng.standard_normal((len(index), 4, 2))
    t_walk = 2 * halton(60, 3) - 1
    t_kappa = np.broadcast_to(_lobatto(6), (60, 6))
    A = _basis(t_walk, index)
    B = _chebyshev(t_kappa, 3)
    values = np.einsum("pm,pkd,mdv->pkv", A, B, true)
    np.testing.assert_allclose(fit_series(t_walk, t_kappa, values, index, 3), true, atol=1e-10)
    lo, hi = np.array([0.0, -0.5, 1.0, 1.0]), np.array([2.0, 0.9, 3.0, 3.0])
    emu = Emulator(lo=jnp.asarray(lo), hi=jnp.asarray(hi), coef=jnp.asarray(true), index=tuple(map(tuple, index.tolist())),
                   walk_dims=(0, 1, 2), model_error=jnp.zeros(2), mc_rel=jnp.zeros(2))
    u = np.array([0.5, 0.2, 2.0, 2.5])
    x = np.asarray(from_u(jnp.asarray(u)))[None]
    np.testing.assert_allclose(np.asarray(to_u(jnp.asarray(x)))[0], u, rtol=1e-12)
    tt = (2 * (u - lo) / (hi - lo) - 1)[None]
    expect = np.exp(np.einsum("pm,pd,mdv->pv", _basis(tt[:, :3], index), _chebyshev(tt[:, 3], 3), true))
    np.testing.assert_allclose(np.asarray(emu(jnp.asarray(x))), expect, rtol=1e-10)


def test_emulator_agrees_with_the_walks_within_their_mc_error(emulated):
    _, _, emu, report = emulated
    mc = np.asarray(emu.mc_rel)
    assert report["points"] == TINY.validation
    # per value: the discrepancy holds the check walks' MC error and the emulator's (smoothed) one
    assert np.all(np.array(report["per_value"]) < 3 * mc), (report["per_value"], mc)
    np.testing.assert_array_equal(np.asarray(emu.model_error), report["per_value"])


def test_bad_prior_and_settings_name_the_field():
    with pytest.raises(ValueError, match="prior mu low"):
        Prior(mu=(-1.0, 1.0), kappa=(1e-3, 0.1), g=(0.0, 0.9))
    with pytest.raises(ValueError, match="prior kappa high"):
        Prior(mu=(0.1, 1.0), kappa=(1e-3, 0.9), g=(0.0, 0.9))
    with pytest.raises(ValueError, match="prior g = \\(0.9, 0.1\\)"):
        Prior(mu=(0.1, 1.0), kappa=(1e-3, 0.1), g=(0.9, 0.1))
    with pytest.raises(ValueError, match="kappa_degree"):
        SampleSettings(kappa_nodes=5, kappa_degree=5)
    with pytest.raises(ValueError, match="points = 30 must be >= 70"):
        SampleSettings(points=30, degree=4)
    with pytest.raises(ValueError, match="walkers"):
        SampleSettings(walkers=4)
    with pytest.raises(ValueError, match="chunk = 1005 must be a multiple of thin = 10"):
        SampleSettings(chunk=1005)
    with pytest.raises(ValueError, match="nothing to sample"):
        p = Prior(mu=(0.1, 0.1), kappa=(0.01, 0.01), g=(0.7, 0.7), gamma=(2.0, 2.0))
        sample(None, None, p, TRUTH, TINY)


def test_same_seed_same_chain_and_resumed_equals_uninterrupted(emulated, tmp_path):
    scene, prior, emu, _ = emulated
    like = Likelihood.of(scene, emu, TINY.scale_max)
    full = sample(emu, like, prior, TRUTH, TINY, checkpoint=str(tmp_path / "a.npz"))
    again = sample(emu, like, prior, TRUTH, TINY, checkpoint=str(tmp_path / "b.npz"))
    chain = lambda p: np.stack([p.idata.posterior[k].values for k in ("mu", "kappa", "g", "gamma")])
    np.testing.assert_array_equal(chain(full), chain(again))
    # interrupted after the first chunk (a budget of 100 steps), then resumed with the full budget
    part = sample(emu, like, prior, TRUTH, dataclasses.replace(TINY, max_steps=100), checkpoint=str(tmp_path / "c.npz"))
    assert part.steps == 100
    resumed = sample(emu, like, prior, TRUTH, TINY, checkpoint=str(tmp_path / "c.npz"))
    assert resumed.steps == full.steps == 200
    np.testing.assert_array_equal(chain(resumed), chain(full))
    # the budget was too small to converge, and the status says so
    assert not full.converged and full.status.startswith("not converged: ESS")


def test_tenfold_less_noise_tenfold_narrower_posterior(emulated):
    """With an exact model (data = the emulator at the truth, no model error),
    the posterior's width scales with the declared noise: 0.7 and 0.07 percent."""
    scene, prior, emu, _ = emulated
    exact = emu
    E = np.asarray(exact(jnp.asarray(to_x(**{k: TRUTH[k] for k in ("mu", "kappa", "g", "gamma")})[None]))[0])
    settings = dataclasses.replace(TINY, walkers=32, chunk=1000, max_steps=3000, target_ess=400)

    def posterior(rel, scale):
        var = jnp.asarray(np.full(E.size, rel**2 + scale**2 / 3))
        like = Likelihood(E=jnp.asarray(E), var=var)
        return sample(exact, like, prior, TRUTH, settings)

    wide, narrow = posterior(0.007, 0.003), posterior(0.0007, 0.0003)

    def best_sd(p):
        X = np.stack([np.log(p.idata.posterior["mu"].values.ravel()), p.idata.posterior["g"].values.ravel(),
                      p.idata.posterior["gamma"].values.ravel(), np.log(p.idata.posterior["kappa"].values.ravel())])
        return np.sqrt(np.linalg.eigvalsh(np.cov(X)))

    ratio = best_sd(wide) / best_sd(narrow)
    # at 0.7 percent every direction is determined and the posterior near
    # Gaussian (at the paper's 7 percent it is not: the mu-g valley reaches the
    # prior's bounds), so all of them narrow tenfold, within the sampling error
    # of an ESS of 400 on a standard deviation (~5 percent each, 0.2 allowed)
    assert np.all(np.abs(ratio / 10 - 1) < 0.2), ratio
    for k in ("mu", "kappa", "g", "gamma", "mean_cosine"):
        r = wide.summary[k]["sd"] / narrow.summary[k]["sd"]
        assert abs(r / 10 - 1) < 0.2, (k, r)
    # and the truth is inside the narrow 90 percent intervals
    for k in ("mu", "kappa", "g"):
        s = narrow.summary[k]
        assert s["q05"] < TRUTH[k] < s["q95"], (k, s)


def test_emulator_box_walk_points_and_edges():
    prior = Prior(mu=(0.05, 0.5), kappa=(1e-4, 1e-2), g=(0.0, 0.97), gamma=(1.0, 4.0))
    start = dict(mu=0.15, kappa=1e-3, g=0.7, gamma=2.0)
    lo, hi = emulator_box(prior, start)
    u0 = np.asarray(to_u(jnp.asarray(to_x(**start))))
    np.testing.assert_allclose([hi[0] - u0[0], u0[0] - lo[0]], np.log(2.0), rtol=1e-12)
    np.testing.assert_allclose([hi[3] - u0[3], u0[3] - lo[3]], np.log(4.0), rtol=1e-12)
    # the mean cosines of g in [0, 0.97] and Gamma in [1, 4], widened by a tenth of the widths
    wide = widened(prior)
    np.testing.assert_allclose([wide.g[0], wide.gamma[0], wide.gamma[1]], [-0.097, 0.7, 4.3], rtol=1e-12)
    assert wide.g[1] == 0.97 and lo[1] < 0 and hi[1] > 0.99 and (lo[2], hi[2]) == (0.7, 4.3)
    # walk points: inside the box, and their (mu, g, Gamma) inside the widened prior, some beyond the prior
    u = walk_points((lo, hi), prior, 50)
    assert u.shape == (50, 4) and np.all((u[:, :3] >= lo[:3]) & (u[:, :3] <= hi[:3]))
    x = np.asarray(from_u(jnp.asarray(u)))
    plo, phi = wide.bounds()
    assert np.all((x[:, :3] >= plo[:3] - 1e-9) & (x[:, :3] <= phi[:3] + 1e-9))
    assert np.any(x[:, 2] < 1.0) and np.any(x[:, 2] > 4.0)
    emu = Emulator(lo=jnp.asarray(lo), hi=jnp.asarray(hi), coef=jnp.zeros((1, 1, 2)), index=((0, 0, 0),), walk_dims=(0, 1, 2),
                   model_error=jnp.zeros(2), mc_rel=jnp.zeros(2))
    rng = np.random.default_rng(1)
    middle = np.column_stack([rng.normal(u0[0], 0.05, 500), rng.uniform(0.3, 0.6, 500), rng.uniform(1.5, 3, 500),
                              rng.normal(u0[3], 0.1, 500)])
    x = lambda u: np.asarray(from_u(jnp.asarray(u)))
    assert box_edges_touched(emu, x(middle)) == []
    low_ltr = middle.copy()
    low_ltr[:50, 0] = lo[0] + 0.01 * (hi[0] - lo[0])
    assert box_edges_touched(emu, x(low_ltr)) == [(0, "low")]
    high_mua = middle.copy()
    high_mua[:50, 3] = hi[3] - 0.01 * (hi[3] - lo[3])
    assert box_edges_touched(emu, x(high_mua)) == [(3, "high")]


@pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1", reason="about a minute: run with VSJAX_SLOW=1 (the CI budget)")
def test_more_plates_pin_the_parameters_better():
    """What the plates buy: three plates give narrower posteriors than one
    (expected, noise-free data at the declared 7 percent)."""
    from vsjax._design import Design, compare_designs

    settings = dataclasses.replace(TINY, walkers=24, chunk=1000, max_steps=2000, target_ess=300, validation=4)
    one, three = compare_designs(TRUTH, [Design("one", {"b": 0.3}, (10.0, 30.0)),
                                         Design("three", PLATES, (10.0, 30.0))], settings, data_photons=10_000)
    for k in ("mu", "kappa", "mean_cosine"):
        assert three[k]["width90"] < one[k]["width90"], (k, one[k], three[k])


def test_the_thin_plates_btdf_shape_in_the_likelihood(data, emulated):
    """The thinnest plate (h/mu 2) with its normal-incidence BTDF rings in the
    likelihood: the emulator carries the ring means too (R and T unchanged:
    the same walks), within the MC error of walks; a ring is its bins' mean
    and as uncertain as one of them (azimuth-averaged at normal incidence);
    the ring term does not see the scale of the rings; the posteriors with
    and without the rings hold the truth of this noisy virtual sample; and
    that of Gamma, which the integrals of these plates leave wide, narrows
    with them (measured: sd 0.33 against 0.44, with the rings' 7 percent; the
    bound, 0.85 of it, lies 2.5 sampling errors of the ratio (0.04 at these
    ESS, above the measured 0.76)."""
    scene, prior, emu, _ = emulated
    shaped = build_scene(data, 560.0, photons=TINY.photons, steps=TINY.steps, seed=0, precision="float32", shape_plate="a")
    sh = shaped.shape
    rings = int(sh.f_E.shape[0])
    sel = dict(plate="a", wavelength_nm=560.0, incidence_deg=0.0)
    f = data["BTDF"].sel(sel).values
    acc = data.attrs["declared_rel_accuracy"]
    A = np.asarray(sh.ring_weights).reshape(rings, *f.shape)
    for j in range(rings):
        t = int(np.flatnonzero(A[j].sum(-1))[0])
        row = f[t][np.isfinite(f[t])]
        assert row.size == 3 and float(sh.f_E[j]) == pytest.approx(row.mean(), rel=1e-9)
        # azimuth-averaged: the ring is one value, as uncertain as its points
        assert float(sh.rel[j]) == pytest.approx(acc, rel=1e-9)

    emu_s = build_emulator(shaped, emulator_box(prior, TRUTH), TINY, prior)
    emu_s, report = validate_emulator(emu_s, shaped, prior, TINY)
    C2 = 2 * len(scene.labels)
    assert emu_s.rings == rings and emu_s.coef.shape[-1] == C2 + rings
    np.testing.assert_allclose(np.asarray(emu_s.coef)[..., :C2], np.asarray(emu.coef), rtol=1e-9, atol=1e-12)
    assert np.all(np.array(report["per_value"]) < 3 * np.asarray(emu_s.mc_rel)), (report["per_value"], emu_s.mc_rel)

    like = Likelihood.of(shaped, emu_s, TINY.scale_max)
    x = jnp.asarray(np.stack([to_x(**{k: TRUTH[k] for k in ("mu", "kappa", "g", "gamma")}), to_x(0.12, 0.01, 0.6, 3.0)]))
    m = emu_s(x)
    scaled = m.at[:, C2:].multiply(1.7)
    np.testing.assert_allclose(np.asarray(like(scaled)), np.asarray(like(m)), rtol=1e-9)
    assert float(like(m)[0]) < float(Likelihood.of(scene, emu, TINY.scale_max)(m[:, :C2])[0])  # the rings add terms

    settings = dataclasses.replace(TINY, walkers=32, chunk=1000, max_steps=2000, target_ess=300)
    plain = sample(emu, Likelihood.of(scene, emu, 0.03), prior, TRUTH, settings)
    joint = sample(emu_s, like, prior, TRUTH, settings)
    assert joint.summary["gamma"]["sd"] < 0.85 * plain.summary["gamma"]["sd"], (joint.summary["gamma"], plain.summary["gamma"])
    for post in (plain, joint):  # both hold the truth of this noisy virtual sample
        for k in ("mu", "kappa", "g", "gamma"):
            s = post.summary[k]
            assert s["q025"] < TRUTH[k] < s["q975"], (k, s)
    assert json.dumps(plain.correlation)  # serialisable
    # the predictive rings (scaled as the likelihood scales them) and their figure
    _predictive(joint, emu_s, shaped, settings)
    pp = joint.idata.posterior_predictive
    assert pp["BTDF_rings"].shape[-1] == pp["theta_deg"].size == rings and np.all(pp["BTDF_rings"].values > 0)
    assert len(plot_predictive(joint.idata).axes) == 3


def test_likelihood_errors_are_relative_to_the_true_value():
    """Values drawn as the virtual samples draw them (each the truth times a
    scale factor within 3 percent and 1 + 7 percent noise, `_synth.Noise`):
    the posterior of a common level c (flat in log c, on a grid) is
    calibrated.  Over 400 draws its mean of log c sits at the truth within 4
    standard errors, and its 90 percent interval holds the truth in 90 percent
    of them within 3 binomial sd.  Errors relative to the data instead (model /
    data - 1) pull c low by about 2 var (measured on these draws: mean log c
    -0.0102, standard error 0.0008; the interval held the truth in 82 percent)."""
    rng = np.random.default_rng(5)
    noise = Noise(rel=0.07, scale_max=0.03)
    t = np.linspace(0.05, 0.9, 24)  # the true values (any positive levels)
    var = jnp.full(t.size, noise.rel**2 + noise.scale_max**2 / 3)
    grid = np.linspace(-0.12, 0.12, 1201)  # log c; the posterior's sd is about 0.015
    model = jnp.asarray(np.exp(grid)[:, None] * t[None])
    means, inside = [], []
    for _ in range(400):
        E = t * np.array([noise.factors(rng, ()) for _ in t])
        lp = np.asarray(Likelihood(E=jnp.asarray(E), var=var)(model), float)
        p = np.exp(lp - lp.max())
        p /= p.sum()
        means.append(float(np.sum(p * grid)))
        cdf = np.cumsum(p)
        inside.append(grid[np.searchsorted(cdf, 0.05)] <= 0 <= grid[np.searchsorted(cdf, 0.95)])
    n = len(means)
    assert abs(np.mean(means)) < 4 * np.std(means) / np.sqrt(n), np.mean(means)
    assert abs(np.mean(inside) - 0.9) < 3 * np.sqrt(0.9 * 0.1 / n), np.mean(inside)


def test_intervals_tied_to_a_parameter_the_data_leave_open_are_marked_conditional():
    """A chain where mu fills its prior and kappa moves with it (as along the
    mu-g valley of thick plates): mu reads undetermined, and kappa, though
    narrower than its prior, is marked conditional on the prior's range of mu;
    g and Gamma, uncorrelated with mu, and the mean cosine made from them, are
    not marked."""
    from vsjax._posterior import summarize

    rng = np.random.default_rng(0)
    S, W = 2000, 8
    prior = Prior(mu=(0.05, 0.45), kappa=(1e-4, 1e-2), g=(0.0, 0.97), gamma=(1.0, 4.0))
    log_mu = rng.uniform(np.log(0.05), np.log(0.45), (S, W))
    chain = np.stack([log_mu, rng.normal(0.7, 0.02, (S, W)), rng.normal(2.5, 0.1, (S, W)),
                      log_mu + np.log(0.01) + rng.normal(0.0, 0.05, (S, W))], axis=-1)
    post = summarize(chain, np.zeros((S, W)), 0.3, prior, SampleSettings(thin=1, target_ess=10))
    v = {k: post.summary[k].get("verdict", "") for k in post.summary}
    assert v["mu"].startswith("undetermined"), v
    assert v["kappa"].startswith("constrained") and v["kappa"].endswith("conditional on the prior's range of mu, which the data leave open"), v
    # a log-uniform parameter's verdict says what factor its interval spans
    factor = float(v["kappa"].split("a factor ")[1].split(" ")[0])
    q05, q95 = np.quantile(chain[..., 3], [0.05, 0.95])
    assert factor == pytest.approx(np.exp(q95 - q05), rel=2e-3), v
    assert "a factor" not in v["g"] + v["gamma"], v
    assert "conditional" not in v["g"] + v["gamma"] + v["mean_cosine"], v


def test_prior_bounds_the_chain_piles_against_move_out():
    """`pushed_bounds` names the movable bounds that more than 2 percent of the
    draws press against (not g's high one, nor kappa's at 0.5; kappa's with
    mu's), and `Prior.moved` moves them by the default box's factors."""
    from vsjax._posterior import pushed_bounds

    rng = np.random.default_rng(2)
    prior = Prior(mu=(0.05, 0.45), kappa=(1e-3, 0.5), g=(0.0, 0.97), gamma=(1.0, 4.0))
    lo, hi = prior.bounds()
    x = np.column_stack([rng.uniform(lo[0], hi[0], 4000), rng.normal(0.5, 0.05, 4000), rng.normal(2.5, 0.1, 4000),
                         rng.normal(np.log(0.02), 0.1, 4000)])
    # kappa follows mu, but not beyond 0.5
    assert pushed_bounds(prior, x) == [("mu", "low"), ("mu", "high"), ("kappa", "low")]
    assert pushed_bounds(prior, x, movable=("mu",)) == [("mu", "low"), ("mu", "high")]
    assert pushed_bounds(prior, x, movable=("kappa", "g")) == []
    x[:, 1], x[:, 3] = rng.uniform(0.0, 0.97, 4000), np.log(0.5) - 0.001 * rng.uniform(size=4000)
    assert pushed_bounds(prior, x, movable=("g", "kappa")) == [("g", "low")]
    moved = prior.moved([("mu", "low"), ("mu", "high"), ("g", "low"), ("kappa", "low"), ("kappa", "high")])
    np.testing.assert_allclose([*moved.mu, *moved.kappa, *moved.g], [0.05 / 3, 1.35, 1e-4, 0.5, -0.3, 0.97])
    assert moved.gamma == prior.gamma


@pytest.mark.many_walks
def test_a_prior_that_cuts_the_posterior_is_moved_until_it_holds_the_truth(data, tmp_path):
    """A default box centred on a start far from the truth (mu 0.065 against
    0.1, its high bound 0.075): the chain piles against that bound, the bound
    moves out and the posterior's 90 percent interval holds the truth; in
    the first box, the chain piled against it."""
    from vsjax._sampling import sample_wavelength

    scene = build_scene(data, 560.0, photons=TINY.photons, steps=TINY.steps, seed=0, precision="float32")
    prior = Prior(mu=(0.03, 0.075), kappa=(1e-3, 0.05), g=(0.5, 0.85), gamma=(1.2, 3.0))
    start = dict(mu=0.065, kappa=0.0065, g=0.7, gamma=2.0)
    post, _, report = sample_wavelength(scene, prior, start, TINY, folder=str(tmp_path), check_modes=False, movable=("mu", "kappa", "g"))
    assert report["prior_moves"][0] == [["mu", "high"], ["kappa", "high"]], report  # kappa follows mu
    assert report["prior"]["mu"][1] >= 3 * 0.075 - 1e-12
    s = post.summary["mu"]
    assert s["q05"] < TRUTH["mu"] < s["q95"], s
    # the first box's chain (stopped after its first chunk) piled against the bound
    with np.load(tmp_path / "chain_posterior.npz") as f:
        mu = np.exp(f["chain"][len(f["chain"]) // 4:, :, 0])
    assert np.mean(mu > 0.075 * 0.97) > 0.05 and mu.max() <= 0.075  # a flat posterior would put 3 percent there


def test_a_later_box_takes_the_earlier_walks_at_the_points_it_shares(emulated, tmp_path):
    """Walks are taken from an earlier build's file where the point, box and
    settings agree: the emulator is the one walked afresh, bitwise, and only
    the new points are walked."""
    scene, prior, _, _ = emulated
    tiny = dataclasses.replace(TINY, photons=200, points=20, degree=2)
    wider = prior.moved([("mu", "high")])
    box = emulator_box(prior, TRUTH)
    first = str(tmp_path / "first.npz")
    build_emulator(scene, box, tiny, prior, cache=first)
    fresh = build_emulator(scene, box, tiny, wider)
    done = []
    reused = build_emulator(scene, box, tiny, wider, cache=str(tmp_path / "second.npz"), reuse=[first],
                            progress=lambda i, k: done.append(i))
    np.testing.assert_array_equal(np.asarray(reused.coef), np.asarray(fresh.coef))
    shared = {r.tobytes() for r in walk_points(box, prior, 20)} & {r.tobytes() for r in walk_points(box, wider, 20)}
    assert 0 < len(shared) < 20 and done[0] == len(shared) + min(16, 20 - len(shared)), (len(shared), done)
