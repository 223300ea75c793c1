"""From walk counts to R, T, A, residual, BRDF/BTDF, each with its standard error.

Protocol: `estimate(tally, kappa, config)` turns one `WalkTally` into an
`Estimate`; `forward(...)` runs one forward model from user units (mm, degrees);
`forward_batch(cases)` runs many, one compilation per scene structure.

Every MC photon carries the weight W of the forced first collision, and after m
interactions W (1 - kappa)^m of it is left.  With H[e, m] the number of photons
that ended in e (front, back, inside) after m interactions, out of N:

    R = R_specular + W sum_m H[front, m] q^m / N,   q = 1 - kappa

and likewise T, the residual (weight still inside) and A (what was absorbed,
W (1 - q^m) per photon).  R + T + A + residual = 1 holds to rounding by
construction.  The standard error is that of a mean over photons (each photon
contributes once): sqrt((<x^2> - <x>^2) / (N - 1)).  Because the counts do not
depend on kappa, any number of kappa values, and d/dkappa, reuse one walk.
"""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from ._cache import make_room_for_programs
from ._interface import Smooth
from ._phase import AbstractPhase, GeneralizedHG, HenyeyGreenstein
from ._slab import check_count, check_range
from ._walk import BACK, FRONT, INSIDE, LOST, MEASURED_BACK, MEASURED_FRONT, AngularGrid, Walk, WalkTally, lanes_default, tail_lanes_from_env, walk

SCALARS = ("R", "T", "R_specular", "T_direct", "A", "residual")


@jax.custom_jvp
def survival(q: Array, m: Array) -> Array:
    """q**m for integer counts m >= 0, with a derivative that is finite at q = 0."""
    return jnp.power(q, m)


@survival.defjvp
def _survival_jvp(primals, tangents):
    q, m = primals
    dq, _ = tangents
    slope = jnp.where(m > 0, m * jnp.power(q, jnp.maximum(m - 1, 0)), 0)
    return jnp.power(q, m), slope * dq


def _mean_and_stderr(counts: Array, x: Array, n_photons: Array):
    """Mean of per-photon values x[m] (one per count bin) and its standard error."""
    s1 = jnp.sum(counts * x) / n_photons
    s2 = jnp.sum(counts * x * x) / n_photons
    var = jnp.maximum(s2 - s1 * s1, 0) / jnp.maximum(n_photons - 1, 1)
    return s1, jnp.sqrt(var)


class Estimate(eqx.Module):
    """Integral and angular tallies of one forward model, with standard errors.

    `brdf`/`btdf` (1/sr, shape (n_theta, n_phi), on `grid`) exclude the specular
    reflection and the direct beam, which are delta functions reported as
    `R_specular` and `T_direct`: sum(brdf * projected solid angle) = R - R_specular.
    """

    R: Array
    T: Array
    R_specular: Array
    T_direct: Array
    A: Array
    residual: Array
    R_stderr: Array
    T_stderr: Array
    R_specular_stderr: Array
    T_direct_stderr: Array
    A_stderr: Array
    residual_stderr: Array
    lost: Array  # dropped by a single-scattering rough face (0 otherwise)
    lost_stderr: Array
    dR_dkappa: Array
    dT_dkappa: Array
    steps_per_photon: Array
    brdf: Array | None = None
    btdf: Array | None = None
    brdf_stderr: Array | None = None
    btdf_stderr: Array | None = None
    step_cap: int | None = None  # the steps per photon the walks were capped at
    photons: Array | None = None  # MC photons followed


@jax.jit
def integrals(tally: WalkTally, kappa: Array) -> dict:
    """R, T, A, residual (and standard errors) for any kappa from one walk's counts."""
    counts = tally.counts.astype(tally.weight.dtype)
    n_photons = tally.photons.astype(counts.dtype)
    kappa = jnp.asarray(kappa, tally.weight.dtype)
    m = jnp.arange(counts.shape[1], dtype=counts.dtype)
    w = tally.weight
    left = survival(1 - kappa, m)
    out = {}
    rows = [("R", FRONT), ("T", BACK), ("residual", INSIDE), ("lost", LOST)]
    if counts.shape[0] > MEASURED_BACK:  # diffuse light into the measured bins only
        rows += [("R_measured", MEASURED_FRONT), ("T_measured", MEASURED_BACK)]
    for name, row in rows:
        mean, err = _mean_and_stderr(counts[row], left, n_photons)
        out[name], out[f"{name}_stderr"] = w * mean, w * err
    mean, err = _mean_and_stderr(jnp.sum(counts[:MEASURED_FRONT], axis=0), 1 - left, n_photons)
    out["A"], out["A_stderr"] = w * mean, w * err
    out["R"] = out["R"] + tally.R_specular
    out["T"] = out["T"] + tally.T_direct
    out["R_specular"], out["T_direct"] = tally.R_specular, tally.T_direct
    out["R_specular_stderr"] = out["T_direct_stderr"] = jnp.zeros_like(w)
    return out


@eqx.filter_jit
def estimate(tally: WalkTally, kappa: Array, config: Walk) -> Estimate:
    N = tally.photons.astype(tally.weight.dtype)
    out = integrals(tally, kappa)
    dR, dT = jax.jacfwd(lambda k: (lambda o: (o["R"], o["T"]))(integrals(tally, k)))(
        jnp.asarray(kappa, tally.weight.dtype)
    )
    angular = {}
    if config.grid is not None:
        omega = jnp.asarray(config.grid.projected_solid_angle(), tally.weight.dtype)[None]
        s1, s2 = tally.angular / N, tally.angular_sq / N
        if not config.track_azimuth:  # azimuth-averaged: every exit sits in phi bin 0
            s1, s2, omega = s1[..., :1], s2[..., :1], jnp.sum(omega, axis=2, keepdims=True)
        err = jnp.sqrt(jnp.maximum(s2 - s1 * s1, 0) / jnp.maximum(N - 1, 1))
        shape = tally.angular.shape
        f = jnp.broadcast_to(tally.weight * s1 / omega, shape)
        e = jnp.broadcast_to(tally.weight * err / omega, shape)
        angular = dict(brdf=f[0], btdf=f[1], brdf_stderr=e[0], btdf_stderr=e[1])
    return Estimate(
        **out, dR_dkappa=dR, dT_dkappa=dT, steps_per_photon=tally.steps / N, **angular, step_cap=config.n_steps,
        photons=tally.photons,
    )


@eqx.filter_jit
def _jit_walk_batch(config, tau, n, nu_in, phase, keys, kappa, photons=None):
    """Cases one after another in one compiled call, case i with keys[i].

    NOTE: lax.map, not vmap: a vmapped while-loop runs every case until the
    slowest has finished, which cost 30 percent on the paper's 12 configurations.
    """
    if photons is None:
        photons = jnp.full(tau.shape, config.n_photons, jnp.int32)
    one = lambda a: walk(config, a[0], a[1], a[2], a[3], a[6], a[4], a[5])
    return lax.map(one, (tau, n, nu_in, phase, kappa, photons, keys))


# steps="auto": the walks go on in chunks of STEP_CHUNK steps until the weight
# still inside is at most RESIDUAL_SHARE of the smaller standard error of R
# and T (so the truncation biases R and T by less than a tenth of their MC
# error), or until AUTO_MAX_STEPS (which sizes the tallies: 6 x 64002 counts)
STEP_CHUNK = 500
RESIDUAL_SHARE = 0.1
AUTO_MAX_STEPS = 64_000


@eqx.filter_jit
def _jit_chunk_batch(config, tau, n, nu_in, phase, keys, kappa, photons, cap, resume=None):
    """`_jit_walk_batch` for one chunk: the walks capped at `cap` steps, the
    capped photons kept (`Walk(keep_capped=True)`); `resume`: the previous
    chunk's (capped, tally), continued."""
    def one(a):
        return walk(config, a[0], a[1], a[2], a[3], a[6], a[4], a[5], cap=cap, resume=a[7])
    return lax.map(one, (tau, n, nu_in, phase, kappa, photons, keys, resume))


def settled(est: dict, share: float = RESIDUAL_SHARE) -> Array:
    """Whether the weight left inside is small against the MC error (`integrals`'s dict)."""
    return est["residual"] <= share * jnp.minimum(est["R_stderr"], est["T_stderr"])


@eqx.filter_jit
def _all_settled(tally, kappa, tolerance=None):
    def done_at(t, k):
        est = integrals(t, k)
        return settled(est) if tolerance is None else est["residual"] <= tolerance

    return jnp.all(jax.vmap(done_at)(tally, kappa))


def walk_in_chunks(config, tau, n, nu_in, phase, keys, kappa, photons, tolerance=None):
    """Chunks of `STEP_CHUNK` steps (see above) until every case has `settled`
    (or, given `tolerance`, until every residual is at most that); returns
    (tally, the cap reached).  The counts are those of one walk capped there
    (`tests/test_chunks.py`)."""
    cap = min(STEP_CHUNK, config.n_steps)
    tally, kept = _jit_chunk_batch(config, tau, n, nu_in, phase, keys, kappa, photons, jnp.int32(cap))
    while True:
        if bool(_all_settled(tally, kappa, tolerance)) or cap >= config.n_steps:
            return tally, cap
        cap = min(cap + STEP_CHUNK, config.n_steps)
        tally, kept = _jit_chunk_batch(config, tau, n, nu_in, phase, keys, kappa, photons, jnp.int32(cap), (kept, tally))


def _phase_for(g, gamma) -> AbstractPhase:
    """Henyey-Greenstein where Gamma = 3/2 (cheaper to sample), else the generalized form."""
    if gamma is None or bool(np.all(np.asarray(gamma) == 1.5)):
        return HenyeyGreenstein(g)
    return GeneralizedHG(g, gamma)


def check_forward_args(thickness, n, mu, kappa, g, gamma, incidence, photons, steps):
    check_range("thickness", thickness, 0, low_open=True)
    check_range("n", n, 1)
    check_range("mu", mu, 0, low_open=True)
    check_range("kappa", kappa, 0, 1)
    check_range("g", g, -1, 1, low_open=True, high_open=True)
    check_range("gamma", gamma, 0, low_open=True)
    check_range("incidence", incidence, 0, 90, high_open=True)
    if photons != "auto":
        check_count("photons", photons)
    if steps != "auto":
        check_count("steps", steps)


def _walk_config(photons, steps, lanes, grid, incidence, precision, front, back, devices=1, tail_lanes=None) -> Walk:
    auto = steps == "auto"
    if auto and devices > 1:
        raise ValueError(f"steps = 'auto' continues walks on one device; devices = {devices} needs a number of steps")
    return Walk(
        n_photons=photons, n_steps=AUTO_MAX_STEPS if auto else steps, lanes=lanes_default() if lanes is None else lanes, grid=grid,
        track_azimuth=grid is not None and bool(np.any(np.asarray(incidence) > 0)),
        precision=precision, front=front, back=back, devices=devices, keep_capped=auto,
        tail_lanes=tail_lanes_from_env() if tail_lanes is None else tail_lanes,
    )


# photons="auto" (`forward`): a pilot of AUTO_PILOT photons, then as many more
# as bring the relative standard errors of R and T down to `target`
AUTO_PILOT = 10_000
AUTO_MAX_PHOTONS = 10_000_000


def photons_for(est: Estimate, target: float, pilot: int = AUTO_PILOT) -> int:
    """Photons for a relative standard error of at most `target` on R and T,
    from a walk of `pilot` photons (stderr ~ 1/sqrt(photons)), rounded up to a
    multiple of the pilot, within [pilot, AUTO_MAX_PHOTONS]."""
    rel = max((float(getattr(est, f"{k}_stderr")) / float(getattr(est, k)) for k in ("R", "T") if float(getattr(est, k)) > 0),
              default=0.0)
    need = math.ceil((rel / target) ** 2) * pilot
    return int(min(max(need, pilot), AUTO_MAX_PHOTONS))


def forward(
    thickness: float,
    n: float,
    mu: float,
    kappa: float,
    g: float,
    gamma: float = 1.5,
    incidence: float = 0.0,
    *,
    photons: int | str = 100_000,
    steps: int | str = 2000,
    seed: int = 0,
    precision: str = "float64",
    grid: AngularGrid | None = None,
    lanes: int | None = None,
    front=Smooth(),
    back=Smooth(),
    stream: int | None = None,
    devices: int = 1,
    target: float = 0.007,
    tail_lanes: int | None = None,
) -> Estimate:
    """One forward model of a plate.

    **Arguments:** `thickness` h (mm), `n` host index, `mu` mean free path (mm),
    `kappa` absorption probability per interaction, `g` and `gamma` of the
    generalized Henyey-Greenstein phase function (gamma = 1.5: Henyey-Greenstein),
    `incidence` polar angle of the beam in air (degrees), `photons` (or "auto":
    enough for relative standard errors of at most `target` on R and T, the
    default a tenth of the paper's 7 percent accuracy, `photons_for`; the count
    used is the result's `photons`), `steps` (cap per photon, or "auto": in
    chunks of `STEP_CHUNK` until the residual is a tenth of the MC error; the
    cap reached is `step_cap`), `seed`, `precision`, `grid` (exit bins for
    BRDF/BTDF, or None),
    `stream` (None: the seed's key; an integer: `fold_in(key, stream)`, as
    `forward_batch`'s `streams`), `devices` (JAX devices sharing the photons;
    the same tallies as on one, `_devices.py`), `tail_lanes`
    (`forward_batch`'s).

    **Returns:** an `Estimate`.
    """
    check_forward_args(thickness, n, mu, kappa, g, gamma, incidence, photons, steps)
    check_range("target", target, 0, 1, low_open=True, high_open=True)
    case = dict(thickness=thickness, n=n, mu=mu, kappa=kappa, g=g, gamma=gamma, incidence=incidence)
    run = lambda count: forward_batch(
        [case], photons=count, steps=steps, seed=seed, precision=precision, grid=grid, lanes=lanes,
        front=front, back=back, streams=None if stream is None else [stream], devices=devices, tail_lanes=tail_lanes,
    )[0]
    if photons != "auto":
        return run(photons)
    pilot = run(AUTO_PILOT)
    count = photons_for(pilot, target)
    # the first AUTO_PILOT photons are walked again: the result is that of `count` photons
    return pilot if count == AUTO_PILOT else run(count)


CASE_FIELDS = ("thickness", "n", "mu", "kappa", "g", "gamma", "incidence")


def forward_batch(
    cases: list[dict],
    *,
    photons: int | list[int] = 100_000,
    steps: int | str = 2000,
    seed: int = 0,
    precision: str = "float64",
    grid: AngularGrid | None = None,
    lanes: int | None = None,
    front=Smooth(),
    back=Smooth(),
    streams: list[int] | None = None,
    devices: int = 1,
    tail_lanes: int | None = None,
) -> list[Estimate]:
    """Many forward models in one compiled call, with common random numbers.

    **Arguments:** `cases`, a list of dicts with the keys of `forward`'s physical
    arguments (`gamma` defaults to 1.5, `incidence` to 0); the rest as in `forward`,
    shared by all cases (`steps="auto"`: until every case's residual is settled);
    `photons` may also be one count per case.  Cases of one
    phase-function type share one compilation.  `streams`: None, every case walks
    with the seed's key (common random numbers across cases: differences between
    cases are smooth); or one integer in [0, 2**31) per case, case i walking with
    `fold_in(key, streams[i])` (cases that stand for separate measurements get
    independent MC errors; a shared error would look like a parameter change).
    `tail_lanes`: `Walk.tail_lanes` (None: its default; 0 compiles faster and
    walks slower, for a call made once).  `lanes`: photons walked side by side
    (None: `Walk`'s default, `lanes_default`; the counts do not depend on it).

    **Returns:** one `Estimate` per case, in order.
    """
    if not cases:
        return []
    if isinstance(photons, str):
        raise ValueError(f"photons = {photons!r}: give a count (photons='auto' is for `forward`, one case at a time)")
    counts = [photons] * len(cases) if isinstance(photons, (int, np.integer)) else list(photons)
    if len(counts) != len(cases):
        raise ValueError(f"photons: {len(counts)} counts for {len(cases)} cases")
    if streams is not None and (
        len(streams) != len(cases) or not all(isinstance(s, (int, np.integer)) and 0 <= s < 2**31 for s in streams)
    ):
        raise ValueError(f"streams: need one integer in [0, 2**31) per case ({len(cases)}), got {streams!r}")
    full = []
    for i, case in enumerate(cases):
        unknown = set(case) - set(CASE_FIELDS)
        if unknown:
            raise ValueError(f"case {i}: unknown keys {sorted(unknown)}; allowed: {list(CASE_FIELDS)}")
        c = {"gamma": 1.5, "incidence": 0.0, **case}
        missing = [k for k in CASE_FIELDS if k not in c]
        if missing:
            raise ValueError(f"case {i}: missing {missing}")
        try:
            check_forward_args(*(c[k] for k in CASE_FIELDS), counts[i], steps)
        except ValueError as err:
            raise ValueError(f"case {i}: {err}") from None
        full.append(c)
    col = {k: np.asarray([c[k] for c in full], dtype=float) for k in CASE_FIELDS}
    make_room_for_programs()
    config = _walk_config(max(counts), steps, lanes, grid, col["incidence"], precision, front, back, devices, tail_lanes)
    dtype = config.dtype
    tau = jnp.asarray(col["thickness"] / col["mu"], dtype)
    nu_in = jnp.asarray(np.cos(np.radians(col["incidence"])), dtype)
    phase = _phase_for(jnp.asarray(col["g"], dtype), jnp.asarray(col["gamma"], dtype))
    kappa = jnp.asarray(col["kappa"], dtype)
    key = jax.random.key(seed)
    if streams is None:
        keys = jnp.broadcast_to(key, (len(full),))
    else:
        keys = jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.asarray(streams, jnp.uint32))
    args = (config, tau, jnp.asarray(col["n"], dtype), nu_in, phase, keys, kappa, jnp.asarray(counts, jnp.int32))
    if steps == "auto":
        tally, cap = walk_in_chunks(*args)
        config = dataclasses.replace(config, n_steps=cap, keep_capped=False)  # as reported (the tallies keep their size)
    else:
        tally = _jit_walk_batch(*args)
    # every case's estimate in one compiled call, split on the host (eager
    # slices and arithmetic would compile a small program per operation)
    host = jax.device_get(_estimates(tally, kappa, config))
    return [jax.tree_util.tree_map(lambda x: jnp.asarray(x[i]) if isinstance(x, np.ndarray) else x, host)
            for i in range(len(full))]


@eqx.filter_jit
def _estimates(tally, kappa, config):
    return eqx.filter_vmap(lambda t, k: estimate(t, k, config))(tally, kappa)
