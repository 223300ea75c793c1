"""The forward model against independent references and exact limits.

References:
- adding-doubling (iadpython 0.5.3, through tests/iad_reference.py, which checks
  iadpython itself on known answers);
- van de Hulst's slab as tabulated for MCML (R_d = 0.09739, T = 0.66096);
- the unscattered slab series, summed here term by term.
Tolerances: 4 standard errors of the MC estimate plus the reference's own error.
Every run checks R + T + A + residual = 1 (`_closed`).
"""

import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsjax
from vsjax import _estimate
from vsjax._walk import Walk, walk

from iad_reference import iad_rt_converged

PHOTONS = 100_000
STEPS = 2000


def _closed(est, atol=1e-6):
    total = np.asarray(est.R + est.T + est.A + est.residual)
    np.testing.assert_allclose(total, 1, atol=atol)
    return est


def _run(**kw):
    kw = {"photons": PHOTONS, "steps": STEPS, **kw}
    return _closed(vsjax.forward(**kw))


def test_van_de_hulst_mcml_case():
    """n = 1, mu_a = 1/mm, mu_s = 9/mm, g = 0.75, h = 0.2 mm: diffuse R = 0.09739,
    T = 0.66096 of which unscattered 0.13534 (van de Hulst, as tabulated for MCML)."""
    e = _run(thickness=0.2, n=1.0, mu=0.1, kappa=0.1, g=0.75, photons=400_000)
    assert float(e.R_specular) == 0
    assert abs(float(e.R) - 0.09739) < 4 * float(e.R_stderr) + 5e-6
    assert abs(float(e.T) - 0.66096) < 4 * float(e.T_stderr) + 5e-6
    np.testing.assert_allclose(float(e.T_direct), math.exp(-2), rtol=1e-14)


TAUS = (1.0, 4.0, 10.0)
GS = (0.0, 0.5, 0.8)
INCIDENCES = (0.0, 30.0, 60.0)
ALBEDOS = (0.9, 0.99, 0.999)


@pytest.fixture(scope="module")
def ad_grid_tallies():
    """One batched walk per (tau, g, incidence); every albedo reuses its counts."""
    combos = [(t, g, i) for t in TAUS for g in GS for i in INCIDENCES]
    config = Walk(n_photons=PHOTONS, n_steps=STEPS)
    tau = jnp.asarray([c[0] for c in combos])
    g = jnp.asarray([c[1] for c in combos])
    nu = jnp.asarray([math.cos(math.radians(c[2])) for c in combos])
    n = jnp.full(len(combos), 1.495)
    tally = _estimate._jit_walk_batch(config, tau, n, nu, vsjax.HenyeyGreenstein(g), jax.random.split(jax.random.key(1), len(combos)), jnp.zeros(len(combos)))
    return combos, tally


def test_against_adding_doubling(ad_grid_tallies):
    """Total R and T (specular reflection and direct beam included) for n = 1.495
    in air, HG, albedo x optical thickness x g x incidence, within 4 standard errors
    plus the adding-doubling discretisation error (two quadrature orders)."""
    combos, tally = ad_grid_tallies
    worst = 0.0
    for i, (tau, g, inc) in enumerate(combos):
        t = jax.tree_util.tree_map(lambda x: x[i], tally)
        for albedo in ALBEDOS:
            mc = _estimate.integrals(t, 1 - albedo)
            _closed(type("E", (), mc))
            ref = iad_rt_converged(albedo, tau, g, 1.495, inc)
            for key in ("R", "T"):
                dev = abs(float(mc[key]) - ref[key])
                allowed = 4 * float(mc[f"{key}_stderr"]) + ref[f"{key}_err"]
                worst = max(worst, dev / allowed)
                assert dev < allowed, (tau, g, inc, albedo, key, float(mc[key]), ref[key])
    print(f"worst |MC - AD| / (4 stderr + AD error) = {worst:.2f}")


def _slab_series(tau, n, incidence, terms=400):
    """Unscattered R and T summed reflection by reflection (no closed form used)."""
    nu_i = math.cos(math.radians(incidence))
    sin_t = math.sin(math.radians(incidence)) / n
    nu_t = math.sqrt(1 - sin_t**2)
    rs = (nu_i - n * nu_t) / (nu_i + n * nu_t)
    rp = (n * nu_i - nu_t) / (n * nu_i + nu_t)
    r = 0.5 * (rs**2 + rp**2)
    e = math.exp(-tau / nu_t)
    R, T, beam = r, 0.0, (1 - r)
    for k in range(terms):
        beam *= e  # one pass through the plate
        if k % 2 == 0:
            T += beam * (1 - r)
        else:
            R += beam * (1 - r)
        beam *= r
    return R, T


@pytest.mark.parametrize("incidence", [0.0, 30.0, 60.0, 89.0])
@pytest.mark.parametrize("tau", [1e-3, 1.0, 5.0])
def test_fully_absorbing_slab_is_the_unscattered_series(tau, incidence):
    """kappa = 1: R and T are the unscattered slab series with all internal
    reflections, to rounding (no MC noise: the beam is done analytically)."""
    e = _run(thickness=tau, n=1.495, mu=1.0, kappa=1.0, g=0.5, incidence=incidence, photons=2000)
    R, T = _slab_series(tau, 1.495, incidence)
    np.testing.assert_allclose([float(e.R), float(e.T)], [R, T], rtol=1e-12, atol=1e-15)
    assert float(e.R_stderr) == 0 and float(e.T_stderr) == 0


@pytest.mark.parametrize("incidence", [0.0, 45.0, 80.0])
def test_beer_lambert_without_interfaces(incidence):
    """n = 1 and kappa = 1: T_direct = exp(-h / (mu cos(incidence)))."""
    e = _run(thickness=2.0, n=1.0, mu=0.7, kappa=1.0, g=0.0, incidence=incidence, photons=2000)
    want = math.exp(-2.0 / (0.7 * math.cos(math.radians(incidence))))
    np.testing.assert_allclose(float(e.T_direct), want, rtol=1e-13)
    np.testing.assert_allclose(float(e.T), want, rtol=1e-13)
    assert float(e.R) == 0


def test_same_seed_bitwise_and_lanes_do_not_matter():
    """The same seed gives bitwise-equal tallies, whatever the lane width or
    the tail phases (each photon's walk depends only on its index, and the
    angular sums of (1 - kappa)^m are added as integers, `_walk.FIXED_BITS`,
    so their order does not matter even in float32); another seed gives other
    counts."""
    args = (jnp.asarray(10.0), jnp.asarray(1.495), jnp.asarray(0.9), vsjax.HenyeyGreenstein(jnp.asarray(0.75)))
    grid = vsjax.AngularGrid(theta_edges=(0.0, 30.0, 60.0, 90.0), phi_edges=(0.0, 180.0))

    def run(lanes, seed, tail_lanes):
        config = Walk(n_photons=5000, n_steps=STEPS, lanes=lanes, grid=grid, tail_lanes=tail_lanes, precision="float32")
        return eqx.filter_jit(walk)(config, *args, jax.random.key(seed), jnp.asarray(0.01))

    # each tail phase is one more copy of the step to compile: two narrowings
    # (4096 -> 1024 -> 256 lanes) test the gathering as well as three would
    a, b, d = run(4096, 0, 256), run(4096, 0, 256), run(4096, 1, 256)
    np.testing.assert_array_equal(np.asarray(a.counts), np.asarray(b.counts))
    assert not np.array_equal(np.asarray(a.counts), np.asarray(d.counts))
    e = run(4096, 0, tail_lanes=0)  # no tail phases
    np.testing.assert_array_equal(np.asarray(a.counts), np.asarray(e.counts))
    c = run(512, 0, tail_lanes=0)  # other lanes
    np.testing.assert_array_equal(np.asarray(e.counts), np.asarray(c.counts))
    assert float(a.steps) == float(c.steps)
    assert float(a.steps) == float(e.steps)
    for x in (a, c):
        np.testing.assert_array_equal(np.asarray(e.angular), np.asarray(x.angular))
        np.testing.assert_array_equal(np.asarray(e.angular_sq), np.asarray(x.angular_sq))
    assert e.angular.dtype == jnp.float32 and 0 < float(e.angular.sum()) < 5000  # weights below 1: kappa > 0
    with pytest.raises(ValueError, match="tail_lanes"):
        Walk(tail_lanes=-1)


def test_tail_lanes_from_the_environment(monkeypatch):
    """`VSJAX_TAIL_LANES` sets `Walk.tail_lanes`'s default; a bad value names the variable."""
    from vsjax._walk import TAIL_ENV, TAIL_LANES, tail_lanes_from_env

    monkeypatch.delenv(TAIL_ENV, raising=False)
    assert tail_lanes_from_env() == TAIL_LANES
    for value, lanes in (("off", 0), ("64", 64)):
        monkeypatch.setenv(TAIL_ENV, value)
        assert tail_lanes_from_env() == lanes == Walk().tail_lanes
    for bad in ("0", "-3", "many"):
        monkeypatch.setenv(TAIL_ENV, bad)
        with pytest.raises(ValueError, match=TAIL_ENV):
            Walk()


def test_lanes_default_by_backend_and_environment(monkeypatch):
    """`Walk.lanes` defaults to the CPU's count here, `VSJAX_LANES` overrides it;
    a bad value names the variable."""
    from vsjax._walk import LANES_CPU, LANES_ENV, lanes_default

    monkeypatch.delenv(LANES_ENV, raising=False)
    assert jax.default_backend() == "cpu" and lanes_default() == LANES_CPU == Walk().lanes
    monkeypatch.setenv(LANES_ENV, "300")
    assert lanes_default() == 300 == Walk().lanes
    for bad in ("0", "-3", "many"):
        monkeypatch.setenv(LANES_ENV, bad)
        with pytest.raises(ValueError, match=LANES_ENV):
            Walk()


def test_batch_equals_loop():
    """The vectorised batch gives the same numbers as one call per case."""
    cases = [dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75, incidence=a) for a in (0.0, 45.0)]
    batch = vsjax.forward_batch(cases, photons=5000, steps=STEPS)
    for case, b in zip(cases, batch):
        s = vsjax.forward(**case, photons=5000, steps=STEPS)
        for key in ("R", "T", "A", "residual", "R_stderr"):
            assert float(getattr(b, key)) == float(getattr(s, key))


def test_streams_make_cases_independent():
    """Without streams every case walks the seed's photons (a copy of a case gives
    the same numbers); with streams each case its own, and `forward(stream=s)`
    is that case alone."""
    case = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75)
    shared = vsjax.forward_batch([case, case], photons=2000, steps=STEPS)
    assert float(shared[0].R) == float(shared[1].R)
    own = vsjax.forward_batch([case, case], photons=2000, steps=STEPS, streams=[7, 8])
    assert float(own[0].R) != float(own[1].R)
    assert abs(float(own[0].R - own[1].R)) < 5 * math.sqrt(2) * float(own[0].R_stderr)
    assert float(vsjax.forward(**case, photons=2000, steps=STEPS, stream=8).R) == float(own[1].R)
    for bad in ([1], [1, -1], [1, 2**31], [1, 2.0]):
        with pytest.raises(ValueError, match="streams"):
            vsjax.forward_batch([case, case], photons=2000, steps=STEPS, streams=bad)


@pytest.mark.skipif(os.environ.get("VSJAX_SLOW") != "1", reason="20 s: run with VSJAX_SLOW=1 (the CI budget; test_rng.py checks "
                    "the streams' uniformity and independence)")
def test_hash_and_threefry_generators_agree():
    """Two independent generators drive the same walk to the same answer within
    4 combined standard errors on the paper's plate (tau = 10, albedo 0.999,
    g = 0.75, n = 1.495): a biased stream (as MCML's ran3 is) would show here."""
    args = (jnp.asarray(10.0), jnp.asarray(1.495), jnp.asarray(1.0), vsjax.HenyeyGreenstein(jnp.asarray(0.75)))
    out = {}
    for gen in ("hash", "threefry"):
        config = Walk(n_photons=PHOTONS, n_steps=STEPS, generator=gen)
        tally = eqx.filter_jit(walk)(config, *args, jax.random.key(5), jnp.asarray(0.0))
        out[gen] = _estimate.integrals(tally, 0.001)
    for key in ("R", "T"):
        dev = abs(float(out["hash"][key] - out["threefry"][key]))
        se = math.hypot(float(out["hash"][f"{key}_stderr"]), float(out["threefry"][f"{key}_stderr"]))
        assert dev < 4 * se


def test_kappa_derivative_matches_finite_differences():
    """d/dkappa of the same-seed estimate (exact sum over the counts) equals the
    central difference of the estimate itself."""
    e = _run(thickness=1.55, n=1.495, mu=0.155, kappa=0.01, g=0.75, photons=20_000)
    h = 1e-6
    hi = _run(thickness=1.55, n=1.495, mu=0.155, kappa=0.01 + h, g=0.75, photons=20_000)
    lo = _run(thickness=1.55, n=1.495, mu=0.155, kappa=0.01 - h, g=0.75, photons=20_000)
    np.testing.assert_allclose(float(e.dR_dkappa), float(hi.R - lo.R) / (2 * h), rtol=1e-6)
    np.testing.assert_allclose(float(e.dT_dkappa), float(hi.T - lo.T) / (2 * h), rtol=1e-6)


def _second_difference_ratio(values, stderr):
    d2 = np.diff(np.asarray(values), 2)
    return float(np.sqrt(np.mean(d2**2)) / stderr)


@pytest.mark.many_walks
def test_common_random_numbers_make_the_estimate_smooth():
    """On 21 nearby values of mu, g and kappa the same-seed estimate of R is smooth:
    the RMS second difference is far below the standard error (independent seeds
    would give sqrt(6) = 2.45 standard errors)."""
    base = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75)
    photons = 20_000
    ratios = {}
    for name, values in (
        ("mu", np.linspace(0.150, 0.160, 21)),
        ("g", np.linspace(0.74, 0.76, 21)),
        ("kappa", np.linspace(0.0009, 0.0011, 21)),
    ):
        est = vsjax.forward_batch([{**base, name: float(v)} for v in values], photons=photons, steps=STEPS)
        for e in est:
            _closed(e)
        ratios[name] = _second_difference_ratio([float(e.R) for e in est], float(est[10].R_stderr))
    print("RMS second difference / stderr:", ratios)
    assert ratios["kappa"] < 1e-3
    assert ratios["mu"] < 1.0 and ratios["g"] < 1.0


def test_float32_agrees_with_float64():
    """The same walks in float32 and float64 agree within one standard error."""
    kw = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75, incidence=30.0, photons=50_000)
    a = _run(precision="float64", **kw)
    b = vsjax.forward(precision="float32", steps=STEPS, **kw)
    _closed(b, atol=1e-5)
    for key in ("R", "T"):
        assert abs(float(getattr(a, key)) - float(getattr(b, key))) < float(getattr(a, f"{key}_stderr"))


def test_angular_tallies_integrate_to_the_diffuse_totals():
    """sum over bins of f * projected solid angle = R - R_specular (T - T_direct),
    at oblique and normal incidence; at normal incidence f does not depend on phi."""
    grid = vsjax.AngularGrid()
    omega = grid.projected_solid_angle()
    for inc in (0.0, 30.0):
        e = _run(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75, incidence=inc, photons=20_000, grid=grid)
        np.testing.assert_allclose(float(np.sum(e.brdf * omega)), float(e.R - e.R_specular), rtol=1e-10)
        np.testing.assert_allclose(float(np.sum(e.btdf * omega)), float(e.T - e.T_direct), rtol=1e-10)
        assert np.all(np.asarray(e.brdf_stderr) >= 0)
        if inc == 0:
            assert np.all(np.asarray(e.brdf) == np.asarray(e.brdf)[:, :1])


EXTREMES = [
    {"mu": 1e3},  # h/mu = 1e-3
    {"mu": 1e-3},  # h/mu = 1e3
    {"kappa": 0.0},
    {"kappa": 1e-9},
    {"kappa": 1.0},
    {"g": -0.99},
    {"g": 0.0},
    {"g": 0.99},
    {"gamma": 0.05},
    {"gamma": 1.0},
    {"gamma": 2.0},
    {"gamma": 5.0},
    {"n": 1.0},
    {"n": 1.0001},
    {"n": 2.5},
    {"incidence": 89.0},
]


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_extremes_are_finite_and_closed(precision):
    """At the edges of the parameter space every result and kappa-derivative is
    finite and energy closes (1e-6 in float64, 1e-4 in float32)."""
    base = dict(thickness=1.0, n=1.495, mu=0.1, kappa=0.01, g=0.5, gamma=1.5, incidence=0.0)
    cases = [{**base, **change} for change in EXTREMES]
    for case, e in zip(cases, vsjax.forward_batch(cases, photons=2000, steps=STEPS, precision=precision)):
        for field in vsjax.Estimate.__dataclass_fields__:
            value = getattr(e, field)
            if value is not None:
                assert np.all(np.isfinite(np.asarray(value))), (case, field)
        _closed(e, atol=1e-6 if precision == "float64" else 1e-4)
        assert 0 <= float(e.R) <= 1 and 0 <= float(e.T) <= 1 and float(e.residual) >= 0


BAD = [
    ("thickness", -1.0, "thickness"),
    ("thickness", float("nan"), "thickness"),
    ("thickness", float("inf"), "thickness"),
    ("mu", 0.0, "mu"),
    ("kappa", -0.1, "kappa"),
    ("kappa", 1.5, "kappa"),
    ("g", 1.0, "g"),
    ("g", -1.0, "g"),
    ("gamma", 0.0, "gamma"),
    ("n", 0.9, "n"),
    ("incidence", 90.0, "incidence"),
    ("incidence", -1.0, "incidence"),
    ("photons", 0, "photons"),
    ("steps", 0, "steps"),
]


@pytest.mark.parametrize("field,value,name", BAD)
def test_bad_input_is_refused_with_the_field_named(field, value, name):
    kw = dict(thickness=1.0, n=1.495, mu=0.1, kappa=0.01, g=0.5, photons=100, steps=10)
    kw[field] = value
    with pytest.raises(ValueError, match=rf"^{name} .*(range|integer)"):
        vsjax.forward(**kw)


def test_new_parameter_values_do_not_recompile(monkeypatch):
    """Fitted numbers are traced arrays: new mu, kappa, g values reuse one trace."""
    monkeypatch.setattr(_estimate, "walk", eqx.debug.assert_max_traces(walk, max_traces=1))
    for mu, kappa, g in ((0.1, 0.01, 0.5), (0.2, 0.02, 0.6), (0.3, 0.0, -0.2)):
        vsjax.forward(1.0, 1.495, mu, kappa, g, photons=517, steps=53)


def test_many_kappas_from_one_walk():
    """One walk serves any number of kappa values (vmapped over the counts), and
    each equals a separate forward model at that kappa with the same seed."""
    config = Walk(n_photons=5000, n_steps=STEPS)
    tally = eqx.filter_jit(walk)(config, jnp.asarray(10.0), jnp.asarray(1.495), jnp.asarray(1.0),
                                 vsjax.HenyeyGreenstein(jnp.asarray(0.75)), jax.random.key(0), jnp.asarray(0.0))
    kappas = jnp.asarray([0.0, 1e-3, 1e-2, 0.1, 1.0])
    many = jax.vmap(lambda k: vsjax.integrals(tally, k))(kappas)
    for i, k in enumerate(np.asarray(kappas)):
        one = vsjax.forward(1.55, 1.495, 0.155, float(k), 0.75, photons=5000, steps=STEPS)
        np.testing.assert_allclose(float(many["R"][i]), float(one.R), rtol=1e-12)
        np.testing.assert_allclose(float(many["T"][i]), float(one.T), rtol=1e-12)
    assert np.all(np.diff(np.asarray(many["R"])) < 0)  # more absorption, less reflection


def test_a_scene_traces_only_the_physics_it_needs(monkeypatch):
    """Smooth faces, Henyey-Greenstein, integrals only: the rough faces' code
    (facet scattering, visible normals), the generalized phase function's
    sampling and the angular tallies are never traced; each is traced as soon
    as a scene asks for it (so the guard can fail)."""
    from vsjax import _walk
    from vsjax._phase import GeneralizedHG

    def forbidden(name):
        def f(*a, **k):
            raise AssertionError(f"{name} traced")
        return f

    pieces = {
        "rough": (_walk, "facet_scatter", dict(front=vsjax.Rough(vsjax.GGX(0.2)))),
        "ghg": (GeneralizedHG, "sample", dict(gamma=2.4)),
        "angular": (_walk, "exit_bins", dict(grid=vsjax.AngularGrid())),
    }
    for owner, name, _ in pieces.values():
        monkeypatch.setattr(owner, name, forbidden(name))
    # photon and step counts of no other test: a fresh trace, not a cached one
    plate = dict(thickness=1.0, n=1.495, mu=0.1, kappa=0.01, g=0.5, photons=61, steps=19)
    e = vsjax.forward(**plate)
    assert e.brdf is None and np.isfinite(float(e.R))
    for key, (owner, name, extra) in pieces.items():
        with pytest.raises(AssertionError, match=f"{name} traced"):
            vsjax.forward(**{**plate, **extra, "photons": 65 + len(key)})
