"""Posterior of (mu, kappa, g, Gamma) at one wavelength: likelihood, emulator, emcee.

Protocol
--------
- `Prior`: independent bounded priors, log-uniform in mu and kappa, uniform
  in g and Gamma (`Prior.around(fit)` is the default box, whose bounds move
  out where the chain piles against them: `pushed_bounds`, `Prior.moved`; a
  bound pair with low == high fixes that parameter).  Coordinates x = (log mu, g, Gamma,
  log kappa), in which the prior is flat.
- `Emulator` / `build_emulator(scene, box, settings, prior)`: the model's R_T,
  T_T of every configuration of the scene as a least-squares Chebyshev series
  in the similarity coordinates u = (log l_tr, <cos>, Gamma, log mu_a)
  (`to_u`) over a box around the point fit (`emulator_box`).  Why an
  emulator: one walk of the paper's three plates costs 0.3 s at 1e3 photons
  on the 2-core CPU, and an effective sample size of 1000 needs about 1e5
  evaluations; the emulator is evaluated for all walkers of a step in one
  compiled call in well under a millisecond.  Why these coordinates: R and T
  of thick plates depend mostly on the transport mean free path and the
  absorption coefficient (the similarity relation), so the box is narrow in
  those and a low degree suffices in the others; in (log mu, g) the same
  accuracy needed a degree and node count that cost three times the walks
  (measured: RMS error 5.5 percent at 405 walks against 2.9 percent at 196).
  Walk points are Halton points of the box whose (mu, g, Gamma) lie in the
  prior widened by a tenth (`walk_points`, `WALK_MARGIN`), so no walk is
  spent far from where the posterior can go.
  Kappa costs nothing: the walks depend on (mu, g, Gamma) only and the
  counts by interaction number give R, T at every mu_a node exactly
  (`_estimate.integrals`).  Common random numbers: every point walks with
  the scene's key, so the emulator is a deterministic function of the seed.
- `validate_emulator`: at random points of the box that lie in the prior, the
  emulator against the walks themselves (same key, same photons); the RMS
  relative discrepancy per value is the emulator's model error.  It contains
  the MC error of the check walks, so it over-counts the emulator's error by
  at most the MC error.
- `Likelihood`: Gaussian errors relative to the true value, data / model - 1
  (with the normalisation -log model), variance per value
  rel^2 + scale_max^2 / 3 + e_model^2 + e_mc^2:  rel the dataset's declared
  relative uncertainty of that value; the paper's per-distribution scale factor
  (uniform in [1 - s, 1 + s], one per integral value as `_synth.Noise` draws it)
  marginalised in the Gaussian approximation, which adds its variance s^2/3;
  e_model the emulator's discrepancy above (its interpolation error and the
  part of the MC error the check walks do not share), e_mc the walks' RMS
  relative MC standard error (common random numbers: the check walks share
  the node walks' key, so the discrepancy misses the error common to both;
  measured on a virtual sample of the calibration benchmark: the emulator
  within 1 percent of a walk at the truth, both up to 4 percent from the
  expected values, against e_mc of 1.3-2 percent).  The paper's angle weights are not used:
  the declared uncertainties say how good each value is.
  Where the scene has a `Shape` (the thinnest plate's normal-incidence BTDF,
  `_sampling.sample_dataset(joint_shape=...)`), its ring means join: the
  emulator carries their logs as further values (one shape walk per kappa
  node: the walk's histograms are for one kappa), and each ring's relative
  residual f_E / (s f_T) - 1 has variance rel^2 + e_model^2 + e_mc^2, rel the
  ring's declared uncertainty (at normal incidence a ring's points are one
  azimuth-averaged value, design.md, not independent measurements), with the
  scale factor s profiled out (the ring means' level is the integrals'
  business; the shape is what pins Gamma on a thin plate).
- `sample(emulator, likelihood, prior, start, settings, checkpoint=...)`: emcee's
  affine-invariant ensemble, `vectorize=True` (all walkers of a step in one
  compiled call), walkers started in a small ball around the point fit, in
  chunks until every parameter's effective sample size reaches the target or
  the step budget is spent.  After every chunk the chain and the sampler's
  random state are written to an .npz checkpoint (atomically: a kill loses at
  most the chunk being run, never the file; emcee's HDF5 backend writes every
  step in place, and a SIGKILL mid-write can leave it unreadable); an
  interrupted run resumes there, and the resumed chain equals the
  uninterrupted one.
- `Posterior`: the chain as `arviz.InferenceData` (mu, kappa, g, Gamma, mean
  cosine), the diagnostics (R-hat over walkers, bulk ESS, emcee's
  autocorrelation time) and a convergence verdict.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from ._devices import check_devices
from ._files import replace_atomically
from ._fit import G_MAX
from ._objective import Scene, model_values, scene_tally, shape_rings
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
        data pin on a thin plate; on thick plates mu and g are free along a
        valley, and `_sampling.sample_wavelength` moves the bounds the chain
        piles against (`pushed_bounds`, `moved`)."""
        return cls(
            mu=(mu / BOUND_STEPS["mu"], mu * BOUND_STEPS["mu"]),
            kappa=(kappa / BOUND_STEPS["kappa"], min(kappa * BOUND_STEPS["kappa"], KAPPA_MAX)),
            g=(min(0.0, g - 0.2), max(0.97, min(g + 0.05, G_MAX))),
            gamma=(1.0, 4.0) if gamma is None else (gamma, gamma),
        )

    def moved(self, pushed) -> "Prior":
        """The box with each bound of `pushed` ((name, 'low'/'high') pairs)
        moved out by `BOUND_STEPS`: mu's by a factor 3, kappa's by a factor 10
        (at most `KAPPA_MAX`), g's low one by 0.3 (at least -G_MAX)."""
        b = {p: list(getattr(self, p)) for p in ("mu", "kappa", "g", "gamma")}
        for name, side in pushed:
            lo, hi = b[name]
            step = BOUND_STEPS[name]
            if name == "g":
                b[name][0] = max(lo - step, -G_MAX)
            elif side == "low":
                b[name][0] = lo / step
            else:
                b[name][1] = min(hi * step, KAPPA_MAX) if name == "kappa" else hi * step
        return Prior(**{k: tuple(v) for k, v in b.items()})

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


# how far `Prior.moved` takes a bound the chain piles against: mu and kappa by
# the factors of `Prior.around`, g's low bound (its high one, 0.97, is where
# the emulator's walks stop: `G_WALK_MAX`) by 0.3
BOUND_STEPS = dict(mu=3.0, kappa=10.0, g=0.3)
KAPPA_MAX = 0.5


def pushed_bounds(prior: Prior, draws_x: np.ndarray, movable=("mu", "kappa", "g"), margin: float = 0.03,
                  share: float = 0.02) -> list[tuple[str, str]]:
    """Bounds of the prior that cut into the posterior and may move: (name,
    'low'/'high') of the `movable` free parameters where more than `share` of
    the draws (x) lie within `margin` of the prior's width from that bound,
    as `box_edges_touched` tests the emulator's box; not g's high bound, nor
    kappa's at `KAPPA_MAX`, nor g's at -G_MAX.  Where mu's bound moves, so
    does kappa's on that side: along the valley kappa follows mu at a fixed
    absorption coefficient (and a wider kappa box costs no walks).

    Why: with thick plates only the transport mean free path and the
    absorption are pinned, and mu and g drift along a valley to the box's
    bounds; a box centred on a point fit that stopped far along it left out the
    truth, and the mean cosine and kappa excluded it at 90 percent (bundled
    PMMA, standard demo, 2026-12-15)."""
    lo, hi = prior.bounds()
    out = []
    for name in movable:
        i = PARAMS.index(name)
        w = hi[i] - lo[i]
        if w <= 0:
            continue
        x = draws_x[:, i]
        if np.mean(x < lo[i] + margin * w) > share and not (name == "g" and prior.g[0] <= -G_MAX):
            out.append((name, "low"))
        if np.mean(x > hi[i] - margin * w) > share and name != "g":
            out.append((name, "high"))
    if "kappa" in movable and lo[3] < hi[3]:
        out += [("kappa", side) for n, side in list(out) if n == "mu" and ("kappa", side) not in out]
    return [(n, side) for n, side in out if (n, side) != ("kappa", "high") or prior.kappa[1] < KAPPA_MAX]


def to_x(mu, kappa, g, gamma) -> np.ndarray:
    return np.array([math.log(mu), g, gamma, math.log(kappa)])


def from_x(x) -> dict:
    x = np.asarray(x, float)
    return dict(mu=np.exp(x[..., 0]), g=x[..., 1], gamma=x[..., 2], kappa=np.exp(x[..., 3]))


# ----------------------------------------------------------------------------
# Settings


@dataclasses.dataclass(frozen=True)
class SampleSettings:
    """The emulator's walks and basis, and the sampler's budget (`SAMPLE_PRESETS`)."""

    photons: int = 4000  # per configuration and walk point
    steps: int = 4000
    points: int = 96  # walk points in the emulator's box (more than its basis: least squares smooths the MC noise)
    degree: int = 4  # total Chebyshev degree in (log l_tr, <cos>, Gamma)
    kappa_nodes: int = 7  # mu_a values per walk point (exact: the same walks)
    kappa_degree: int = 5
    validation: int = 24  # random points where the emulator is checked against walks
    walkers: int = 32
    thin: int = 10  # steps per stored sample (autocorrelation times are ~100-200 steps on the paper's plates)
    chunk: int = 1000  # steps between convergence checks
    max_steps: int = 40_000
    target_ess: int = 1000
    scale_max: float = 0.03  # the paper's per-distribution scale factor, up to 1.03
    precision: str = "float32"
    seed: int = 0
    devices: int = 1  # JAX devices sharing each walk's photons

    def __post_init__(self):
        check_devices(self.devices)
        for k in ("photons", "steps", "points", "degree", "kappa_degree", "validation", "chunk", "max_steps", "target_ess"):
            check_count(k, getattr(self, k))
        check_count("walkers", self.walkers, 8)
        check_count("kappa_nodes", self.kappa_nodes, 2)
        check_count("thin", self.thin)
        for k in ("chunk", "max_steps"):
            if getattr(self, k) % self.thin:
                raise ValueError(f"{k} = {getattr(self, k)} must be a multiple of thin = {self.thin}")
        if self.kappa_degree >= self.kappa_nodes:
            raise ValueError(f"kappa_degree = {self.kappa_degree} must be < kappa_nodes = {self.kappa_nodes}")
        if self.points < 2 * math.comb(self.degree + 3, 3):
            raise ValueError(f"points = {self.points} must be >= {2 * math.comb(self.degree + 3, 3)}, twice the basis of degree {self.degree}")
        check_range("scale_max", self.scale_max, 0, 0.5, high_open=True)


SAMPLE_PRESETS = {
    # quick: fewer walk points, a lower degree and a smaller sampler budget; not
    # fewer photons: at 1e3 (3 percent MC error) the emulator's error, a field
    # correlated across parameters, tilted the posterior and the 90 percent
    # intervals held the truth in only 70-83 percent of 30 virtual samples
    # (`benchmarks/calibration.py`).  At most 30000 steps: on the paper's thick
    # plates the chain's autocorrelation time is ~300 steps (the mu-g valley),
    # and 20000 stopped the bundled PMMA's chain at 15000 kept steps, 48.5 of the
    # 50 times asked (the demo of 2026-12-20; benchmarks/plates.py: 47)
    "quick": SampleSettings(photons=4000, steps=3000, points=48, degree=3, kappa_nodes=5, kappa_degree=4, validation=12,
                            walkers=24, chunk=1000, max_steps=30_000, target_ess=300),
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


def basis_indices(dims: int, degree: int) -> np.ndarray:
    """Exponent tuples (M, dims) of the Chebyshev products of total degree <= degree."""
    grid = np.stack(np.meshgrid(*[np.arange(degree + 1)] * dims, indexing="ij"), -1).reshape(-1, dims)
    return grid[grid.sum(1) <= degree]


def _basis(t, index, xp=np):
    """Chebyshev products at t (P, dims) for exponents `index` (M, dims) -> (P, M)."""
    d = int(index.max()) if index.size else 0
    out = 1.0
    for j in range(index.shape[1]):
        out = out * _chebyshev(t[:, j], max(d, 1), xp)[:, index[:, j]]
    return out if index.shape[1] else xp.ones((t.shape[0], 1))


def fit_series(t_walk, t_kappa, values, index, kappa_degree: int) -> np.ndarray:
    """Least-squares coefficients (M, kappa_degree + 1, V) of values (P, K, V)
    at walk points t_walk (P, dims) in [-1, 1], each at kappa nodes t_kappa
    (P, K): the basis is the Chebyshev products `index` in the walk
    coordinates times T_0..T_kappa_degree in the kappa coordinate."""
    P, K, V = values.shape
    A = _basis(t_walk, index)  # (P, M)
    B = _chebyshev(t_kappa.reshape(-1), kappa_degree).reshape(P, K, -1)  # (P, K, D)
    design = (A[:, None, :, None] * B[:, :, None, :]).reshape(P * K, -1)
    coef, *_ = np.linalg.lstsq(design, values.reshape(P * K, V), rcond=None)
    return coef.reshape(A.shape[1], B.shape[2], V)


def halton(count: int, dims: int, skip: int = 1) -> np.ndarray:
    """The first `count` points of the Halton sequence in [0, 1)^dims (bases 2, 3, 5, 7):
    an even, deterministic cover of a box."""
    out = np.zeros((count, dims))
    for j, base in enumerate((2, 3, 5, 7)[:dims]):
        for i in range(count):
            k, f, r = i + skip, 1.0, 0.0
            while k:
                f /= base
                r += f * (k % base)
                k //= base
            out[i, j] = r
    return out


@jax.jit
def to_u(x):
    """Similarity coordinates u = (log l_tr, <cos>, Gamma, log mu_a) of x =
    (log mu, g, Gamma, log kappa): <cos> the mean cosine, l_tr = mu / (1 -
    <cos>) the transport mean free path (mm), mu_a = kappa / mu the absorption
    per mm.  R and T of a thick plate depend on l_tr and mu_a mostly and on
    <cos>, Gamma at fixed (l_tr, mu_a) weakly (the similarity relation), so a
    box in u is small where the data are informative and a low degree
    suffices where they are not."""
    mc = ghg_mean_cosine(x[..., 1], x[..., 2])
    return jnp.stack([x[..., 0] - jnp.log1p(-mc), mc, x[..., 2], x[..., 3] - x[..., 0]], axis=-1)


@functools.partial(jax.jit, static_argnames="iterations")
def g_of(mean_cosine, gamma, iterations: int = 60):
    """The g of a GHG phase function with that mean cosine and Gamma (bisection:
    the mean cosine grows with g), clipped to [-G_MAX, G_MAX]."""
    mc, gamma = jnp.broadcast_arrays(jnp.asarray(mean_cosine, jnp.float64), jnp.asarray(gamma, jnp.float64))

    def step(_, ab):
        a, b = ab
        m = 0.5 * (a + b)
        below = ghg_mean_cosine(m, gamma) < mc
        return jnp.where(below, m, a), jnp.where(below, b, m)

    a, b = lax.fori_loop(0, iterations, step, (jnp.full_like(mc, -G_MAX), jnp.full_like(mc, G_MAX)))
    return 0.5 * (a + b)


@jax.jit
def from_u(u):
    g = g_of(u[..., 1], u[..., 2])
    log_mu = u[..., 0] + jnp.log1p(-u[..., 1])
    return jnp.stack([log_mu, g, u[..., 2], u[..., 3] + log_mu], axis=-1)


def _mean_cosine_range(prior: Prior) -> tuple[float, float]:
    """The mean cosines the prior allows (over its g and Gamma boxes)."""
    (g_lo, g_hi), (c_lo, c_hi) = prior.g, prior.gamma
    mc = lambda g: [float(ghg_mean_cosine(jnp.float64(g), jnp.float64(c))) for c in (c_lo, c_hi)]
    return min(mc(g_lo)), max(mc(g_hi))


def emulator_box(prior: Prior, start: dict, widths=(2.0, 4.0)) -> tuple[np.ndarray, np.ndarray]:
    """The emulator's box in u around a point fit: l_tr within a factor
    widths[0], mu_a within widths[1], the mean cosine and Gamma over what the
    prior allows, widened by `WALK_MARGIN` (so are its walk points)."""
    wide = widened(prior)
    lo_x, hi_x = wide.bounds()
    x0 = to_x(start["mu"], start["kappa"], start["g"], start.get("gamma", prior.gamma[0]))
    u0 = np.asarray(to_u(jnp.asarray(x0)), float)
    mc_lo, mc_hi = _mean_cosine_range(wide)
    lo = np.array([u0[0] - math.log(widths[0]), mc_lo, lo_x[2], u0[3] - math.log(widths[1])])
    hi = np.array([u0[0] + math.log(widths[0]), mc_hi, hi_x[2], u0[3] + math.log(widths[1])])
    return lo, hi


class Emulator(eqx.Module):
    """R_T, T_T of a scene's C configurations (and, where the scene has a
    `Shape`, the ring means of that plate's normal-incidence BTDF) as a
    Chebyshev series in the similarity coordinates u (`to_u`) over a box:
    products of total degree `degree` in the walk coordinates (log l_tr,
    <cos>, Gamma; Gamma left out when fixed) times a series in log mu_a."""

    lo: Array  # (4,) box in u
    hi: Array
    coef: Array  # (M, kappa_degree + 1, V): of log R (C), then log T (C), then log ring means (rings)
    index: tuple = eqx.field(static=True)  # (M, walk dims) exponents, as nested tuples (hashable)
    walk_dims: tuple = eqx.field(static=True)  # which of u[0..2] vary
    model_error: Array = None  # (V,) relative, from `validate_emulator`
    mc_rel: Array = None  # (V,) RMS relative MC standard error of the walks
    rings: int = eqx.field(static=True, default=0)  # the last `rings` values are the shape's ring means

    def inside(self, x: Array) -> Array:
        u = to_u(x)
        return jnp.all((u >= self.lo[None]) & (u <= self.hi[None]), axis=-1)

    @eqx.filter_jit
    def __call__(self, x: Array) -> Array:
        """(W, 4) of x -> (W, V): R_T's, T_T's, then the ring means."""
        span = jnp.where(self.hi > self.lo, self.hi - self.lo, 1.0)
        t = jnp.clip(2 * (to_u(x) - self.lo[None]) / span[None] - 1, -1, 1)
        A = _basis(t[:, list(self.walk_dims)], np.array(self.index, int).reshape(-1, len(self.walk_dims)), jnp)
        B = _chebyshev(t[:, 3], self.coef.shape[1] - 1, jnp)
        return jnp.exp(jnp.einsum("wm,wd,mdv->wv", A, B, self.coef))


@eqx.filter_jit
def _walk_values(scene: Scene, pts, kappas, photons):
    """Values and their standard errors (P, K, V) at walk points (P, 3) of
    (log mu, g, Gamma), each at its kappas (P, K), one compiled call: R's and
    T's of the C configurations, then the shape's ring means (`shape_rings`;
    their walk is one per kappa, as its histograms are for one kappa)."""

    def one(a):
        p, ks = a
        mu = jnp.exp(p[0])
        tally = scene_tally(scene, mu, p[1], p[2], photons)

        def at(k):
            R, T, Rs, Ts = model_values(scene, tally, k)
            v, e = [R, T], [Rs, Ts]
            if scene.shape is not None:
                f, fs = shape_rings(scene, mu, p[1], p[2], k, photons)
                v, e = v + [f.astype(R.dtype)], e + [fs.astype(R.dtype)]
            return jnp.concatenate(v), jnp.concatenate(e)

        return jax.vmap(at)(ks)

    return lax.map(one, (pts, kappas))


# the settings a chain depends on; the budget (chunk, max_steps, target_ess) may
# change between runs, so that an unconverged chain can be continued
EMULATOR_FIELDS = ("photons", "steps", "points", "degree", "kappa_nodes", "kappa_degree", "precision", "seed")
CHAIN_FIELDS = EMULATOR_FIELDS + ("validation", "walkers", "scale_max")
WALK_BATCH = 16  # walk points per compiled call


def _digest(scene: Scene, box, settings: SampleSettings) -> str:
    """What a walk at a point of the box depends on (the points themselves
    are kept beside the walks: `build_emulator`)."""
    fields = {k: getattr(settings, k) for k in EMULATOR_FIELDS}
    h = hashlib.sha256(json.dumps([fields, [list(x) for x in scene.labels]]).encode())
    shape = () if scene.shape is None else (scene.shape.thickness, scene.shape.f_E, scene.shape.ring_weights)
    for a in (*box, scene.thickness, scene.R_E, scene.T_E, scene.n, jax.random.key_data(scene.key), *shape):
        h.update(np.asarray(a).tobytes())
    return h.hexdigest()[:16]


# the emulator's walks reach this share of the prior's width beyond its bounds:
# a least-squares fit is least accurate at the edge of its points, and the
# truth of 30 virtual samples missed the 90 percent interval most often near a
# prior bound when the points stopped there
WALK_MARGIN = 0.1
# ... except towards g = 1, where R and T steepen: widening the default g prior
# [0, 0.97] to 0.995 raised the emulator's error on the bundled PMMA from 1.5
# to 4.7 percent
G_WALK_MAX = 0.97


def _in_box(x, prior: Prior, dims=slice(None)) -> np.ndarray:
    """Which rows of x (n, 4) lie in the prior's box, in coordinates `dims`."""
    lo, hi = prior.bounds()
    return np.all((x[:, dims] >= lo[dims] - 1e-12) & (x[:, dims] <= hi[dims] + 1e-12), axis=-1)


def widened(prior: Prior, margin: float = WALK_MARGIN) -> Prior:
    """The prior's box widened by `margin` of its width on every side (mu in
    log; g not above G_WALK_MAX unless the prior is, Gamma at least 0.2; kappa
    as it is)."""
    (m0, m1), (g0, g1), (c0, c1) = prior.mu, prior.g, prior.gamma
    f = (m1 / m0) ** margin
    dg, dc = margin * (g1 - g0), margin * (c1 - c0)
    return dataclasses.replace(prior, mu=(m0 / f, m1 * f), g=(max(g0 - dg, -G_MAX), max(g1, min(g1 + dg, G_WALK_MAX))),
                               gamma=(max(c0 - dc, 0.2), c1 + dc))


def walk_points(box, prior: Prior, count: int) -> np.ndarray:
    """`count` points u of the box (Halton, in the varying walk coordinates)
    whose x lies in the prior widened by `WALK_MARGIN`: the walks go only
    where the posterior can, and a little beyond."""
    lo, hi = (np.asarray(b, float) for b in box)
    wide = widened(prior)
    dims = [i for i in range(3) if hi[i] > lo[i]]
    out, skip = [], 1
    while len(out) < count and skip < 10_000 * count:
        h = halton(8 * count, len(dims), skip)
        skip += 8 * count
        u = np.tile(lo, (len(h), 1))
        u[:, dims] = lo[dims] + h * (hi[dims] - lo[dims])
        u[:, 3] = 0.5 * (lo[3] + hi[3])
        x = np.asarray(from_u(jnp.asarray(u)), float)
        out += list(u[_in_box(x, wide, slice(0, 3))])
    if len(out) < count:
        raise ValueError("the emulator's box and the prior barely overlap; widen the prior")
    return np.array(out[:count])


def build_emulator(scene: Scene, box, settings: SampleSettings, prior: Prior, cache: str | None = None, progress=None,
                   reuse=()) -> Emulator:
    """Walk `settings.points` points of `box` (lo, hi) in u that lie in the
    prior (`walk_points`), each at `kappa_nodes` values of mu_a (Lobatto nodes
    of the box's mu_a range, from the same walks), and fit the series.
    `cache`: an .npz file of the walks done so far and their points (written
    after every batch, atomically), so an interrupted build resumes; `reuse`:
    cache files of earlier builds (with other priors).  A walk found in either
    at the same point, made with the same scene, box and settings, is taken
    instead of walked again: with the same key and photons it is the same
    walk.  `progress(done, total)` after every batch."""
    lo, hi = (np.asarray(b, float) for b in box)
    walk_dims = tuple(i for i in range(3) if hi[i] > lo[i])
    index = basis_indices(len(walk_dims), settings.degree)
    u = walk_points((lo, hi), prior, settings.points)
    t_k = _lobatto(settings.kappa_nodes)
    log_mu_a = lo[3] + (t_k + 1) / 2 * (hi[3] - lo[3])
    rings = 0 if scene.shape is None else int(scene.shape.f_E.shape[0])
    V = 2 * len(scene.labels) + rings
    P, K = len(u), settings.kappa_nodes
    digest = _digest(scene, (lo, hi), settings)
    values, rel = np.full((P, K, V), np.nan), np.full((P, K, V), np.nan)
    row = {r.tobytes(): i for i, r in enumerate(u)}
    for path in (cache, *reuse):
        if path and os.path.exists(path):
            with np.load(path) as old:
                if "u" in old and str(old["digest"]) == digest:
                    for j, r in enumerate(old["u"]):
                        i = row.get(r.tobytes())
                        if i is not None and not np.isfinite(values[i]).all():
                            values[i], rel[i] = old["values"][j], old["rel"][j]
    pts = np.asarray(from_u(jnp.asarray(u)), float)[:, :3]  # (log mu, g, Gamma)
    kappas = np.minimum(np.exp(pts[:, :1] + log_mu_a[None, :]), KAPPA_MAX)
    missing = np.flatnonzero(~np.isfinite(values).all(axis=(1, 2)))
    for start in range(0, len(missing), WALK_BATCH):
        idx = missing[start:start + WALK_BATCH]
        values[idx], err = _walk_batch(scene, pts[idx], kappas[idx], settings.photons)
        rel[idx] = err / values[idx]
        if cache:
            replace_atomically(cache, lambda tmp: np.savez(tmp, digest=digest, u=u, values=values, rel=rel), ".tmp.npz")
        if progress:
            progress(P - len(missing) + start + len(idx), P)
    if not (np.isfinite(values).all() and (values > 0).all()):
        raise ValueError("the emulator's walks gave a zero or non-finite R, T or BTDF ring inside its box; narrow the prior")
    span = np.where(hi > lo, hi - lo, 1.0)
    t = 2 * (u - lo) / span - 1
    coef = fit_series(t[:, list(walk_dims)], np.broadcast_to(t_k, (P, K)), np.log(values), index, settings.kappa_degree)
    f64 = lambda a: jnp.asarray(a, jnp.float64)
    return Emulator(lo=f64(lo), hi=f64(hi), coef=f64(coef), index=tuple(map(tuple, index.tolist())), walk_dims=walk_dims, model_error=f64(np.zeros(V)),
                    mc_rel=f64(np.sqrt(np.mean(rel**2, axis=(0, 1)))), rings=rings)


def check_points(emulator: Emulator, prior: Prior, count: int, seed: int) -> np.ndarray:
    """`count` points x drawn uniformly from the emulator's box (in u) that
    also lie in the prior's box: where the posterior can go."""
    lo, hi = np.asarray(emulator.lo), np.asarray(emulator.hi)
    rng = np.random.default_rng([seed, 7])
    out = []
    for _ in range(100):
        x = np.asarray(from_u(jnp.asarray(lo + rng.uniform(size=(64 * count, 4)) * (hi - lo))), float)
        out += list(x[_in_box(x, prior)])
        if len(out) >= count:
            return np.array(out[:count])
    raise ValueError("the emulator's box and the prior barely overlap; widen the prior")


def _walk_batch(scene: Scene, pts, kappas, photons: int):
    """`_walk_values` on at most WALK_BATCH points, padded to that many so that
    every batch (of a K) shares one compilation; (values, standard errors),
    each (points, K, V) numpy."""
    n = len(pts)
    idx = np.concatenate([np.arange(n), np.full(WALK_BATCH - n, n - 1)])
    out = _walk_values(scene, jnp.asarray(pts[idx]), jnp.asarray(kappas[idx], scene.config.dtype), jnp.asarray(photons, jnp.int32))
    return tuple(np.asarray(a, float)[:n] for a in out)


def compare_with_walks(emulator: Emulator, scene: Scene, xs, settings: SampleSettings) -> np.ndarray:
    """Relative discrepancy (P, 2C) of the emulator from walks at points x
    (each at its own kappa, in the build's batch shape: no new compilation)."""
    xs = np.asarray(xs, float)
    direct = []
    for start in range(0, len(xs), WALK_BATCH):
        p = xs[start:start + WALK_BATCH]
        kappas = np.repeat(np.exp(p[:, 3:4]), settings.kappa_nodes, axis=1)
        direct.append(_walk_batch(scene, p[:, :3], kappas, settings.photons)[0][:, 0])
    emu = np.asarray(emulator(jnp.asarray(xs, emulator.coef.dtype)), float)
    return emu / np.concatenate(direct) - 1


def validate_emulator(emulator: Emulator, scene: Scene, prior: Prior, settings: SampleSettings) -> tuple[Emulator, dict]:
    """The emulator against walks at `settings.validation` points
    (`check_points`, seeded by `settings.seed`): returns the emulator with its
    `model_error` set to the RMS relative discrepancy per value, and a report."""
    d = compare_with_walks(emulator, scene, check_points(emulator, prior, settings.validation, settings.seed), settings)
    err = np.sqrt(np.mean(d**2, axis=0))
    report = dict(points=int(len(d)), rms=float(np.sqrt(np.mean(d**2))), max=float(np.max(np.abs(d))),
                  per_value=[float(e) for e in err], mc_rel=[float(e) for e in np.asarray(emulator.mc_rel)],
                  box_lo=[float(v) for v in np.asarray(emulator.lo)], box_hi=[float(v) for v in np.asarray(emulator.hi)])
    return eqx.tree_at(lambda e: e.model_error, emulator, jnp.asarray(err, emulator.coef.dtype)), report


def box_edges_touched(emulator: Emulator, draws_x: np.ndarray, margin: float = 0.03, share: float = 0.02) -> list[tuple[int, str]]:
    """Edges of the emulator's box that cut into the posterior: (coordinate,
    'low'/'high') of l_tr (0) and mu_a (3) where more than `share` of the draws
    lie within `margin` of the box's width from that edge (the other
    coordinates' edges are the prior's)."""
    u = np.asarray(to_u(jnp.asarray(draws_x)), float)
    lo, hi = np.asarray(emulator.lo), np.asarray(emulator.hi)
    out = []
    for i in (0, 3):
        w = hi[i] - lo[i]
        if np.mean(u[:, i] < lo[i] + margin * w) > share:
            out.append((i, "low"))
        if np.mean(u[:, i] > hi[i] - margin * w) > share:
            out.append((i, "high"))
    return out


# ----------------------------------------------------------------------------
# Likelihood


class Likelihood(eqx.Module):
    """Relative Gaussian errors of the scene's integral values and, where the
    emulator has them, of the shape plate's BTDF ring means with their scale
    factor profiled out (module docstring)."""

    E: Array  # (2C,) the data: R_E's then T_E's
    var: Array  # (2C,) relative variance per value
    f_E: Array = None  # (rings,) measured ring means
    var_f: Array = None  # (rings,) their relative variance

    @classmethod
    def of(cls, scene: Scene, emulator: Emulator, scale_max: float, data_rel=None) -> "Likelihood":
        """`data_rel` overrides the scene's declared relative uncertainties (2C,)."""
        rel = np.asarray(scene.rel_uncertainty if data_rel is None else data_rel, float)
        C2 = rel.size
        # the walks' own MC error counts apart from the emulator's discrepancy:
        # the check walks share the node walks' key (common random numbers),
        # so the discrepancy cannot see the error common to both
        err2 = np.asarray(emulator.model_error, float) ** 2 + np.asarray(emulator.mc_rel, float) ** 2
        var = rel**2 + scale_max**2 / 3 + err2[:C2]
        dt = emulator.coef.dtype
        shape = {}
        if emulator.rings:
            shape = dict(f_E=jnp.asarray(scene.shape.f_E, dt),
                         var_f=jnp.asarray(np.asarray(scene.shape.rel, float) ** 2 + err2[C2:], dt))
        return cls(E=jnp.asarray(np.concatenate([scene.R_E, scene.T_E]), dt), var=jnp.asarray(var, dt), **shape)

    def __call__(self, model: Array) -> Array:
        # errors relative to the true value (the model), as the instrument's are
        # and `_synth.Noise` draws them: data / model - 1 over the model's scale,
        # with the Gaussian's normalisation -log(model / data).  Relative to the
        # data instead, values that came out low would weigh more and pull the
        # model low, and 1 - R - T up (measured over the calibration's 60
        # virtual samples: kappa's posterior median 9 percent high on average)
        C2 = self.E.shape[0]
        y = self.E[None] / model[:, :C2]  # data / model
        out = -0.5 * jnp.sum((y - 1) ** 2 / self.var[None], axis=-1) + jnp.sum(jnp.log(y), axis=-1)
        if self.f_E is None:
            return out
        # the ring means up to the distribution's scale factor s, at the value
        # that maximises their likelihood (a flat prior on s would add a factor
        # that moves by a few percent across a posterior)
        w = 1 / self.var_f[None]
        y = self.f_E[None] / model[:, C2:]
        y = y / ring_scale(y, w, jnp)
        return out - 0.5 * jnp.sum(w * (y - 1) ** 2, axis=-1) + jnp.sum(jnp.log(y), axis=-1)


def ring_scale(y, w, xp=np):
    """The scale factor s (W, 1) of the model's ring means that maximises the
    rings' likelihood (`Likelihood`), from y (W, rings), the measured over the
    model's ring means, and weights w = 1 / relative variance: 1 / s is the
    positive root of q^2 sum(w y^2) - q sum(w y) - rings = 0."""
    a = xp.sum(w * y * y, axis=-1, keepdims=True)
    b = xp.sum(w * y, axis=-1, keepdims=True)
    return 2 * a / (b + xp.sqrt(b * b + 4 * a * y.shape[-1]))


@eqx.filter_jit
def log_posterior(emulator: Emulator, like: Likelihood, lo_x: Array, hi_x: Array, x: Array) -> Array:
    """(W, 4) -> (W,): log likelihood inside the prior box (flat there) and the
    emulator's, -inf outside (`box_edges_touched` says if that cut matters)."""
    inside = jnp.all((x >= lo_x[None]) & (x <= hi_x[None]), axis=-1) & emulator.inside(x)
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
    steps: int  # steps per walker in the chain (burn-in included; one in `thin` stored)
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


def _lp_function(emulator, like, prior: Prior):
    lo, hi = prior.bounds()
    free = prior.free
    bounds = jnp.asarray(lo), jnp.asarray(hi)
    # the emulator and likelihood closed over: a call passes one array, not
    # their pytrees (measured, bundled PMMA, quick: 0.27 ms per call of 12
    # walkers against 0.43 through `log_posterior`'s filter_jit; the same chain)
    at = jax.jit(lambda X: log_posterior(emulator, like, *bounds, X))

    def lp(xs):
        X = np.tile(lo, (len(xs), 1))
        X[:, free] = xs
        return np.asarray(at(jnp.asarray(X)), float)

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
# convergence: ESS at the target and the kept chain at least 50 autocorrelation
# times (emcee's rule: the walkers of an ensemble are not independent chains,
# so R-hat over them is a guard against walkers that never mixed, not the test;
# measured on the bundled PMMA: R-hat of the undetermined Gamma still 1.012
# after 40000 steps with an ESS of 3000)
RHAT_MAX = 1.05
# multimodality: walkers within this of the best log posterior have joined the main mode
JOIN_LP = 10.0


def _ess(draws: dict, names) -> dict:
    import arviz as az

    ds = az.convert_to_dataset({k: draws[k] for k in names})
    ess = az.ess(ds)
    return {k: float(ess[k]) for k in names}


def _verdict(x, lo, hi, log: bool = False) -> str:
    """Is a free parameter constrained by the data, undetermined (its 90
    percent interval spans most of the prior) or pushed against a bound (in
    coordinates x, flat prior on [lo, hi]; `log`: x is the log of the
    parameter)?  "Constrained" says only that the data narrow it, and a prior
    whose bounds moved out may be wide: for mu and kappa the verdict also says
    what factor the interval spans (0.030-0.59 mm read "constrained" on the
    bundled PMMA, 2026-12-18)."""
    w = hi - lo
    near_lo, near_hi = np.mean(x < lo + 0.05 * w), np.mean(x > hi - 0.05 * w)
    if near_lo > 0.15 or near_hi > 0.15:
        return f"against the {'low' if near_lo > near_hi else 'high'} bound of the prior"
    q05, q95 = np.quantile(x, [0.05, 0.95])
    if q95 - q05 > 0.75 * w:
        return "undetermined: the 90 percent interval spans most of the prior"
    span = f", a factor {math.exp(q95 - q05):.3g} from end to end," if log else ""
    return f"constrained: the 90 percent interval{span} is narrower than the prior"


# a parameter correlated beyond this with one the data leave to the prior has
# an interval that holds only within the prior's range of that one
CONDITIONAL_CORRELATION = 0.3


def _mark_conditional(summary: dict, names, corr):
    """Append to the verdicts of parameters (and of the mean cosine) correlated
    with a free one that is not constrained (undetermined, or against a prior
    bound) that their intervals are conditional on the prior's range of it.

    Why: the prior box is centred on the point fit; where the data do not pin
    mu and the fit stopped far along the mu-g valley, the box cut off the
    truth, and the mean cosine and kappa, which move with mu along that valley,
    excluded it at 90 percent (bundled PMMA, standard demo, 2026-12-15)."""
    names = list(names)
    loose = [k for k in names if not summary[k].get("verdict", "constrained").startswith(("constrained", "fixed"))]
    for k in names:
        if k in loose:
            continue
        tied = [q for q in loose if abs(corr[names.index(k)][names.index(q)]) > CONDITIONAL_CORRELATION]
        if tied:
            cond = f"conditional on the prior's range of {' and '.join(tied)}, which the data leave open"
            summary[k]["verdict"] = f"{summary[k]['verdict']}; {cond}" if summary[k].get("verdict") else cond


def _load_chain(path: str | None, W: int, D: int):
    """An emcee memory backend holding the checkpoint at `path` (empty if none)."""
    import emcee

    store = emcee.backends.Backend()
    store.reset(W, D)
    if path and os.path.exists(path):
        with np.load(path) as f:
            if f["chain"].shape[1:] != (W, D):
                raise ValueError(f"checkpoint {path}: holds a chain of {f['chain'].shape[1:]} (walkers, dims), "
                                 f"not ({W}, {D}); remove it or choose another --out")
            store.chain, store.log_prob, store.accepted = (np.array(f[k]) for k in ("chain", "log_prob", "accepted"))
            store.iteration = len(store.chain)
            store.random_state = ("MT19937", np.array(f["rng_keys"]), int(f["rng_pos"]), int(f["rng_has_gauss"]),
                                  float(f["rng_gauss"]))
    return store


def _save_chain(store, path: str):
    it = store.iteration
    _, keys, pos, has_gauss, gauss = store.random_state
    replace_atomically(path, lambda tmp: np.savez(
        tmp, chain=store.chain[:it], log_prob=store.log_prob[:it], accepted=store.accepted,
        rng_keys=keys, rng_pos=pos, rng_has_gauss=has_gauss, rng_gauss=gauss), ".tmp.npz")


def sample(emulator: Emulator, like: Likelihood, prior: Prior, start: dict, settings: SampleSettings,
           checkpoint: str | None = None, progress=None, stop=None) -> Posterior:
    """emcee with `settings.walkers` walkers from a ball around `start`
    {mu, kappa, g, gamma}, in chunks of `settings.chunk` steps until the chain
    converges (`summarize`: after a burn-in of a quarter of the chain, every
    parameter's bulk ESS reaches `settings.target_ess`, the kept steps are at
    least 50 autocorrelation times and R-hat over walkers is at most
    `RHAT_MAX`) or
    `settings.max_steps` is reached.  `checkpoint`: an .npz file that keeps
    the chain after every chunk (module docstring); a chain found there is
    continued.  `progress(steps, max_steps, min_ess)` after each chunk;
    `stop(posterior)`, if given, also ends the chain after a chunk where it
    is true (a box to be widened: why run on in it)."""
    import emcee

    lo, hi = prior.bounds()
    free = prior.free
    D, W = int(free.sum()), settings.walkers
    if D == 0:
        raise ValueError("prior: every parameter is fixed; nothing to sample")
    lp = _lp_function(emulator, like, prior)
    store = _load_chain(checkpoint, W, D)
    fresh = store.iteration == 0
    sampler = emcee.EnsembleSampler(W, D, lp, vectorize=True, backend=store)
    rng = np.random.default_rng([settings.seed, 11])
    x0 = to_x(start["mu"], start["kappa"], start["g"], start.get("gamma", lo[2]))
    state = emcee.State(_ball(x0, lo, hi, free, W, rng), random_state=np.random.RandomState(settings.seed).get_state()) if fresh else None
    thin = settings.thin
    while True:
        it = store.iteration * thin  # steps
        if it > 0:
            post = summarize(store.get_chain(), store.get_log_prob(), float(np.mean(store.accepted / store.iteration)), prior, settings)
            if progress:
                progress(it, settings.max_steps, min(v["ess"] for v in post.summary.values() if v["ess"] is not None))
            if post.converged or it >= settings.max_steps or (stop and stop(post)):
                return post
        sampler.run_mcmc(state, min(settings.chunk, settings.max_steps - it) // thin, thin_by=thin, progress=False)
        state = None
        if checkpoint:
            _save_chain(store, checkpoint)


def summarize(chain, log_prob, acceptance, prior: Prior, settings: SampleSettings) -> Posterior:
    """A Posterior from an emcee chain (stored samples, walkers, free dims),
    one sample per `settings.thin` steps; steps and autocorrelation times are
    reported in steps."""
    import arviz as az
    import emcee

    lo, hi = prior.bounds()
    free = prior.free
    stored = chain.shape[0]
    discard = stored // 4
    kept = chain[discard:]
    steps = stored * settings.thin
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
            entry.update(r_hat=float(rhat[k]), ess=ess[k], tau=float(tau) * settings.thin)
            if k in xs:
                i = PARAMS.index(k)
                entry["verdict"] = _verdict(xs[k].ravel(), lo[i], hi[i], LOG[i])
        summary[k] = entry
    M = np.array([draws[k].ravel() for k in free_names])
    corr = np.corrcoef(M) if len(free_names) > 1 else np.ones((1, 1))
    _mark_conditional(summary, free_names, corr)
    sampled = [k for k in NAMES if summary[k]["r_hat"] is not None]
    worst_rhat = max(summary[k]["r_hat"] for k in sampled)
    worst_ess = min(summary[k]["ess"] for k in sampled)
    worst_tau = max(summary[k]["tau"] for k in sampled) / settings.thin  # in stored samples
    why = []
    if worst_ess < settings.target_ess:
        why.append(f"ESS {worst_ess:.0f} < target {settings.target_ess}")
    if worst_rhat > RHAT_MAX:
        why.append(f"R-hat {worst_rhat:.3f} > {RHAT_MAX}")
    if kept.shape[0] < 50 * worst_tau:
        why.append(f"{kept.shape[0] * settings.thin} steps kept < 50 autocorrelation times ({worst_tau * settings.thin:.0f} steps each)")
    status = "converged" if not why else "not converged: " + "; ".join(why)
    discard *= settings.thin
    idata.posterior.attrs.update(status=status, steps=int(steps), discard=int(discard), thin=int(settings.thin),
                                 prior=json.dumps(prior.to_dict()))
    return Posterior(idata=idata, summary=summary, correlation=dict(names=free_names, matrix=corr.tolist()),
                     converged=not why, status=status, steps=int(steps), discard=int(discard), acceptance=float(acceptance))


def multimodality(emulator: Emulator, like: Likelihood, prior: Prior, main: Posterior, settings: SampleSettings) -> dict:
    """A second ensemble started from draws across the whole prior box, run
    as long as the main chain.  Its walkers that end within 10 of the best log
    posterior (`JOIN_LP`) are compared with the main chain: medians within half
    a posterior sd mean one mode carries the posterior.  Walkers that end lower
    sit where the posterior density is below e^-10 of its peak: a local
    maximum or a slow walker, with a negligible share of the probability
    either way; the verdict counts them.  A second solution of comparable
    probability shows as a shift of the joined walkers' medians."""
    import emcee

    lo, hi = prior.bounds()
    free = prior.free
    D, W = int(free.sum()), settings.walkers
    rng = np.random.default_rng([settings.seed, 13])
    p0 = lo[free] + rng.uniform(size=(W, D)) * (hi - lo)[free]
    sampler = emcee.EnsembleSampler(W, D, _lp_function(emulator, like, prior), vectorize=True)
    # walkers that start outside the emulator's box have log posterior -inf; a
    # proposal that is -inf too gives emcee -inf - (-inf) = NaN, rejected as it
    # should be: not worth numpy's warning on the user's screen
    with np.errstate(invalid="ignore"):
        sampler.run_mcmc(emcee.State(p0, random_state=np.random.RandomState(settings.seed + 1).get_state()), main.steps // settings.thin,
                         thin_by=settings.thin, progress=False)
    chain, lp = sampler.get_chain(), sampler.get_log_prob()
    best = max(float(np.max(main.idata.sample_stats["lp"].values)), float(np.max(lp)))
    end = lp[-max(1, lp.shape[0] // 4):]
    joined = np.median(end, axis=0) >= best - JOIN_LP
    stuck = int(W - joined.sum())
    if joined.sum() < 2:
        return dict(verdict=f"inconclusive: only {int(joined.sum())} of {W} walkers started across the prior reached the best region",
                    unimodal=False, median_shift_sd={}, stuck_walkers=stuck)
    kept = chain[chain.shape[0] // 4:, joined]
    draws = _draws(kept, lo, free)
    shift = {k: abs(float(np.median(draws[k])) - main.summary[k]["median"]) / max(main.summary[k]["sd"], 1e-300)
             for k in main.correlation["names"]}
    one = max(shift.values()) < 0.5
    if one:
        verdict = "one mode carries the posterior: an ensemble started across the whole prior ends in the same place"
        if stuck:
            verdict += (f" ({stuck} of {W} of its walkers stopped where the log posterior is more than {JOIN_LP:g} below its best, "
                        "a negligible share of the probability)")
    else:
        worst = max(shift, key=shift.get)
        verdict = (f"a second mode is suspected: walkers started across the prior reach the best log posterior with "
                   f"{worst}'s median {shift[worst]:.1f} sd from the main chain's")
    return dict(verdict=verdict, unimodal=bool(one), median_shift_sd={k: float(v) for k, v in shift.items()}, stuck_walkers=stuck)

