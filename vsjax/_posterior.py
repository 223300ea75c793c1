"""Posterior of (mu, kappa, g, Gamma) at one wavelength: likelihood, emulator, emcee.

Protocol
--------
- `Prior`: independent bounded priors, log-uniform in mu and kappa, uniform
  in g and Gamma (`Prior.around(fit)` is the default box; a bound pair with
  low == high fixes that parameter).  Coordinates x = (log mu, g, Gamma,
  log kappa), in which the prior is flat.
- `Emulator` / `build_emulator(scene, prior, settings)`: the model's R_T, T_T
  of every configuration of the scene as a tensor-product Chebyshev series in
  x over the prior box, least-squares fitted to walks at Chebyshev-Lobatto
  nodes.  Why: one walk of the paper's three plates costs 0.3 s at 1e3
  photons on the 2-core CPU, and an effective sample size of 1000 needs about
  1e5 evaluations; the emulator is evaluated for all walkers of a step in one
  compiled call in well under a millisecond.  Kappa costs nothing: the walks
  depend on (mu, g, Gamma) only and the counts by interaction number give R,
  T at every kappa node exactly (`_estimate.integrals`).  Common random
  numbers: every node walks with the scene's key, so the node values (and the
  interpolant) are a deterministic function of the seed.
- `validate_emulator`: at random points of the box the emulator against the
  walks themselves (same key, same photons); the RMS relative discrepancy per
  value is the emulator's model error.  It contains the MC error of the check
  walks, so it over-counts the emulator's error by at most the MC error.
- `Likelihood`: relative Gaussian errors, model / data - 1, with variance per
  value  rel^2 + scale_max^2 / 3 + e_model^2:  rel the dataset's declared
  relative uncertainty of that value; the paper's per-distribution scale factor
  (uniform in [1 - s, 1 + s], one per integral value as `_synth.Noise` draws it)
  marginalised in the Gaussian approximation, which adds its variance s^2/3;
  e_model the emulator's discrepancy above (the model's MC error and
  interpolation error, in quadrature).  The paper's angle weights are not used:
  the declared uncertainties say how good each value is.
- `sample(emulator, likelihood, prior, start, settings, backend=...)`: emcee's
  affine-invariant ensemble, `vectorize=True` (all walkers of a step in one
  compiled call), walkers started in a small ball around the point fit, in
  chunks until every parameter's effective sample size reaches the target or
  the step budget is spent.  The HDF5 backend stores every step with the
  sampler's random state: an interrupted run resumes where it stopped, and the
  resumed chain equals the uninterrupted one.
- `Posterior`: the chain as `arviz.InferenceData` (mu, kappa, g, Gamma, mean
  cosine), the diagnostics (R-hat over walkers, bulk ESS, emcee's
  autocorrelation time) and a convergence verdict.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from ._fit import G_MAX
from ._objective import Scene, model_values, scene_tally
from ._phase import ghg_mean_cosine
from ._slab import check_count, check_range

PARAMS = ("mu", "g", "gamma", "kappa")  # the order of the coordinates x
LOG = (True, False, False, True)  # log-uniform priors in mu and kappa


@dataclasses.dataclass(frozen=True)
class Prior:
    """Bounds (low, high) of each parameter; low == high fixes it."""

    mu: tuple[float, float]
    kappa: tuple[float, float]
    g: tuple[float, float]
    gamma: tuple[float, float] = (1.0, 4.0)

    def __post_init__(self):
        limits = dict(mu=(0, math.inf, True), kappa=(0, 0.5, True), g=(-G_MAX, G_MAX, False), gamma=(0.2, 10.0, False))
        for name, (lo_lim, hi_lim, open_lo) in limits.items():
            b = getattr(self, name)
            if len(b) != 2:
                raise ValueError(f"prior {name} = {b!r} must be a pair (low, high)")
            lo, hi = (float(x) for x in b)
            check_range(f"prior {name} low", lo, lo_lim, hi_lim, low_open=open_lo)
            check_range(f"prior {name} high", hi, lo_lim, hi_lim, low_open=open_lo)
            if hi < lo:
                raise ValueError(f"prior {name} = ({lo:g}, {hi:g}): high must be >= low")
            object.__setattr__(self, name, (lo, hi))

    @classmethod
    def around(cls, mu: float, kappa: float, g: float, gamma: float | None = None) -> "Prior":
        """The default box around a point fit: mu within a factor 3, kappa within
        a factor 10 (at most 0.5), g from min(0, g - 0.2) to 0.97, Gamma in
        [1, 4] (the paper's range) or fixed at `gamma`.  Wide against what the
        data pin (the report flags a posterior piled against a bound)."""
        return cls(
            mu=(mu / 3, mu * 3), kappa=(kappa / 10, min(kappa * 10, 0.5)),
            g=(min(0.0, g - 0.2), max(0.97, min(g + 0.05, G_MAX))),
            gamma=(1.0, 4.0) if gamma is None else (gamma, gamma),
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) in the coordinates x."""
        b = np.array([getattr(self, p) for p in PARAMS], float)
        b[np.array(LOG)] = np.log(b[np.array(LOG)])
        return b[:, 0], b[:, 1]

    @property
    def free(self) -> np.ndarray:
        lo, hi = self.bounds()
        return hi > lo

    def to_dict(self) -> dict:
        return {p: list(getattr(self, p)) for p in ("mu", "kappa", "g", "gamma")}


def to_x(mu, kappa, g, gamma) -> np.ndarray:
    return np.array([math.log(mu), g, gamma, math.log(kappa)])


def from_x(x) -> dict:
    x = np.asarray(x, float)
    return dict(mu=np.exp(x[..., 0]), g=x[..., 1], gamma=x[..., 2], kappa=np.exp(x[..., 3]))


# ----------------------------------------------------------------------------
# Settings


@dataclasses.dataclass(frozen=True)
class SampleSettings:
    """The emulator's walks and nodes, and the sampler's budget (`SAMPLE_PRESETS`)."""

    photons: int = 4000  # per configuration and node
    steps: int = 4000
    nodes: tuple = (9, 9, 5, 9)  # per coordinate (log mu, g, Gamma, log kappa)
    degree: tuple = (6, 6, 4, 8)  # Chebyshev degree per coordinate (< nodes: least squares smooths the MC noise)
    validation: int = 24  # random points where the emulator is checked against walks
    walkers: int = 32
    chunk: int = 500  # steps between convergence checks
    max_steps: int = 20_000
    target_ess: int = 1000
    scale_max: float = 0.03  # the paper's per-distribution scale factor, up to 1.03
    precision: str = "float32"
    seed: int = 0

    def __post_init__(self):
        for k in ("photons", "steps", "validation", "chunk", "max_steps", "target_ess"):
            check_count(k, getattr(self, k))
        check_count("walkers", self.walkers, 8)
        if len(self.nodes) != 4 or len(self.degree) != 4:
            raise ValueError("nodes and degree must have 4 entries: log mu, g, Gamma, log kappa")
        for n, d in zip(self.nodes, self.degree):
            check_count("nodes", n, 2)
            check_count("degree", d, 1)
            if d >= n:
                raise ValueError(f"degree = {d} must be < nodes = {n}")
        check_range("scale_max", self.scale_max, 0, 0.5, high_open=True)


SAMPLE_PRESETS = {
    "quick": SampleSettings(photons=1000, steps=3000, nodes=(7, 7, 4, 7), degree=(5, 5, 3, 6), validation=12,
                            walkers=24, chunk=500, max_steps=4000, target_ess=300),
    "standard": SampleSettings(),
}


# ----------------------------------------------------------------------------
# Chebyshev tensor series


def _lobatto(n: int) -> np.ndarray:
    return -np.cos(np.pi * np.arange(n) / (n - 1))


def _chebyshev(t, degree: int, xp=np):
    """T_0..T_degree at t (..., ) -> (..., degree + 1), by the recurrence."""
    out = [xp.ones_like(t), t]
    for _ in range(degree - 1):
        out.append(2 * t * out[-1] - out[-2])
    return xp.stack(out[: degree + 1], axis=-1)


def fit_series(values: np.ndarray, t: list, degree: list) -> np.ndarray:
    """Least-squares Chebyshev coefficients of values (n_0, .., n_{k-1}, V) on
    the tensor grid of nodes t[i] in [-1, 1]: separable, one axis at a time
    (exact for a tensor grid); degree 0 on an axis of one node."""
    coef = values
    for i in range(len(t)):
        if len(t[i]) > 1:
            V = _chebyshev(np.asarray(t[i], float), degree[i])
            coef = np.moveaxis(np.tensordot(np.linalg.pinv(V), np.moveaxis(coef, i, 0), axes=1), 0, i)
    return coef


class Emulator(eqx.Module):
    """R_T, T_T of a scene's C configurations as Chebyshev series of x over a box."""

    lo: Array  # (4,) box in x
    hi: Array
    coef: Array  # (d_mu+1, d_g+1, d_gamma+1, d_kappa+1, 2C): of log R (C), then log T (C)
    model_error: Array  # (2C,) relative, from `validate_emulator` (zeros before)
    mc_rel: Array  # (2C,) RMS relative MC standard error of the node walks

    def __call__(self, x: Array) -> Array:
        """(W, 4) -> (W, 2C): R_T's then T_T's."""
        span = jnp.where(self.hi > self.lo, self.hi - self.lo, 1.0)
        t = jnp.clip(2 * (x - self.lo[None]) / span[None] - 1, -1, 1)
        d = self.coef.shape[:4]
        b = [_chebyshev(t[:, i], d[i] - 1, jnp) if d[i] > 1 else jnp.ones((x.shape[0], 1), x.dtype) for i in range(4)]
        return jnp.exp(jnp.einsum("abcdv,wa,wb,wc,wd->wv", self.coef, *b))


@eqx.filter_jit
def _walk_values(scene: Scene, pts, kappas, photons):
    """R, T and their standard errors (P, K, C) at walk points (P, 3) of
    (log mu, g, Gamma) and every kappa, one compiled call."""

    def one(p):
        tally = scene_tally(scene, jnp.exp(p[0]), p[1], p[2], photons)
        return jax.vmap(lambda k: model_values(scene, tally, k))(kappas)

    return lax.map(one, pts)


# the settings a chain depends on; the budget (chunk, max_steps, target_ess) may
# change between runs, so that an unconverged chain can be continued
EMULATOR_FIELDS = ("photons", "steps", "nodes", "degree", "precision", "seed")
CHAIN_FIELDS = EMULATOR_FIELDS + ("validation", "walkers", "scale_max")


def _digest(scene: Scene, prior: Prior, settings: SampleSettings) -> str:
    fields = {k: getattr(settings, k) for k in EMULATOR_FIELDS}
    h = hashlib.sha256(json.dumps([prior.to_dict(), fields, [list(x) for x in scene.labels]]).encode())
    for a in (scene.thickness, scene.R_E, scene.T_E, scene.n, jax.random.key_data(scene.key)):
        h.update(np.asarray(a).tobytes())
    return h.hexdigest()[:16]


def build_emulator(scene: Scene, prior: Prior, settings: SampleSettings, cache: str | None = None, progress=None) -> Emulator:
    """Walk every node of the box (`SampleSettings.nodes`; one node in a fixed
    coordinate) and fit the Chebyshev series.  `cache`: an .npz file of the
    walks done so far (written after every slice of mu nodes, atomically), so
    an interrupted build resumes; it is used only if it was made with the same
    scene, prior and settings.  `progress(done, total)` after every slice."""
    lo, hi = prior.bounds()
    free = hi > lo
    n = [settings.nodes[i] if free[i] else 1 for i in range(4)]
    deg = [settings.degree[i] if free[i] else 0 for i in range(4)]
    t = [_lobatto(n[i]) if n[i] > 1 else np.zeros(1) for i in range(4)]
    x = [lo[i] + (t[i] + 1) / 2 * (hi[i] - lo[i]) for i in range(4)]
    C = len(scene.labels)
    digest = _digest(scene, prior, settings)
    values = np.full((n[0], n[1], n[2], n[3], 2 * C), np.nan)
    rel = np.full((n[0], n[1], n[2], n[3], 2 * C), np.nan)
    if cache and os.path.exists(cache):
        with np.load(cache) as old:
            if str(old["digest"]) == digest:
                values, rel = old["values"].copy(), old["rel"].copy()
    kappas = jnp.asarray(np.exp(x[3]), jnp.float64 if scene.config.dtype == jnp.float64 else jnp.float32)
    grid = np.array([(x[1][j], x[2][k]) for j in range(n[1]) for k in range(n[2])])
    for i in range(n[0]):
        if np.isfinite(values[i]).all():
            continue
        pts = np.column_stack([np.full(len(grid), x[0][i]), grid])
        R, T, Rs, Ts = (np.asarray(a, float) for a in _walk_values(scene, jnp.asarray(pts), kappas, jnp.asarray(settings.photons, jnp.int32)))
        shape = (n[1], n[2], n[3], C)
        values[i] = np.concatenate([R.reshape(shape), T.reshape(shape)], axis=-1)
        rel[i] = np.concatenate([(Rs / R).reshape(shape), (Ts / T).reshape(shape)], axis=-1)
        if cache:
            tmp = f"{cache}.tmp.npz"
            np.savez(tmp, digest=digest, values=values, rel=rel)
            os.replace(tmp, cache)
        if progress:
            progress(i + 1, n[0])
    if not (np.isfinite(values).all() and (values > 0).all()):
        raise ValueError("the emulator's walks gave a zero or non-finite R or T inside the prior box; narrow the prior")
    coef = fit_series(np.log(values), t, deg)
    f64 = lambda a: jnp.asarray(a, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    return Emulator(lo=f64(lo), hi=f64(hi), coef=f64(coef), model_error=f64(np.zeros(2 * C)),
                    mc_rel=f64(np.sqrt(np.mean(rel**2, axis=(0, 1, 2, 3)))))


def validate_emulator(emulator: Emulator, scene: Scene, prior: Prior, settings: SampleSettings) -> tuple[Emulator, dict]:
    """The emulator against walks at `settings.validation` random points of the
    box (seeded by `settings.seed`): returns the emulator with its
    `model_error` set to the RMS relative discrepancy per value, and a report
    (max and RMS over values, in units of the values' data uncertainty too)."""
    lo, hi = prior.bounds()
    rng = np.random.default_rng([settings.seed, 7])
    pts = lo + rng.uniform(size=(settings.validation, 4)) * (hi - lo)
    out = []
    for p in pts:  # one point per call: the kappa axis holds the point's kappa
        R, T, _, _ = _walk_values(scene, jnp.asarray(p[None, :3]), jnp.asarray(np.exp(p[3:4]), scene.config.dtype),
                                  jnp.asarray(settings.photons, jnp.int32))
        out.append(np.concatenate([np.asarray(R, float).ravel(), np.asarray(T, float).ravel()]))
    direct = np.array(out)
    emu = np.asarray(emulator(jnp.asarray(pts, emulator.coef.dtype)), float)
    d = emu / direct - 1
    err = np.sqrt(np.mean(d**2, axis=0))
    report = dict(points=int(len(pts)), rms=float(np.sqrt(np.mean(d**2))), max=float(np.max(np.abs(d))),
                  per_value=[float(e) for e in err], mc_rel=[float(e) for e in np.asarray(emulator.mc_rel)])
    return eqx.tree_at(lambda e: e.model_error, emulator, jnp.asarray(err, emulator.coef.dtype)), report


# ----------------------------------------------------------------------------
# Likelihood


class Likelihood(eqx.Module):
    """Relative Gaussian errors of the scene's integral values (module docstring)."""

    E: Array  # (2C,) the data: R_E's then T_E's
    var: Array  # (2C,) relative variance per value

    @classmethod
    def of(cls, scene: Scene, emulator: Emulator, scale_max: float, data_rel=None) -> "Likelihood":
        """`data_rel` overrides the scene's declared relative uncertainties (2C,)."""
        rel = np.asarray(scene.rel_uncertainty if data_rel is None else data_rel, float)
        var = rel**2 + scale_max**2 / 3 + np.asarray(emulator.model_error, float) ** 2
        dt = emulator.coef.dtype
        return cls(E=jnp.asarray(np.concatenate([scene.R_E, scene.T_E]), dt), var=jnp.asarray(var, dt))

    def __call__(self, model: Array) -> Array:
        r = model / self.E[None] - 1
        return -0.5 * jnp.sum(r * r / self.var[None], axis=-1)


@eqx.filter_jit
def log_posterior(emulator: Emulator, like: Likelihood, x: Array) -> Array:
    """(W, 4) -> (W,): log likelihood inside the prior box (flat there), -inf outside."""
    inside = jnp.all((x >= emulator.lo[None]) & (x <= emulator.hi[None]), axis=-1)
    return jnp.where(inside, like(emulator(x)), -jnp.inf)


# ----------------------------------------------------------------------------
# Sampling


@dataclasses.dataclass
class Posterior:
    """One wavelength's chain and what it says (`sample`)."""

    idata: object  # arviz.InferenceData: posterior (chain = walker, draw = step after burn-in) and lp
    summary: dict  # per parameter: median, q025, q05, q16, q84, q95, q975, sd, r_hat, ess, tau, verdict
    correlation: dict  # {"names": [...], "matrix": [[...]]} of the free parameters and the mean cosine
    converged: bool
    status: str  # "converged" or "not converged: ..." (why)
    steps: int  # steps per walker in the chain (burn-in included)
    discard: int  # burn-in steps left out of the summary
    acceptance: float
    multimodality: dict = dataclasses.field(default_factory=dict)


def _ball(x0, lo, hi, free, walkers, rng):
    """Walkers in a ball of 1 percent of the box around x0 (clipped inside)."""
    width = hi - lo
    pad = 1e-3 * width
    x0 = np.clip(x0, lo + pad, hi - pad)
    p = x0[free] + 0.01 * width[free] * rng.standard_normal((walkers, int(free.sum())))
    return np.clip(p, (lo + pad)[free], (hi - pad)[free])


def _lp_function(emulator, like, lo, free):
    def lp(xs):
        X = np.tile(lo, (len(xs), 1))
        X[:, free] = xs
        return np.asarray(log_posterior(emulator, like, jnp.asarray(X, emulator.coef.dtype)), float)

    return lp


def _draws(chain_free, lo, free) -> dict:
    """{parameter: (walkers, draws)} in physical units, with the mean cosine."""
    S, W, _ = chain_free.shape
    X = np.broadcast_to(lo, (S, W, 4)).copy()
    X[..., free] = chain_free
    p = from_x(X)
    p["mean_cosine"] = np.asarray(ghg_mean_cosine(jnp.asarray(p["g"]), jnp.asarray(p["gamma"])), float)
    return {k: np.ascontiguousarray(v.T) for k, v in p.items()}


NAMES = ("mu", "kappa", "g", "gamma", "mean_cosine")


def _ess(draws: dict, names) -> dict:
    import arviz as az

    ds = az.convert_to_dataset({k: draws[k] for k in names})
    ess = az.ess(ds)
    return {k: float(ess[k]) for k in names}


def _verdict(x, lo, hi) -> str:
    """Is a free parameter determined, undetermined (posterior ~ prior) or
    pushed against a bound (in coordinates x, flat prior on [lo, hi])?"""
    w = hi - lo
    near_lo, near_hi = np.mean(x < lo + 0.05 * w), np.mean(x > hi - 0.05 * w)
    if near_lo > 0.15 or near_hi > 0.15:
        return f"against the {'low' if near_lo > near_hi else 'high'} bound of the prior"
    q05, q95 = np.quantile(x, [0.05, 0.95])
    if q95 - q05 > 0.75 * w:
        return "undetermined: the 90 percent interval spans most of the prior"
    return "determined"


def sample(emulator: Emulator, like: Likelihood, prior: Prior, start: dict, settings: SampleSettings,
           backend: str | None = None, name: str = "posterior", progress=None) -> Posterior:
    """emcee with `settings.walkers` walkers from a ball around `start`
    {mu, kappa, g, gamma}, in chunks of `settings.chunk` steps until every
    parameter's bulk ESS (after a burn-in of a quarter of the chain) reaches
    `settings.target_ess`, or `settings.max_steps`.  `backend`: an HDF5 file
    (group `name`) that keeps the chain; a run found there with the same shape
    is continued.  `progress(steps, max_steps, min_ess)` after each chunk."""
    import emcee

    lo, hi = prior.bounds()
    free = prior.free
    D, W = int(free.sum()), settings.walkers
    if D == 0:
        raise ValueError("prior: every parameter is fixed; nothing to sample")
    lp = _lp_function(emulator, like, lo, free)
    store = emcee.backends.HDFBackend(backend, name=name) if backend else emcee.backends.Backend()
    fresh = not store.initialized or store.iteration == 0
    if not fresh and store.shape != (W, D):
        raise ValueError(f"backend {backend}: holds a chain of shape {store.shape}, not ({W}, {D}); remove it or choose another --out")
    if fresh:
        store.reset(W, D)
    sampler = emcee.EnsembleSampler(W, D, lp, vectorize=True, backend=store)
    rng = np.random.default_rng([settings.seed, 11])
    x0 = to_x(start["mu"], start["kappa"], start["g"], start.get("gamma", lo[2]))
    state = emcee.State(_ball(x0, lo, hi, free, W, rng), random_state=np.random.RandomState(settings.seed).get_state()) if fresh else None
    min_ess = 0.0
    while True:
        it = store.iteration
        if it > 0:
            discard = it // 4
            min_ess = min(_ess(_draws(store.get_chain()[discard:], lo, free), NAMES).values())
            if progress:
                progress(it, settings.max_steps, min_ess)
            if min_ess >= settings.target_ess or it >= settings.max_steps:
                break
        sampler.run_mcmc(state, min(settings.chunk, settings.max_steps - it), progress=False)
        state = None
    return summarize(store.get_chain(), store.get_log_prob(), float(np.mean(store.accepted / store.iteration)), prior, settings)


def summarize(chain, log_prob, acceptance, prior: Prior, settings: SampleSettings) -> Posterior:
    """A Posterior from an emcee chain (steps, walkers, free dims)."""
    import arviz as az
    import emcee

    lo, hi = prior.bounds()
    free = prior.free
    steps = chain.shape[0]
    discard = steps // 4
    kept = chain[discard:]
    draws = _draws(kept, lo, free)
    free_names = [k for k in NAMES if k == "mean_cosine" or free[PARAMS.index(k)]]
    idata = az.from_dict(posterior=draws, sample_stats={"lp": np.ascontiguousarray(log_prob[discard:].T)})
    rhat = az.rhat(idata.posterior)
    ess = _ess(draws, NAMES)
    summary = {}
    xs = dict(zip([p for p, f in zip(PARAMS, free) if f], np.moveaxis(kept, -1, 0)))  # free coordinates
    for k in NAMES:
        v = draws[k].ravel()
        q = np.quantile(v, [0.025, 0.05, 0.16, 0.5, 0.84, 0.95, 0.975])
        entry = dict(median=float(q[3]), q025=float(q[0]), q05=float(q[1]), q16=float(q[2]), q84=float(q[4]),
                     q95=float(q[5]), q975=float(q[6]), sd=float(np.std(v)), mean=float(np.mean(v)))
        fixed = k in PARAMS and not free[PARAMS.index(k)]
        if fixed:
            entry.update(r_hat=None, ess=None, tau=None, verdict="fixed")
        else:
            tau = emcee.autocorr.integrated_time(draws[k].T[:, :, None], tol=0)[0]  # our own 50-tau rule below
            entry.update(r_hat=float(rhat[k]), ess=ess[k], tau=float(tau))
            if k in xs:
                i = PARAMS.index(k)
                entry["verdict"] = _verdict(xs[k].ravel(), lo[i], hi[i])
        summary[k] = entry
    M = np.array([draws[k].ravel() for k in free_names])
    corr = np.corrcoef(M) if len(free_names) > 1 else np.ones((1, 1))
    sampled = [k for k in NAMES if summary[k]["r_hat"] is not None]
    worst_rhat = max(summary[k]["r_hat"] for k in sampled)
    worst_ess = min(summary[k]["ess"] for k in sampled)
    worst_tau = max(summary[k]["tau"] for k in sampled)
    why = []
    if worst_ess < settings.target_ess:
        why.append(f"ESS {worst_ess:.0f} < target {settings.target_ess}")
    if worst_rhat > 1.01:
        why.append(f"R-hat {worst_rhat:.3f} > 1.01")
    if kept.shape[0] < 50 * worst_tau:
        why.append(f"{kept.shape[0]} steps kept < 50 autocorrelation times ({worst_tau:.0f})")
    status = "converged" if not why else "not converged: " + "; ".join(why)
    idata.posterior.attrs.update(status=status, steps=int(steps), discard=int(discard), prior=json.dumps(prior.to_dict()))
    return Posterior(idata=idata, summary=summary, correlation=dict(names=free_names, matrix=corr.tolist()),
                     converged=not why, status=status, steps=int(steps), discard=int(discard), acceptance=float(acceptance))


def multimodality(emulator: Emulator, like: Likelihood, prior: Prior, main: Posterior, settings: SampleSettings) -> dict:
    """A second ensemble started from draws across the whole prior box, run
    as long as the main chain: if it ends where the main one does (medians
    within half a posterior sd, no walker stuck far below the best log
    posterior), one mode is all the data allow; otherwise the verdict says
    where the other walkers sit."""
    import emcee

    lo, hi = prior.bounds()
    free = prior.free
    D, W = int(free.sum()), settings.walkers
    rng = np.random.default_rng([settings.seed, 13])
    p0 = lo[free] + rng.uniform(size=(W, D)) * (hi - lo)[free]
    sampler = emcee.EnsembleSampler(W, D, _lp_function(emulator, like, lo, free), vectorize=True)
    sampler.run_mcmc(emcee.State(p0, random_state=np.random.RandomState(settings.seed + 1).get_state()), main.steps, progress=False)
    other = summarize(sampler.get_chain(), sampler.get_log_prob(), float(np.mean(sampler.acceptance_fraction)), prior, settings)
    shift = {k: abs(other.summary[k]["median"] - main.summary[k]["median"]) / max(main.summary[k]["sd"], 1e-300)
             for k in main.correlation["names"]}
    lp_end = sampler.get_log_prob()[-max(1, main.steps // 4):]
    best = float(np.max(main.idata.sample_stats["lp"].values))
    stuck = int(np.sum(np.median(lp_end, axis=0) < best - 10))
    one = max(shift.values()) < 0.5 and stuck == 0
    if one:
        verdict = "one mode: an ensemble started across the whole prior ends in the same place"
    else:
        worst = max(shift, key=shift.get)
        verdict = (f"more than one mode suspected: an ensemble started across the prior ends with {worst}'s median "
                   f"{shift[worst]:.1f} sd away and {stuck} of {W} walkers well below the best log posterior")
    return dict(verdict=verdict, unimodal=bool(one), median_shift_sd={k: float(v) for k, v in shift.items()},
                stuck_walkers=stuck, other_medians={k: other.summary[k]["median"] for k in NAMES})
