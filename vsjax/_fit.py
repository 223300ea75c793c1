"""Point fits at one wavelength: (mu, kappa, g) for a fixed Gamma.

Protocol: `fit_wavelength(scene, gamma, start, settings)` -> `PointFit`.

Methods (`FitSettings.method`):

- ``"gauss-newton"`` (default): Gauss-Newton on the residual vector over
  (log mu, atanh g), kappa profiled, with a secant Jacobian (`_gauss_newton`),
  then a parabola of Phi along the direction the data pin least
  (`_along_valley`), which the secant cannot see through the MC jitter; the
  same scan widens the reported uncertainty along that direction where it
  refutes the linearisation (`_valley_sigma`).
- ``"profile"``: Nelder-Mead over (log mu, atanh g) with kappa profiled
  out: for each (mu, g) the walks are run once and the kappa that minimises Phi
  is found from the same counts (`_objective.profile_kappa`), a 2-D search.
- ``"nelder-mead"``: the paper's 3-D Nelder-Mead over (log mu, logit kappa,
  atanh g), kept as the reference.

Measured (`benchmarks/fit.py --quick`: three thin plates, 8e3 photons, data
from 4e4 photons with another seed, 2026-12-15): Gauss-Newton 44 evaluations
(43 since a fit walks no point twice, `Walked`, with the same numbers),
mu 3.3 percent off (MC sigma 8.8; on model seeds 1 and 2 +0.6 and +19.6
percent, 49 and 56 evaluations); the profiled Nelder-Mead 268 evaluations, 7
percent off and still moving along the mu-g valley (the direction the data pin
least) when its restarts ran out; the paper's 3-D Nelder-Mead 391 evaluations,
stalled 77 percent away in a pit of the jittery common-random-number surface.

Stages: a first search with `photons_start` photons per configuration and a
wide simplex, then one with `photons` from its optimum with a narrow simplex,
then restarts from a fresh simplex around the optimum (the paper restarts
because MC noise can stop Nelder-Mead early) until a restart no longer improves
Phi by more than `rtol` relative, at most `restarts` times.  The photon count
is a traced argument: every stage reuses one compilation, and by common random
numbers the first photons of every stage are the same walks, so the surface
only sharpens.  Stopping below the MC noise is pointless: the default tolerance
(1e-3 in log mu and atanh g, i.e. 0.1 percent in mu) sits below the parameter
scatter that the standard preset's MC noise causes.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._devices import check_devices
from ._objective import (
    SHAPE_PHOTONS, Scene, joint_terms, model_values, phi, profile_kappa, residuals, scene_step_cap, scene_tally,
)
from ._phase import ghg_mean_cosine
from ._slab import check_count, check_range

METHODS = ("gauss-newton", "profile", "nelder-mead")

# a start when nothing better is known: a milky plastic
DEFAULT_START = dict(mu=0.1, kappa=1e-3, g=0.7)

# g is kept inside (-G_MAX, G_MAX): the walk's phase sampling is exact there
G_MAX = 0.995
# forward-difference step of the Gauss-Newton Jacobian in log mu and atanh g:
# wide against the scale over which common-random-number walks decorrelate
# (~1 percent), small against the curvature of R and T (the secant's bias
# moves the fixed point by about FD_STEP/2 times the residuals' second over
# first derivative, in units of the parameter's standard deviation: a few
# percent of it where that ratio is of order one).  Measured 2026-12-21
# (the quick demo's cold search fit, the shape walks joined): at 0.05 ten
# iterations crept along the valley (short steps, as noisy secants give) to
# Phi 0.234; at 0.1 three converged, to Phi 0.120
FD_STEP = 0.1


@dataclasses.dataclass(frozen=True)
class FitSettings:
    """How hard to search (see the module docstring); `FIT_PRESETS` has named ones."""

    photons: int = 20_000
    photons_start: int = 2_500
    steps: int = 4000
    restarts: int = 2
    rtol: float = 1e-3
    max_steps: int = 200
    step_start: float = 0.15
    step_final: float = 0.03
    method: str = "gauss-newton"
    precision: str = "float32"
    seed: int = 0
    devices: int = 1  # JAX devices sharing each walk's photons (the same counts as one)

    def __post_init__(self):
        check_count("photons", self.photons)
        check_devices(self.devices)
        check_count("photons_start", self.photons_start)
        check_count("steps", self.steps)
        check_count("max_steps", self.max_steps)
        check_count("restarts", self.restarts, 0)
        check_range("rtol", self.rtol, 0, 1, low_open=True, high_open=True)
        if self.method not in METHODS:
            raise ValueError(f"method = {self.method!r} must be one of {METHODS}")
        if self.photons_start > self.photons:
            raise ValueError(f"photons_start = {self.photons_start} must be <= photons = {self.photons}")


FIT_PRESETS = {
    "quick": FitSettings(photons=5_000, photons_start=1_000, steps=3000, restarts=1, rtol=3e-3),
    "standard": FitSettings(),
    "precise": FitSettings(photons=100_000, photons_start=10_000, steps=6000, restarts=3, rtol=3e-4),
}


# `auto` (`auto_settings`): the model's standard error on every R and T is
# this fraction of the data's relative uncertainty, so the MC adds at most
# (1 + 0.1^2)^(1/2) - 1 = 0.5 percent to the fit's error bars
AUTO_FRACTION = 0.1
AUTO_PILOT_PHOTONS = 4000
AUTO_MIN_PHOTONS = 2000


def auto_settings(make_scene, gamma: float, start: dict | None = None, fraction: float = AUTO_FRACTION,
                  base: FitSettings | None = None) -> tuple[FitSettings, dict]:
    """The `auto` preset: photons so that the model's standard error on every
    R and T is `fraction` of the data's relative uncertainty, and the step cap
    where the walks, continued in chunks of 500 steps, leave inside a weight
    below a tenth of that standard error (so truncation biases nothing the fit
    can see; `_objective.scene_step_cap`).

    `make_scene(photons, steps)` builds the scene (`build_scene` with the
    dataset's options); the pilot walks (`AUTO_PILOT_PHOTONS`) run at `start`
    (default `DEFAULT_START`).  **Returns:** (settings, a report of the pilot)."""
    check_range("fraction", fraction, 0, 1, low_open=True)
    base = base or FIT_PRESETS["standard"]
    start = {**DEFAULT_START, **(start or {})}
    pilot = AUTO_PILOT_PHOTONS
    scene = make_scene(pilot, base.steps)
    _, R, T, Rs, Ts, *_ = evaluate(scene, start["mu"], start["kappa"], start["g"], gamma, pilot)
    u = np.asarray(scene.rel_uncertainty, float)
    target = fraction * u * np.concatenate([R, T])  # absolute stderr wanted, per value
    steps, residual = scene_step_cap(scene, start["mu"], start["kappa"], start["g"], gamma, pilot, 0.1 * float(target.min()))
    per_photon = np.concatenate([Rs, Ts]) * math.sqrt(pilot)
    need = int(np.max((per_photon / target) ** 2))
    photons = max(AUTO_MIN_PHOTONS, int(math.ceil(1.1 * need / 1000) * 1000))  # 10 % margin on the pilot's estimate
    # the first stage at an eighth of the photons, as the fixed presets
    settings = dataclasses.replace(base, photons=photons, photons_start=min(photons, max(base.photons_start, photons // 8)),
                                   steps=steps)
    report = dict(fraction=fraction, pilot_photons=pilot, start=start, gamma=float(gamma), photons=photons, steps=steps,
                  residual_max=residual, target_stderr_min=float(target.min()),
                  labels=[f"{p} {a:g}" for p, a in scene.labels], relative_uncertainty=u.tolist(),
                  stderr_at_photons=(per_photon / math.sqrt(photons)).tolist(), configurations=len(R))
    return settings, report


@dataclasses.dataclass
class PointFit:
    """One wavelength's fit for a fixed Gamma."""

    mu: float
    kappa: float
    g: float
    gamma: float
    mean_cosine: float
    phi: float
    status: str  # "converged" or "max_restarts" or "failed: ..."
    evaluations: int
    wall_s: float
    R_T: np.ndarray
    T_T: np.ndarray
    R_stderr: np.ndarray
    T_stderr: np.ndarray
    residuals: np.ndarray  # (2C,): sqrt(w) (model/data - 1), R's then T's
    stages: list
    uncertainty: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("mu", "kappa", "g", "gamma", "mean_cosine", "phi", "status", "evaluations", "wall_s")}
        for k in ("R_T", "T_T", "R_stderr", "T_stderr", "residuals"):
            out[k] = [float(x) for x in getattr(self, k)]
        out["stages"] = self.stages
        out["uncertainty"] = self.uncertainty
        return out


# ----------------------------------------------------------------------------
# Parametrisation: unconstrained coordinates, shifted to start at 1


def _logit(k):
    return math.log(k) - math.log1p(-k)


def _to_theta(mu, kappa, g, method):
    g = min(max(g, -G_MAX + 1e-6), G_MAX - 1e-6)
    if method != "nelder-mead":
        return np.array([math.log(mu), math.atanh(g)])
    kappa = min(max(kappa, 1e-7), 1 - 1e-7)
    return np.array([math.log(mu), _logit(kappa), math.atanh(g)])


def _params(theta, method):
    """(mu, kappa or None, g) from unconstrained coordinates (jnp)."""
    g = jnp.clip(jnp.tanh(theta[-1]), -G_MAX, G_MAX)
    kappa = None if method != "nelder-mead" else 1 / (1 + jnp.exp(-theta[1]))
    return jnp.exp(theta[0]), kappa, g


def _objective(theta, args):
    """Phi at unconstrained coordinates theta; aux: the kappa used."""
    scene, gamma, photons, method = args
    mu, kappa, g = _params(theta, method)
    tally = scene_tally(scene, mu, g, gamma, photons)
    if method != "nelder-mead":
        kappa, _ = profile_kappa(scene, tally)
    r, _ = joint_terms(scene, tally, mu, kappa, g, gamma, photons)
    f = jnp.sum(r * r)
    return jnp.where(jnp.isfinite(f), f, jnp.inf), kappa


def _shifted(y, args):
    fn, fn_args, origin = args
    return fn(origin + jnp.stack(y) - 1, fn_args)


def nelder_mead(fn, fn_args, theta0, step: float, rtol: float, max_steps: int = 200):
    """Minimise fn(theta, fn_args) -> (f, aux) with optimistix's Nelder-Mead from
    a simplex of size `step` around theta0 (see the module NOTE); `fn` must be a
    module-level function (it is part of the compiled program's cache key).

    **Returns:** (theta, f, evaluations, ok)."""
    theta0 = np.asarray(theta0, dtype=float)
    dim = theta0.size
    # the start y = 1 in every coordinate; optimistix puts vertex i at
    # y + (adelta + rdelta y_i) e_i, so rdelta is the simplex size
    solver = optx.NelderMead(rtol=rtol, atol=1e-12, rdelta=step, adelta=0.0)
    y0 = tuple(jnp.ones(()) for _ in range(dim))
    sol = optx.minimise(
        _shifted, solver, y0, (fn, fn_args, jnp.asarray(theta0)), has_aux=True, max_steps=max_steps, throw=False,
    )
    f_best, best, _ = sol.state.best
    theta = theta0 + np.asarray(jnp.stack(best)) - 1
    stats = sol.stats
    # every step evaluates two points; a shrink re-evaluates the simplex
    evaluations = (dim + 1) + 2 * int(stats["num_steps"]) + (dim + 1) * int(stats.get("num_shrinkages", 0))
    return theta, float(f_best), evaluations, bool(sol.result == optx.RESULTS.successful)


def _nelder_mead(scene, gamma, photons, theta0, step, settings, rtol):
    args = (scene, jnp.asarray(gamma, float), jnp.asarray(photons, jnp.int32), settings.method)
    return nelder_mead(_objective, args, theta0, step, rtol, settings.max_steps)


# ----------------------------------------------------------------------------
# Walks at points (log mu, atanh g): one compiled program per scene

# points per call of `_points`: Gauss-Newton's centre and its two secant points
POINTS_PER_CALL = 3


@eqx.filter_jit
def _points(scene, gamma, thetas, keys, counts, shape, kappas, profile):
    """At each point theta = (log mu, atanh g), with its own key and photon
    count: the walks' tally, kappa (profiled from them where `profile`, else
    the given one), the joint residuals and their standard deviations
    (`joint_terms`; the shape's walks only where `shape`, else they follow no
    photons and its terms are NaN).  Every walk of a fit goes through this one
    program: a second program with its own copy of the walk cost 7-15 s more
    of compiling on rough faces."""

    def one(a):
        theta, key, count, with_shape, kappa, prof = a
        s = eqx.tree_at(lambda s: s.key, scene, key)
        mu, _, g = _params(theta, "profile")
        tally = scene_tally(s, mu, g, gamma, count)
        profiled, _ = profile_kappa(s, tally)
        kappa = jnp.where(prof, profiled, kappa.astype(profiled.dtype))
        r, sigma = joint_terms(s, tally, mu, kappa, g, gamma, jnp.where(with_shape, count, 0))
        return tally, kappa, r, sigma

    return jax.lax.map(one, (thetas, keys, counts, shape, kappas, profile))


def walks_at(scene: Scene, gamma, thetas, photons, keys=None, kappa=None, shape: bool = True):
    """`_points` at any number of points, in calls of `POINTS_PER_CALL` (the
    last padded with walks of no photons, which cost nothing).  `photons` and
    `kappa` per point or one for all; `keys` per point (default the scene's);
    `kappa=None` profiles it.  Returns (tallies, kappas, residuals, their
    standard deviations), the leading axis the points'."""
    thetas = np.atleast_2d(np.asarray(thetas, float))
    m = len(thetas)
    keys = [scene.key] * m if keys is None else list(keys)
    pad = -m % POINTS_PER_CALL
    thetas = np.concatenate([thetas, np.repeat(thetas[-1:], pad, axis=0)])
    keys = jnp.stack(keys + [keys[-1]] * pad)
    counts = np.concatenate([np.broadcast_to(np.asarray(photons, np.int32), (m,)), np.zeros(pad, np.int32)])
    kappas = np.broadcast_to(np.asarray(0.5 if kappa is None else kappa, float), (m + pad,))
    profile = np.full(m + pad, kappa is None)
    shapes = np.full(m + pad, bool(shape))
    g_ = jnp.asarray(gamma, float)
    calls = [
        _points(scene, g_, *(jnp.asarray(x[i:i + POINTS_PER_CALL]) for x in (thetas, keys, counts, shapes, kappas, profile)))
        for i in range(0, m + pad, POINTS_PER_CALL)
    ]
    # joined on the host: eager slices of device arrays compile a program per shape
    return jax.tree_util.tree_map(lambda *x: np.concatenate(x)[:m], *jax.device_get(calls))


@eqx.filter_jit
def _values(scene, tally, kappa):
    R, T, Rs, Ts = model_values(scene, tally, kappa)
    return R, T, Rs, Ts, phi(scene, R, T), residuals(scene, R, T)


def evaluate(scene: Scene, mu, kappa, g, gamma, photons):
    """(kappa, R_T, T_T, R_stderr, T_stderr, Phi, residuals) at given parameters;
    `kappa=None` profiles it from the same walks."""
    theta = _to_theta(mu, 0.5, g, "profile")
    tally, kappas, _, _ = walks_at(scene, gamma, theta, photons, kappa=kappa, shape=False)
    tally = jax.tree_util.tree_map(lambda x: x[0], tally)
    out = _values(scene, tally, kappas[0])
    return (float(kappas[0]), *(np.asarray(x, float) for x in out[:4]), float(out[4]), np.asarray(out[5], float))


def fit_chi2(scene: Scene, fit: "PointFit", photons: int, streams=(None,)) -> tuple[list[float], int]:
    """chi^2 of the scene's joint residuals (`_objective.joint_terms`) at a fit,
    on each of `streams` (None: the scene's key; s: the key folded with s),
    and the number of residuals."""
    keys = [scene.key if s is None else jax.random.fold_in(scene.key, s) for s in streams]
    theta = _to_theta(fit.mu, fit.kappa, fit.g, "profile")
    *_, r, sigma = walks_at(scene, fit.gamma, [theta] * len(keys), photons, keys=keys, kappa=fit.kappa)
    chi2 = np.sum((np.asarray(r, float) / np.asarray(sigma, float)) ** 2, axis=1)
    return [float(c) for c in chi2], 2 * len(scene.labels) + (0 if scene.shape is None else int(scene.shape.f_E.size))


class Walked(dict):
    """The profiled walks a fit has run, by (photons, theta): a fit comes back
    to points it walked (a held-g descent's optimum starts the free one; the
    Jacobian is taken at a descent's optimum), and the same key, photons and
    point give the same counts, so they are looked up instead of walked again.
    One per fit: the scene and Gamma are fixed."""

    @staticmethod
    def key(photons, theta):
        return int(photons), np.asarray(theta, float).tobytes()


def _profiled_points(scene, gamma, photons, thetas, walked: Walked | None = None):
    """Residual vectors, Phi and the residuals' standard deviations at several
    (log mu, atanh g), kappa profiled; points found in `walked` are not walked
    again, the new ones are added to it."""
    thetas = np.atleast_2d(np.asarray(thetas, float))
    walked = Walked() if walked is None else walked
    new = [t for t in thetas if Walked.key(photons, t) not in walked]
    if new:
        out = walks_at(scene, gamma, new, photons)
        for k, t in enumerate(new):
            walked[Walked.key(photons, t)] = jax.tree_util.tree_map(lambda x: x[k], out)
    _, _, r, sigma = zip(*(walked[Walked.key(photons, t)] for t in thetas))
    r = np.asarray(r, float)
    return r, np.sum(r * r, axis=1), np.asarray(sigma, float)


# central-difference step of the Jacobian in log mu and atanh g: the weakest
# direction moves R and T by only ~0.05 percent per percent on the paper's
# plates, so a narrow difference would be dominated by the jitter of the
# common-random-number surface (see `_uncertainty`); R and T are smooth enough
# in log mu and atanh g for 20 percent
UNCERTAINTY_STEP = 0.2
_KAPPA_STEP = 0.05  # in logit kappa; exact up to rounding (the same counts)


@eqx.filter_jit
def _jacobians(scene, tallies, kappa):
    """(R, T, R_stderr, T_stderr) of the first tally, and the two Jacobians of
    `_linearized` from the other eight."""
    h = UNCERTAINTY_STEP
    E = jnp.concatenate([scene.R_E, scene.T_E])
    rel = lambda v: jnp.concatenate([v[0], v[1]]).astype(E.dtype) / E
    tally = jax.tree_util.tree_map(lambda x: x[0], tallies)
    centre = model_values(scene, tally, kappa)
    z = jnp.log(kappa) - jnp.log1p(-kappa)
    at_z = lambda dz: rel(model_values(scene, tally, 1 / (1 + jnp.exp(-(z + dz)))))
    dk = (at_z(_KAPPA_STEP) - at_z(-_KAPPA_STEP)) / (2 * _KAPPA_STEP)
    v = jax.vmap(lambda t: rel(model_values(scene, t, kappa)))(jax.tree_util.tree_map(lambda x: x[1:], tallies))

    def jacobian(v):  # v: the four sides' values (+mu, +g, -mu, -g)
        return jnp.stack([(v[0] - v[2]) / (2 * h), dk, (v[1] - v[3]) / (2 * h)], axis=1)

    return centre, jacobian(v[:4]), jacobian(v[4:])


def _linearized(scene, gamma, photons, theta, kappa=None, walked: Walked | None = None):
    """At theta = (log mu, atanh g): kappa (profiled from the walks there, or the
    given one), (R, T, R_stderr, T_stderr), and two independent estimates of
    the Jacobian (2C, 3) of R/R_E, T/T_E in (log mu, logit kappa, atanh g) at
    that kappa: central differences of `UNCERTAINTY_STEP` from half the photons
    each, with two different keys (so the four side walks cost two full ones),
    and exact differences in kappa.  No shape walks: the Jacobian is the
    integrals'.  With kappa profiled, the centre's walks are taken from
    `walked` where a descent ran them (their tally does not depend on the
    shape walks beside it)."""
    h = UNCERTAINTY_STEP
    theta = np.asarray(theta, float)
    sides = theta[None, :] + h * np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    thetas = np.concatenate([theta[None, :], sides, sides])
    keys = [scene.key] * 5 + [jax.random.fold_in(scene.key, 1)] * 4
    counts = [photons] + [max(photons // 2, 1)] * 8
    known = walked.get(Walked.key(photons, theta)) if kappa is None and walked is not None else None
    if known is None:
        # the sides' own kappas are not used: their values are taken at the centre's
        tallies, kappas, _, _ = walks_at(scene, gamma, thetas, counts, keys=keys, kappa=kappa, shape=False)
    else:
        side, _, _, _ = walks_at(scene, gamma, thetas[1:], counts[1:], keys=keys[1:], shape=False)
        tallies = jax.tree_util.tree_map(lambda c, x: np.concatenate([np.asarray(c)[None], x]), known[0], side)
        kappas = known[1][None]
    centre, Ja, Jb = _jacobians(scene, tallies, kappas[0])
    return float(kappas[0]), tuple(np.asarray(x, float) for x in centre), (np.asarray(Ja, float), np.asarray(Jb, float))


class _Descent(NamedTuple):
    """`_gauss_newton`'s result; `fit`: (residuals, their standard deviations) at theta."""

    theta: np.ndarray
    phi: float
    evaluations: int
    converged: bool
    fit: tuple


def _gauss_newton(scene, gamma, photons, theta, settings, max_iterations=10, hold_g=False, walked=None) -> _Descent:
    """Gauss-Newton on the residual vector over (log mu, atanh g), kappa
    profiled, with a secant Jacobian from forward differences of `FD_STEP`
    recomputed at every iterate.

    NOTE: the walks are not differentiable in mu and g (their counts are
    integers), and with common random numbers they are smooth only on scales
    below ~1 percent: beyond, photons' fates decorrelate and the surface jitters
    at the level of the MC standard error.  A secant over `FD_STEP` sees through
    that jitter, so Gauss-Newton converges to the minimum of the smoothed
    surface where a simplex stalls in a jitter pit; steps are not required to
    lower Phi (a comparison of nearby points is jitter-dominated) but are
    limited to `_MAX_STEP`.  `hold_g`: the steps move mu alone (an anchored
    fit, `fit_wavelength`).

    NOTE: an iterate counts as an improvement when Phi falls by `rtol`
    relative, not by Phi's MC standard deviation (its spread over independent
    walks): successive iterates share their random numbers, and their
    falls were real at less than that standard deviation.  Measured (the
    demo's cold search fit, bundled PMMA, 560 nm, Gamma 1.5, quick preset,
    the BTDF shape joined): falls of 0.16-0.2 in Phi at a standard deviation
    of 0.22 were each real; with that bar the fit stopped at a joint Phi of
    0.73 instead of 0.57, chi^2 107 instead of 72.7, and moved the search's
    Gamma from 1.73 to 3.13."""
    evaluations, best, stale = 0, (math.inf, theta, None, None), 0
    dirs = np.eye(2)[:1] if hold_g else np.eye(2)
    for _ in range(max_iterations):
        pts = np.concatenate([theta[None, :], theta + FD_STEP * dirs])
        known = sum(Walked.key(photons, p) in walked for p in pts) if walked is not None else 0
        r, f, sigma = _profiled_points(scene, gamma, photons, pts, walked)
        f0 = float(f[0])
        evaluations += len(pts) - known
        # at the noise floor the iterates wander in the jitter: keep the best
        # point seen and stop once two iterations in a row have not improved it
        if f0 < best[0] * (1 - settings.rtol):
            best, stale = (f0, theta, r[0], sigma[0]), 0
        else:
            stale += 1
            if f0 < best[0]:
                best = (f0, theta, r[0], sigma[0])
            if stale >= 2:
                return _Descent(best[1], best[0], evaluations, True, best[2:])
        J = (r[1:] - r[0]).T / FD_STEP  # (2C, 2), or (2C, 1) holding g
        step = np.linalg.lstsq(J, -r[0], rcond=None)[0]
        step = np.array([step[0], 0.0]) if hold_g else step
        step = step * min(1.0, _MAX_STEP / max(np.max(np.abs(step)), 1e-300))
        if np.max(np.abs(step)) < settings.rtol:
            return _Descent(best[1], best[0], evaluations, True, best[2:])
        theta = theta + step
    return _Descent(best[1], best[0], evaluations, False, best[2:])


_MAX_STEP = 0.3  # a trust region: at most a factor e^0.3 in mu per iteration

# an anchored fit (`fit_wavelength`) lets g go only where that lowers chi^2
# by more than this squared plus this many standard deviations of the
# difference's MC jitter
SIGNIFICANCE = 2.0


def _joint_rel(scene):
    """The data's relative uncertainty of each joint residual (`joint_terms`:
    the integrals', then the shape's rings)."""
    rel = np.asarray(scene.rel_uncertainty, float)
    return rel if scene.shape is None else np.concatenate([rel, np.asarray(scene.shape.rel, float)])


def _significantly_better(scene, held, free) -> bool:
    """Whether the residuals `free` (r, sigma) fit significantly better than
    `held`: chi^2 lower by more than SIGNIFICANCE^2 (the data's noise) plus
    SIGNIFICANCE sqrt(2) times the MC standard deviation of chi^2 (the walks'
    jitter, which a search's best point is selected on), from the MC part
    of each sigma: var(chi^2) = sum 4 r^2 sigma_mc^2 / sigma^4."""
    if free[0] is None or held[0] is None:  # failed walks on one side: the other is better
        return held[0] is None and free[0] is not None
    rel = _joint_rel(scene)

    def chi2_jitter(r, sigma):
        mc2 = np.maximum(sigma**2 - rel**2, 0.0)
        return float(np.sum((r / sigma) ** 2)), 2 * math.sqrt(float(np.sum(r**2 * mc2 / sigma**4)))

    (c_held, j_held), (c_free, j_free) = chi2_jitter(*held), chi2_jitter(*free)
    return c_held - c_free > SIGNIFICANCE**2 + SIGNIFICANCE * math.sqrt(2) * max(j_held, j_free)


# offsets along the valley (`_along_valley`) in (log mu, atanh g); +-0.75 spans
# a factor 2 in mu either way
_VALLEY_OFFSETS = np.array([[-0.75, -0.5, -0.25], [0.25, 0.5, 0.75]])


class Valley(NamedTuple):
    """A scan of `_along_valley` that refuted the linearisation: the unit
    direction in (log mu, atanh g) and the MC standard deviation along it
    (`_valley_sigma`)."""

    direction: np.ndarray
    sigma: float


def _valley_direction(scene, J, Rs, Ts):
    """The unit direction in (log mu, atanh g) the data pin least with kappa
    profiled out (the weakest eigenvector of the Schur complement of the
    cross-product information), and the linearised curvature of Phi along it
    (sum w (Ja u)(Jb u), u the direction with kappa following by the
    profile); None where the walks failed.

    NOTE: not the weakest direction of the 3-D information: at low kappa that
    one is kappa's own and the mu-g valley's is second.  Measured (set 5 of
    benchmarks/roundtrip.py, standard preset): the 3-D weakest direction's
    (mu, g) part was under 0.3, and the fit stopped at mu -45 percent; along
    the profiled direction the search moved it to -32 percent."""
    Ja, Jb = J
    E = np.concatenate([np.asarray(scene.R_E, float), np.asarray(scene.T_E, float)])
    var = np.asarray(scene.rel_uncertainty, float) ** 2 + (np.concatenate([Rs, Ts]) / E) ** 2
    F = 0.5 * (Ja.T @ (Jb / var[:, None]) + Jb.T @ (Ja / var[:, None]))
    if not (np.all(np.isfinite(F)) and F[1, 1] > 0):
        return None
    i = [0, 2]
    d = np.linalg.eigh(F[np.ix_(i, i)] - np.outer(F[i, 1], F[1, i]) / F[1, 1])[1][:, 0]
    d = d * np.sign(d[0])
    u = np.array([d[0], -(F[1, i] @ d) / F[1, 1], d[1]])
    w = np.tile(np.asarray(scene.weight, float), 2)
    return d, float(np.sum(w * (Ja @ u) * (Jb @ u)))


def _valley_sigma(t, f, jitter, curvature):
    """The valley's standard deviation from a scan (t, f) of Phi along it,
    each f with an independent MC jitter of that standard deviation, where
    the scan refutes the linearised `curvature`, else None.  Refuted: the
    least-squares parabola's curvature plus two of its standard deviations is
    below it.  Then: the half-width of the range over which the parabola stays
    within one jitter of its minimum, sqrt(jitter / curvature), or
    `_SIGMA_CAP` where its curvature is not two standard deviations above zero
    or its vertex lies outside the scan."""
    X = np.stack([t**2, t, np.ones_like(t)], axis=1)
    (a, b, _), sd_a = np.linalg.lstsq(X, f, rcond=None)[0], jitter * math.sqrt(np.linalg.inv(X.T @ X)[0, 0])
    if not a + 2 * sd_a < curvature:
        return None
    if not (a > 2 * sd_a and t[0] <= -b / (2 * a) <= t[-1]):
        return _SIGMA_CAP
    return float(min(math.sqrt(jitter / a), _SIGMA_CAP))


def _along_valley(scene, gamma, photons, theta, f0, J, Rs, Ts, walked=None):
    """A move along the direction the data pin least, and how well the walks
    place the minimum along it.

    NOTE: along that direction a secant step of FD_STEP moves the residuals by
    less than the jitter of the common-random-number surface, so Gauss-Newton
    can stop far along the valley (measured: set mu 0.2, kappa 1e-4, g 0.5,
    Gamma 3.5 on the paper's plates, 1e5 photons: mu -44 percent with Phi
    3.2e-4 against 1.8e-4 at the truth).  Phi at six points along the
    profiled weakest direction (`_valley_direction`), with f0 at theta, gives
    a least-squares parabola over the jitter; its vertex is taken only if Phi
    there, evaluated, is below f0.

    NOTE: the same scan tests the linearised uncertainty along the valley.
    Measured (set 5, standard preset): Phi on the line through the truth,
    averaged over four seeds, was flat within its jitter from -0.9 to +0.3 in
    log mu (a factor 2.5), and fits from four seeds stopped at mu -25 to -39
    percent (from the default start, mu 0.1), where the cross-product
    Jacobian put mu's MC sigma at 5.5 percent: the linearised curvature of Phi
    along the valley was 0.0096, the scan's 0.0017 +- 0.0006.  Where the scan
    refutes the linearisation so (`_valley_sigma`), the valley's standard
    deviation is the half-width over which the scan's parabola stays within
    one jitter of its minimum: a search on a surface whose jitter decorrelates
    beyond ~1 percent cannot tell points apart within it (set 5: 0.46 in log
    mu, 30 percent).  Where the scan agrees (thin plates: 0.24-0.29 against a
    linearised 0.04-0.05) the linearisation stands: there the fits' RMS
    error in mu over six seeds, 3.6 percent, was near the linearised sigma,
    2.2-3.2 percent, not the 8.6 percent the half-width would give.  The
    jitter of each Phi is its MC standard deviation, the points taken as
    independent (var Phi below).  Returns (theta or None, evaluations, `Valley` where
    the linearisation was refuted, else None)."""
    found = _valley_direction(scene, J, Rs, Ts)
    if found is None:
        return None, 0, None
    d, curvature = found
    lo, hi = _VALLEY_OFFSETS
    r, f_lo_hi, sigma = _profiled_points(scene, gamma, photons, theta + np.concatenate([lo, hi])[:, None] * d, walked)
    t = np.concatenate([lo, [0.0], hi])
    f = np.concatenate([f_lo_hi[:3], [f0], f_lo_hi[3:]])
    if not np.all(np.isfinite(f)):
        return None, 6, None
    w = np.tile(np.asarray(scene.weight, float), 2)  # of each residual, as `joint_terms` orders them
    if scene.shape is not None:
        w = np.concatenate([w, np.full(len(scene.shape.rel), scene.shape.weight)])
    mc2 = w * np.maximum(sigma**2 - _joint_rel(scene) ** 2, 0.0)  # the residuals' MC variance (they carry sqrt(w))
    # var Phi = sum 4 s^2 mc2 + 2 mc2^2 at the expected residuals s; E r^2 = s^2 + mc2
    var_phi = np.maximum(np.sum(4 * r**2 * mc2 - 2 * mc2**2, axis=1), np.sum(2 * mc2**2, axis=1))
    along = _valley_sigma(t, f, math.sqrt(float(np.mean(var_phi))), curvature)
    valley = None if along is None else Valley(d, along)
    a, b, _ = np.polyfit(t, f, 2)
    if not a > 0:
        return None, 6, valley
    tv = float(np.clip(-b / (2 * a), t[0], t[-1]))
    pts = theta + np.array([tv - 0.05, tv, tv + 0.05])[:, None] * d
    fv = _profiled_points(scene, gamma, photons, pts, walked)[1]
    i = int(np.argmin(fv))
    return (pts[i] if fv[i] < f0 else None), 9, valley


def sized(scene: Scene, photons: int) -> Scene:
    """The scene for at most `photons` photons per configuration; fewer photons
    then run in the same program."""
    scene = eqx.tree_at(lambda s: s.config.n_photons, scene, int(photons))
    if scene.shape is not None:
        scene = eqx.tree_at(lambda s: s.shape.config.n_photons, scene, SHAPE_PHOTONS * int(photons))
    return scene


def fit_wavelength(
    scene: Scene, gamma: float, start: dict | None = None, settings: FitSettings = FitSettings(), warm: bool = False,
    anchored: bool = False,
) -> PointFit:
    """Fit (mu, kappa, g) at fixed `gamma` (see the module docstring).

    **Arguments:** a `Scene` (`_objective.build_scene`), Gamma, a start
    {mu, kappa, g} (default `DEFAULT_START`), the settings; `warm`: the start is
    close (a neighbouring wavelength's or Gamma's optimum), so Gauss-Newton
    skips its wide first stage; `anchored` (Gauss-Newton only, implies
    `warm`): the start is a neighbouring wavelength's optimum; its g is held
    while mu moves (kappa profiled), and then let go, which is kept only where
    it fits significantly better (`_significantly_better`; then the search
    along the valley follows as in any fit).

    NOTE: why anchored.  On thick plates the data pin the transport mean free
    path and mu_a, not mu and g apart; along that mu-g valley the plain
    Gauss-Newton step is noise over a small singular value of the secant
    Jacobian, whose weak direction lines up with the residuals' MC noise, and
    from one wavelength to the next the fits wandered (measured: the bundled
    PMMA, Gamma fixed, quick preset, 460-660 nm: mu +47, +32, +13, -15, -12
    percent off, kappa with it).  Holding g is the physics of the sweep: a
    scatterer's anisotropy changes slowly with the wavelength, its
    scattering coefficient fast (Mie particles larger than the wavelength;
    the paper's g changes by under 5 percent over the spectrum).  Letting g
    go afterwards keeps it free where the data do pin it (thin plates, the
    BTDF shape).
    """
    check_range("gamma", gamma, 0, low_open=True)
    if anchored and settings.method != "gauss-newton":
        raise ValueError(f"anchored = True needs method = 'gauss-newton' (the simplex methods have no held-g stage), "
                         f"not {settings.method!r}")
    t0 = time.perf_counter()
    # every stage on the program of the final photon count: fewer photons
    # (`photons_start`) run as fast in it (its lanes narrow as photons end;
    # measured on the bundled PMMA, rough faces: 1.97 s per three points for
    # 1e3 photons in the 5e3-lane program, 1.95 s in a 1e3-lane one, the same
    # counts) and a program of their own cost one more compilation (7-16 s)
    scene = sized(scene, settings.photons)
    start = {**DEFAULT_START, **(start or {})}
    m = settings.method
    theta = _to_theta(start["mu"], start["kappa"], start["g"], m)
    stages, evaluations, walked = [], 0, Walked()
    if m == "gauss-newton":
        held = False
        if anchored:
            # g held, then let go; the second kept only if significantly better
            fits = [_gauss_newton(scene, gamma, settings.photons, theta, settings, hold_g=True, walked=walked)]
            fits.append(_gauss_newton(scene, gamma, settings.photons, fits[0].theta, settings, walked=walked))
            held = not _significantly_better(scene, fits[0].fit, fits[1].fit)
            for k, d in enumerate(fits):
                evaluations += d.evaluations
                stages.append(dict(photons=settings.photons, step="g held" if k == 0 else "g free", phi=d.phi,
                                   evaluations=d.evaluations, ok=d.converged, kept=held == (k == 0)))
            theta, f, _, ok, _ = fits[0 if held else 1]
        else:
            for photons in (settings.photons,) if warm else (settings.photons_start, settings.photons):
                theta, f, ev, ok, _ = _gauss_newton(scene, gamma, photons, theta, settings, walked=walked)
                evaluations += ev
                stages.append(dict(photons=photons, phi=f, evaluations=ev, ok=ok))
        status = "converged" if ok else "max_iterations"
    else:
        theta, status, evaluations = _simplex_stages(scene, gamma, theta, settings, stages)
    # the final values and the Jacobian at the optimum (kappa profiled for the
    # 2-D methods, the simplex's kappa for the 3-D one)
    mu, kappa, g = (None if v is None else float(v) for v in _params(jnp.asarray(theta), m))
    # the 2-D methods' point as it was walked (a round trip through mu and g
    # moves it by an ulp), unless g was clipped
    theta2 = theta if m != "nelder-mead" and abs(g) < G_MAX else np.array([math.log(mu), math.atanh(g)])

    def linearized(theta):  # five walks' cost, four where the centre was walked
        nonlocal evaluations
        evaluations += 5 - (kappa is None and Walked.key(settings.photons, theta) in walked)
        return _linearized(scene, gamma, settings.photons, theta, kappa, walked)

    kappa, (R, T, Rs, Ts), J = linearized(theta2)
    valley = None
    if m == "gauss-newton" and not held:
        moved, ev, valley = _along_valley(scene, gamma, settings.photons, theta2, f, J, Rs, Ts, walked)
        evaluations += ev
        stages.append(dict(photons=settings.photons, step="valley", evaluations=ev, moved=moved is not None))
        if moved is not None:
            theta2, kappa = moved, None
            kappa, (R, T, Rs, Ts), J = linearized(theta2)
    f, r = (np.asarray(x, float) for x in (phi(scene, R, T), residuals(scene, R, T)))
    values = (kappa, R, T, Rs, Ts, float(f), r)
    return _finish(scene, gamma, theta2, values, J, status, evaluations, stages, t0, valley)


def _simplex_stages(scene, gamma, theta, settings, stages):
    """Nelder-Mead: a wide simplex with few photons, a narrow one with all, then
    restarts (see the module docstring).  Returns (theta, status, evaluations)."""
    status, evaluations = "converged", 0
    plan = [(settings.photons_start, settings.step_start), (settings.photons, settings.step_final)]
    best_f = math.inf
    for (photons, step), rtol in zip(plan, (10 * settings.rtol, settings.rtol)):
        theta, f, ev, ok = _nelder_mead(scene, gamma, photons, theta, step, settings, rtol)
        evaluations += ev
        stages.append(dict(photons=photons, step=step, phi=f, evaluations=ev, ok=ok))
        best_f = f
    for _ in range(settings.restarts):
        new, f, ev, ok = _nelder_mead(scene, gamma, settings.photons, theta, 5 * settings.rtol + settings.step_final / 3, settings, settings.rtol)
        evaluations += ev
        moved = float(np.max(np.abs(new - theta)))
        stages.append(dict(photons=settings.photons, step="restart", phi=f, evaluations=ev, ok=ok, moved=moved))
        improved = f < best_f * (1 - settings.rtol) - 1e-15
        if f < best_f:
            theta, best_f = new, f
        if not improved and moved < 10 * settings.rtol:
            break
    else:
        if settings.restarts:
            status = "max_restarts"
    return theta, status, evaluations


# the largest standard deviation reported along any direction, in the
# unconstrained coordinates (a factor e in mu): beyond, "not determined"
_SIGMA_CAP = 1.0


# an eigenvalue of the information counts from this many of its standard
# deviations above zero (one-sided, about 98 percent)
INFO_MARGIN = 2.0


def _information_noise(a, b, var):
    """Standard deviation of the information sum_i a_i b_i / var_i along each
    direction (columns of `a`, `b`: two independent noisy estimates of the
    residuals' derivative s_i along it).  With a = s + n_a, b = s + n_b and
    independent Gaussian noise of variance tau^2, var(a b) = 2 s^2 tau^2 +
    tau^4, and (a^2 - b^2)^2 / 4 estimates it without bias."""
    return np.sqrt(np.sum((a**2 - b**2) ** 2 / 4 / var[:, None] ** 2, axis=0))


def _uncertainty(scene: Scene, J, R_stderr, T_stderr, mu, kappa, g, gamma, valley: Valley | None = None) -> dict:
    """Standard deviations from two independent estimates J = (Ja, Jb) of the
    Jacobian (2C, 3) of R/R_E, T/T_E in (log mu, logit kappa, atanh g) and the
    model's standard errors (see `linearized_uncertainty`).

    NOTE: the mu and g columns are differences of walks that do not share all
    photons' fates, so each entry carries MC noise.  Along the direction the
    data pin least that noise is larger than the signal at the standard preset,
    and J^T S^-1 J from one estimate would be inflated by it (measured: the MC
    part of the sigma understated 3-7x).  The cross product Ja^T S^-1 Jb of two
    independent estimates has no such bias, but along that direction it is
    itself noisy: its eigenvalue is lowered by `INFO_MARGIN` times its standard
    deviation (`_information_noise`), so a direction counts only by the
    information it has beyond that noise.  A direction whose information is
    below 1 / _SIGMA_CAP^2 is reported at that cap and flagged.

    NOTE: along the mu-g valley even that is not enough: the linearisation
    holds over a step of the central differences, the valley's flatness over a
    factor 2 in mu.  Measured (set 5 of benchmarks/roundtrip.py, mu 0.2, kappa
    1e-4, g 0.5, Gamma 3.5, standard preset): at the fit, mu 45 percent low,
    the MC-only valley information was 242 +- 91 (-126 +- 21 at the truth),
    so mu's MC sigma came out 5.5 percent, while Phi along the valley was flat
    within its jitter.  Where `valley` (the scan of `_along_valley`) places
    the minimum less well than the linearisation, the MC part of the
    covariance grows along it to the scan's variance (and the total by as
    much), kappa following mu and g by its regression on them; a scan that
    brackets no minimum above the jitter reads "not determined"."""
    Ja, Jb = J
    E = np.concatenate([np.asarray(scene.R_E, float), np.asarray(scene.T_E, float)])
    mc = np.concatenate([R_stderr, T_stderr]) / E  # relative
    dmc = float(jax.grad(lambda x: ghg_mean_cosine(x, jnp.asarray(float(gamma))))(jnp.asarray(float(g))))
    if not (np.all(np.isfinite(Ja)) and np.all(np.isfinite(Jb)) and np.all(np.isfinite(mc))):  # failed walks: nothing to linearize
        nan = float("nan")
        return {**{f"{k}{tag}": nan for k in ("mu", "kappa", "g", "mean_cosine") for tag in ("", "_mc")},
                "weakest": [nan] * 3, "weakest_sigma": nan, "determined": False}
    floor = 1 / _SIGMA_CAP**2
    total, mc_only = (_covariance(Ja, Jb, var) for var in (np.asarray(scene.rel_uncertainty, float) ** 2 + mc**2, mc**2))
    (cov, w, v), (cov_mc, _, _) = total, mc_only
    weakest = v[:, 0] * np.sign(v[np.argmax(np.abs(v[:, 0])), 0])
    weakest_sigma, determined = 1 / math.sqrt(max(w[0], floor)), bool(w[0] > floor)
    if valley is not None:
        # the MC part of the covariance raised along the valley to the scan's
        # variance; the total by as much (the data's part is the linearisation's)
        i, d = [0, 2], np.asarray(valley.direction, float)
        C2 = cov_mc[np.ix_(i, i)]
        deficit = valley.sigma**2 - d @ C2 @ d
        if deficit > 0:
            u = np.array([d[0], cov_mc[1, i] @ np.linalg.solve(C2, d), d[1]])
            cov_mc, cov = (c + deficit * np.outer(u, u) for c in (cov_mc, cov))
            along = math.sqrt(d @ cov[np.ix_(i, i)] @ d)
            if along > weakest_sigma:
                weakest, weakest_sigma = u / np.linalg.norm(u), along
            determined = determined and valley.sigma < _SIGMA_CAP
    out = dict(weakest=[float(x) for x in weakest], weakest_sigma=float(weakest_sigma), determined=determined)
    for tag, c in (("", cov), ("_mc", cov_mc)):
        s = np.sqrt(np.diag(c))
        out[f"mu{tag}"] = float(mu * s[0])
        out[f"kappa{tag}"] = float(kappa * (1 - kappa) * s[1])
        out[f"g{tag}"] = float((1 - g * g) * s[2])
        out[f"mean_cosine{tag}"] = float(abs(dmc) * (1 - g * g) * s[2])
    return out


def _covariance(Ja, Jb, var):
    """(cov (3, 3) in (log mu, logit kappa, atanh g), the information's
    eigenvalues after the margin, ascending, and their eigenvectors)."""
    F = Ja.T @ (Jb / var[:, None])
    w, v = np.linalg.eigh(0.5 * (F + F.T))
    w = w - INFO_MARGIN * _information_noise(Ja @ v, Jb @ v, var)
    order = np.argsort(w)
    w, v = w[order], v[:, order]
    return (v / np.maximum(w, 1 / _SIGMA_CAP**2)) @ v.T, w, v


def linearized_uncertainty(scene: Scene, mu, kappa, g, gamma, photons) -> dict:
    """Standard deviations of (mu, kappa, g, mean cosine) from the Jacobian of
    the relative residuals and sigma_i^2 = (data's relative uncertainty)^2 +
    (model's relative MC standard error)^2: cov = (J^T S^-1 J)^-1.  Also the part
    due to the model's MC noise alone (`*_mc`) and the direction in (log mu,
    logit kappa, atanh g) the data pin least (`weakest`, `weakest_sigma`).
    The Jacobian of `_linearized` (9 walks, 5 walks' cost).  A linearisation: the posterior
    sampler gives the real thing."""
    kappa = min(max(kappa, 1e-7), 1 - 1e-7)
    theta = np.array([math.log(mu), math.atanh(g)])
    _, (_, _, Rs, Ts), J = _linearized(scene, gamma, photons, theta, kappa)
    return _uncertainty(scene, J, Rs, Ts, mu, kappa, g, gamma)


def _finish(scene, gamma, theta, values, J, status, evaluations, stages, t0, valley=None) -> PointFit:
    """The PointFit at theta = (log mu, atanh g) from its values (kappa, R, T,
    R_stderr, T_stderr, Phi, residuals), the Jacobian there (`_linearized`)
    and the scan along the valley (`_along_valley`), if one ran."""
    kappa, R, T, Rs, Ts, f, r = values
    mu, g = math.exp(theta[0]), float(np.clip(math.tanh(theta[1]), -G_MAX, G_MAX))
    if not np.isfinite(f):
        status = "failed: non-finite objective"
    unc = _uncertainty(scene, J, Rs, Ts, mu, kappa, g, gamma, valley)
    return PointFit(
        mu=mu, kappa=kappa, g=g, gamma=float(gamma), mean_cosine=float(ghg_mean_cosine(jnp.asarray(g), jnp.asarray(float(gamma)))),
        phi=f, status=status, evaluations=evaluations, wall_s=time.perf_counter() - t0,
        R_T=R, T_T=T, R_stderr=Rs, T_stderr=Ts, residuals=r, stages=stages, uncertainty=unc,
    )
