"""The photon walk in a plate, in optical units, with recycled lanes.

Protocol: `walk(config, tau, n, nu_in, phase, key, kappa)` follows
`config.n_photons` photons through a slab of optical thickness ``tau = h / mu``
and host index ``n``, lit from air at incidence cosine ``nu_in``, and returns a
`WalkTally`: for each way a photon can end (front face, back face, still inside
after `n_steps` steps) the number of photons that ended so after each number of
interactions; optionally exit-direction histograms for one ``kappa``.

Everything is in optical units (lengths in mean free paths), so ``mu`` enters only
through ``tau`` and ``kappa`` not at all: a photon carries the constant weight
``W`` of the forced first collision (below) and absorption multiplies it by
``(1 - kappa) ** m`` after ``m`` interactions.  One set of walks therefore serves
every kappa exactly, and the derivative in kappa is a sum over the same counts
(`_estimate.py`).

NOTE: choices, measured on the paper's PMMA plate (tau = 10, n = 1.495, g = 0.75;
`benchmarks/forward.py`):

- Whole-photon choices at the faces (reflect with probability R_F, else leave).
  Splitting the weight at every face took ~300 steps per photon for a 13 percent
  lower per-photon variance; the whole-photon walk takes ~50.  Because each photon
  ends exactly once, its ending is a single (code, interaction count) pair: the
  tallies are integer counts, exact to sum in any order, so chunks, lanes and
  devices combine bitwise-identically (lanes and devices the angular sums too,
  which are fixed-point integers, `FIXED_BITS`; chunks pass them on in the
  walk's dtype).
- Forced first collision with the ballistic part done analytically.  For smooth
  faces the unscattered beam (specular reflection, direct transmission and their
  internal multiple reflections) is a geometric series in closed form; every MC
  photon is forced to interact inside the slab, with weight W = 1 - R_specular -
  T_direct.  So kappa = 1 and tiny tau are exact, and no MC photon is wasted on
  the beam.  The depth of the forced collision is sampled exactly: the ballistic
  path is periodic (front-to-back, back-to-front), and the round trip on which
  the collision happens does not change where it is.
- Total internal reflection folds the path.  Smooth faces with air on both sides
  share the critical angle, so a direction beyond it reflects at every face hit
  with certainty; its next interaction is the free path unfolded through the
  mirrors, one step instead of one per face hit.  (Thin plates would otherwise
  spend thousands of steps per interaction bouncing.)
- Recycled lanes: a fixed number of lanes each run a photon; every `block` steps
  the lanes whose photons ended take the next photon indices.  The random numbers
  of photon ``i`` depend only on (key, i, step, purpose) (`_rng.py`), so each
  photon's walk is the same whichever lane runs it, and common random numbers
  survive.  The cost is the mean walk length, not the step cap.  When few photons
  are left the active lanes are gathered into a narrower array (phases of
  decreasing width), so the long tail of the walk-length distribution does not
  keep every lane busy.  Memory is bounded by the lane count for any photon count.
  Each phase is one more copy of the step in the compiled program: the tail
  phases cost compile time once (measured, 12 rough-faced cases of 5000
  photons: 11-13 s against 2.3-2.8 s without them) and save walk time on every
  call (1.6-1.9 s against 6.3-6.9 s).  `Walk.tail_lanes` (environment `VSJAX_TAIL_LANES`)
  sets the narrowest phase or turns them off, for jobs that compile many
  programs and walk each a few times.  The counts are the same either way.
- One step is either a face hit or an interaction (the next free path is drawn
  afresh after a reflection: exponential paths are memoryless).
- Smoothness for the fits: with the same key, 21 values of mu spaced 0.3 percent
  (g spaced 0.001) give R with an RMS second difference of 0.35 (0.45) standard
  errors, against 2.45 for independent seeds; in kappa the estimate is a
  polynomial, smooth to rounding.  Expected-value scoring of escapes (tallying
  (1 - R_F) at every face hit) would smooth a little more, but a photon would
  then end in many partial pieces and the exact integer counts, with their
  any-kappa standard errors, would be lost; its variance gain is below the 13
  percent of full splitting.

Rough faces (`Rough` front or back) take the general step (`step_general`):
a photon that reaches a face waits there (`pending`) and each meeting with the
relief is one step; there is no folding (a relief has no critical angle) and the
ballistic beam is not done analytically (a rough front scatters it), so MC
photons start at the front face with weight 1 (or, behind a smooth front, with
the weight 1 - R_F of the refracted beam).
"""


import dataclasses
import os

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array, lax

from . import _rng
from ._devices import check_devices, walk_on_devices
from ._interface import AbstractFace, Rough, Smooth, cos_snell, facet_scatter, fresnel_r
from ._fastmath import cos_2pi, sin_2pi
from ._phase import AbstractPhase
from ._relief import GGX, Beckmann

# endings of a photon, the first index of `WalkTally.counts`; LOST: dropped by
# a single-scattering rough face (`Rough(single_scattering=True)`)
FRONT, BACK, INSIDE, LOST = 0, 1, 2, 3
# with a `measured` mask: the exits through the front (back) face into bins the
# instrument measures, counted again by interaction count (rows 4 and 5)
MEASURED_FRONT, MEASURED_BACK = 4, 5


# |nu| above this counts as along the normal when rotating a direction: the
# general rotation divides by sqrt(1 - nu^2)
_NU_POLE = 0.99999

_NARROWING = 4  # each tail phase has 1/4 of the lanes of the one before
# the narrowest tail phase.  Measured (`benchmarks/forward.py --tails`, the
# paper's 12 configurations, rough faces): 128 compiles 1-6 s faster than 32
# (a copy of the step less) but walks 5000 photons 4-24 percent slower, which
# a fit's hundreds of walks pay many times over; at 2e4 photons it is as fast
TAIL_LANES = 32
TAIL_ENV = "VSJAX_TAIL_LANES"


def tail_lanes_from_env() -> int:
    """`Walk.tail_lanes`'s default: `TAIL_LANES`, or the environment's
    `VSJAX_TAIL_LANES` (a count of lanes >= 1, or "off": no tail phases)."""
    value = os.environ.get(TAIL_ENV, "").strip().lower()
    if not value:
        return TAIL_LANES
    if value == "off":
        return 0
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"{TAIL_ENV} = {value!r} must be a count of lanes >= 1 or 'off'")
    return int(value)


# The angular tallies are added as integers, in units of 2^-FIXED_BITS per
# exit (int64; vsjax runs JAX with 64-bit types), so their sums, like the
# counts, do not depend on the order of the additions: the lanes and devices
# change no tally bit.  Each exit's weight is rounded by at most 1.2e-10,
# far below float32's rounding of a running sum; 2^31 photons of weight 1
# stay below int64's limit.
FIXED_BITS = 32


def _fixed(w):
    return jnp.round(w.astype(jnp.float64) * 2.0**FIXED_BITS).astype(jnp.int64)


def _unfixed(x, dtype):
    return (x.astype(jnp.float64) * 2.0**-FIXED_BITS).astype(dtype)


# photons walked side by side (`Walk.lanes`) where nothing says otherwise.  On
# a CPU the lanes' state should fit in a core's cache: measured (the bundled
# PMMA's 12 rough-faced configurations, float32, 2 cores, 2026-12-21) three
# points of 2e4 photons took 8.0 s with 2048 lanes against 10.9 s with 16384
# (1e4 photons 4.8 s against 7.2 s), 1024 and 4096 lanes were slower than 2048,
# and the programs compiled faster (one phase fewer).  A GPU needs many lanes
# in flight.  Every tally is the same for any lane count (`FIXED_BITS`).
LANES_CPU = 2048
LANES_ACCELERATOR = 16384
LANES_ENV = "VSJAX_LANES"


def lanes_default() -> int:
    """`Walk.lanes`'s default: the environment's `VSJAX_LANES` (a count >= 1),
    else `LANES_CPU` on the CPU and `LANES_ACCELERATOR` on a GPU or TPU."""
    value = os.environ.get(LANES_ENV, "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"{LANES_ENV} = {value!r} must be a count of lanes >= 1")
        return int(value)
    return LANES_CPU if jax.default_backend() == "cpu" else LANES_ACCELERATOR


def tail_lanes_once() -> int | None:
    """For a program walked once (a process that walks one case and exits): no
    tail phases (0), unless `VSJAX_TAIL_LANES` is set (None: `Walk`'s default)."""
    return None if TAIL_ENV in os.environ else 0


class AngularGrid(eqx.Module):
    """Exit-direction bins: polar angle theta from the outward normal, azimuth phi
    from the plane of incidence (0 = forward side), both in degrees; phi in [0, 180]
    (the two sides of the plane of incidence are folded together)."""

    theta_edges: tuple[float, ...] = tuple(float(t) for t in range(0, 91, 5))
    phi_edges: tuple[float, ...] = tuple(float(p) for p in range(0, 181, 15))

    def __check_init__(self):
        for name, edges, top in (("theta_edges", self.theta_edges, 90.0), ("phi_edges", self.phi_edges, 180.0)):
            e = list(edges)
            if len(e) < 2 or e != sorted(e) or len(set(e)) != len(e) or e[0] < 0 or e[-1] > top:
                raise ValueError(f"{name} must increase strictly within [0, {top:g}] degrees, got {edges}")

    def projected_solid_angle(self):
        """Integral of cos(theta) d omega over each bin, both sides of the plane
        of incidence together, shape (n_theta, n_phi), sr."""
        import numpy as np

        t = np.radians(self.theta_edges)
        p = np.radians(self.phi_edges)
        ring = 0.5 * np.diff(np.sin(t) ** 2)
        return 2 * np.outer(ring, np.diff(p))


class Walk(eqx.Module):
    """Static configuration of a walk: what is compiled, not the physical numbers."""

    n_photons: int = 100_000
    n_steps: int = 2000
    lanes: int = dataclasses.field(default_factory=lanes_default)
    block: int = 8
    grid: AngularGrid | None = None
    track_azimuth: bool = False
    precision: str = "float64"
    generator: str = "hash"
    front: AbstractFace = Smooth()
    back: AbstractFace = Smooth()
    devices: int = 1
    keep_capped: bool = False
    tail_lanes: int = dataclasses.field(default_factory=tail_lanes_from_env)

    def __check_init__(self):
        for name in ("n_photons", "n_steps", "lanes", "block"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} = {v!r} must be an integer >= 1")
        if self.precision not in ("float32", "float64"):
            raise ValueError(f"precision = {self.precision!r} must be 'float32' or 'float64'")
        if not isinstance(self.tail_lanes, int) or isinstance(self.tail_lanes, bool) or self.tail_lanes < 0:
            raise ValueError(f"tail_lanes = {self.tail_lanes!r} must be an integer >= 0 (0: no tail phases)")
        if self.keep_capped and self.devices != 1:
            raise ValueError(f"keep_capped: walks are continued on one device, not devices = {self.devices}")
        check_devices(self.devices)
        if self.generator not in ("hash", "threefry"):
            raise ValueError(f"generator = {self.generator!r} must be 'hash' or 'threefry'")
        for name, face in (("front", self.front), ("back", self.back)):
            if not isinstance(face, (Smooth, Rough)):
                raise ValueError(f"{name} must be Smooth() or Rough(relief), got {face!r}")

    @property
    def dtype(self):
        return jnp.float32 if self.precision == "float32" else jnp.float64


Walk.__init__.__doc__ = """**Arguments:**

- `n_photons`: photons to follow (after the analytic ballistic part).
- `n_steps`: the most steps (interactions or face hits) one photon may take
  after its forced first collision; what is still inside then is the `residual`.
- `lanes`: photons processed side by side, all of them even for fewer photons
  (memory scales with this, not with `n_photons`); default `lanes_default()`.
- `block`: steps between refills of finished lanes.
- `grid`: exit-direction bins for BRDF/BTDF tallies, or None for integrals only.
- `track_azimuth`: follow the azimuth (needed for angular tallies at oblique
  incidence; at normal incidence the tallies are azimuth-averaged).
- `precision`: "float32" or "float64" arithmetic in the walk.
- `generator`: "hash" (fast counter hash, `_rng.py`) or "threefry" (JAX's
  generator, slower; for cross-checks of the streams).
- `devices`: the photons are shared out across the first `devices` JAX devices
  (`_devices.py`); the counts are the same as on one.
- `keep_capped`: `walk` also returns the photons still inside at the step cap
  (`Capped`, room for `n_photons`), so that a further walk can continue them
  (`resume`); one device only.
- `tail_lanes`: the narrowest of the tail phases the active lanes are gathered
  into as photons finish (0: none, one loop at full width: a smaller program,
  slower walks); default `tail_lanes_from_env()`.
"""


class WalkTally(eqx.Module):
    """What a walk returns (counts are exact integers; sums are per unit weight)."""

    counts: Array  # int32 (4 or 6, n_steps + 2): photons by ending and interaction count
    angular: Array | None  # (2, n_theta, n_phi): sum over exits of (1-kappa)^m
    angular_sq: Array | None  # the same for (1-kappa)^(2m)
    photons: Array  # int32: the number of photons followed
    weight: Array  # W, the weight of every MC photon (forced collision)
    R_specular: Array
    T_direct: Array
    steps: Array  # total steps taken by all photons (float)


class Ballistic(eqx.Module):
    """The unscattered beam in closed form, for smooth faces with air outside."""

    R_specular: Array
    T_direct: Array
    weight: Array  # 1 - R_specular - T_direct: what interacts at least once
    nu_t: Array  # cosine of the refracted beam inside
    p_forward: Array  # probability that the first collision is on a forward pass
    expm1_neg_pass: Array  # exp(-tau/nu_t) - 1, the loss on one pass


def ballistic(tau: Array, n: Array, nu_in: Array) -> Ballistic:
    """Unscattered reflection and transmission with all internal reflections.

    With r the Fresnel reflectance (the same outside and inside, by reciprocity),
    e = exp(-tau / nu_t) and rho = r^2 e^2 the loss over a round trip:
    T_direct = (1-r)^2 e / (1-rho), R_specular = r + (1-r)^2 r e^2 / (1-rho).
    """
    one = jnp.ones_like(n)
    r_out = fresnel_r(nu_in, one, n)
    nu_t = cos_snell(nu_in, one, n)
    r_in = fresnel_r(nu_t, n, one)
    e = jnp.exp(-tau / nu_t)
    em1 = jnp.expm1(-tau / nu_t)  # e - 1, kept apart: accurate for tiny tau
    rho = r_in * r_in * e * e
    into = 1 - r_out
    t_direct = into * e * (1 - r_in) / (1 - rho)
    r_spec = r_out + into * e * e * r_in * (1 - r_in) / (1 - rho)
    # interaction mass on the two passes of a round trip: (1-e) and r_in e (1-e)
    p_forward = 1 / (1 + r_in * e)
    weight = into * (-em1) * (1 + r_in * e) / (1 - rho)
    return Ballistic(r_spec, t_direct, weight, nu_t, p_forward, em1)


def _scatter(phase: AbstractPhase, ux, uy, uz, u_cos, u_azimuth, track_azimuth: bool):
    """New direction after scattering by the phase function (3-D rotation)."""
    c = jnp.clip(phase.sample(u_cos), -1, 1)
    sin_s = jnp.sqrt(jnp.maximum(1 - c * c, 0))
    cos_p = cos_2pi(u_azimuth)
    sin_perp = jnp.sqrt(jnp.maximum(1 - uz * uz, 0))
    if not track_azimuth:
        uz_new = jnp.clip(uz * c + sin_perp * sin_s * cos_p, -1, 1)
        return ux, uy, uz_new
    sin_p = sin_2pi(u_azimuth)
    pole = jnp.abs(uz) > _NU_POLE
    safe = jnp.where(pole, 1, sin_perp)
    ux_g = sin_s * (ux * uz * cos_p - uy * sin_p) / safe + ux * c
    uy_g = sin_s * (uy * uz * cos_p + ux * sin_p) / safe + uy * c
    uz_g = -sin_s * cos_p * sin_perp + uz * c
    ux_n = jnp.where(pole, sin_s * cos_p, ux_g)
    uy_n = jnp.where(pole, sin_s * sin_p, uy_g)
    uz_n = jnp.where(pole, jnp.sign(uz) * c, uz_g)
    norm = lax.rsqrt(ux_n * ux_n + uy_n * uy_n + uz_n * uz_n)  # keep unit length in float32
    return ux_n * norm, uy_n * norm, uz_n * norm


def exit_bins(exit_cos, ux, uy, theta_edges, phi_edges, track_azimuth: bool):
    """(theta bin, phi bin, inside the grid) of exits with cosine `exit_cos` in
    air and azimuth from (ux, uy) (phi folded into [0, 180] degrees)."""
    n_theta, n_phi = theta_edges.shape[0] - 1, phi_edges.shape[0] - 1
    theta = jnp.degrees(jnp.arccos(jnp.clip(exit_cos, 0, 1)))
    it = jnp.clip(jnp.searchsorted(theta_edges, theta, side="right") - 1, 0, n_theta - 1)
    phi = jnp.arctan2(jnp.abs(uy), ux) if track_azimuth else jnp.zeros_like(theta)
    ip = jnp.clip(jnp.searchsorted(phi_edges, phi, side="right") - 1, 0, n_phi - 1)
    inside = (theta >= theta_edges[0]) & (theta <= theta_edges[-1])
    if track_azimuth:
        inside &= (phi >= phi_edges[0]) & (phi <= phi_edges[-1])
    return it, ip, inside


class _Lanes(eqx.Module):
    photon: Array  # int32 photon index
    seed: Array  # uint32 photon seed
    step: Array  # int32 steps taken by this photon
    z: Array  # depth in mean free paths
    ux: Array
    uy: Array
    uz: Array
    m: Array  # int32 interactions so far
    active: Array  # bool
    # rough faces: the photon is at a face, about to meet its relief (from air
    # if `outside`); its direction points towards the face
    pending: Array
    outside: Array
    # ending recorded during the current block (a photon that left keeps its
    # last direction inside, up to the sign of uz, until the block is recorded)
    done: Array
    code: Array


# what a photon's walk needs to go on after the step cap
CAPPED_FIELDS = ("photon", "seed", "step", "z", "ux", "uy", "uz", "m", "pending", "outside")


class Capped(eqx.Module):
    """The photons a walk left inside at its step cap (`Walk(keep_capped=True)`),
    in the order they were capped; the first `count` entries are photons.  Walked
    on with `walk(..., resume=(capped, tally))`, each continues exactly as in one
    longer walk: its random numbers depend only on (key, photon, step)."""

    photon: Array
    seed: Array
    step: Array
    z: Array
    ux: Array
    uy: Array
    uz: Array
    m: Array
    pending: Array
    outside: Array
    count: Array  # int32


def walk(
    config: Walk, tau: Array, n: Array, nu_in: Array, phase: AbstractPhase, key: Array, kappa: Array,
    photons: Array | None = None, measured: Array | None = None, first: Array | int = 0,
    cap: Array | int | None = None, resume: tuple[Capped, WalkTally] | None = None,
) -> WalkTally | tuple[WalkTally, Capped]:
    """Follow the photons; see the module docstring. Jit with eqx.filter_jit.

    ``photons`` (a traced integer, at most ``config.n_photons``) follows fewer
    photons without recompiling, so each case of a batch can have its own count;
    photon ``i`` has the same walk whatever the count.

    ``measured`` (bool (2, n_theta, n_phi) on ``config.grid``: front, back) marks
    the exit bins an instrument sees; the exits into them are counted again by
    interaction count (rows `MEASURED_FRONT`, `MEASURED_BACK` of the counts), so
    what the instrument would integrate is known for every kappa from one walk.

    ``first`` (traced): the photons are ``first, ..., first + photons - 1``, so
    several walks (devices, `_devices.py`) share out one photon range exactly.

    Chunks (`cap` traced, at most ``config.n_steps``, which sizes the tallies):
    photons stop after `cap` steps; with ``config.keep_capped`` the walk also
    returns them (`Capped`), and ``resume=(capped, tally)`` walks them on to the
    new `cap`, adding to `tally`: the counts of walks in chunks of 500 steps
    equal those of one walk to the last cap (`_estimate.forward_batch` with
    ``steps="auto"``).
    """
    if config.devices > 1:
        return walk_on_devices(config, tau, n, nu_in, phase, key, kappa, photons, measured, first)
    out = walk_exact(config, tau, n, nu_in, phase, key, kappa, photons, measured, first, cap, resume)
    if config.keep_capped:
        return float_sums(out[0], config.dtype), out[1]
    return float_sums(out, config.dtype)


def float_sums(tally: WalkTally, dtype) -> WalkTally:
    """`walk_exact`'s tally with its fixed-point sums (the angular tallies, the
    step total) in `dtype`, as `walk` returns it."""
    ang = None if tally.angular is None else _unfixed(tally.angular, dtype)
    ang_sq = None if tally.angular_sq is None else _unfixed(tally.angular_sq, dtype)
    return WalkTally(tally.counts, ang, ang_sq, tally.photons, tally.weight, tally.R_specular, tally.T_direct,
                     tally.steps.astype(dtype))


def walk_exact(config, tau, n, nu_in, phase, key, kappa, photons=None, measured=None, first=0, cap=None, resume=None):
    """`walk` on one device with the angular tallies and the step total as
    integers (`FIXED_BITS`), so that several walks add exactly (`_devices.py`).
    A resumed tally's sums (`walk`'s, in its dtype) are converted back."""
    dtype = config.dtype
    tau, n, nu_in, kappa = (jnp.asarray(x, dtype) for x in (tau, n, nu_in, kappa))
    phase = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), phase)
    one = jnp.ones((), dtype)
    word = _rng.key_word(key)

    def draw(seed, photon, counter, count):
        if config.generator == "threefry":
            return _rng.threefry_uniforms(key, photon, counter, count, dtype)
        return _rng.uniforms(seed, counter, count, dtype)

    K = config.n_steps
    stop = K if cap is None else jnp.minimum(jnp.asarray(cap, jnp.int32), K)  # the step cap of this walk
    S = config.n_photons  # room for capped photons (config.keep_capped)
    if resume is not None:  # the photons to follow are the capped ones, by their place in `Capped`
        photons, first = resume[0].count, 0
    N = jnp.asarray(config.n_photons if photons is None else photons, jnp.int32)
    first = jnp.asarray(first, jnp.int32)
    end = first + N  # one past the last photon index
    smooth = isinstance(config.front, Smooth) and isinstance(config.back, Smooth)
    beam = ballistic(tau, n, nu_in)
    sin_t = jnp.sqrt(jnp.maximum(1 - beam.nu_t * beam.nu_t, 0))
    if smooth:  # the whole unscattered beam in closed form, forced first collision
        weight, R_specular, T_direct = beam.weight, beam.R_specular, beam.T_direct
    elif isinstance(config.front, Smooth):  # only the first-surface mirror reflection
        r_out = fresnel_r(nu_in, one, n)
        weight, R_specular, T_direct = 1 - r_out, r_out, jnp.zeros_like(r_out)
    else:  # a rough front: everything by MC, from the first facet on
        weight, R_specular, T_direct = one, jnp.zeros_like(one), jnp.zeros_like(one)
    q = 1 - kappa

    grid = config.grid
    if grid is not None:
        theta_edges = jnp.asarray(grid.theta_edges, dtype)
        phi_edges = jnp.radians(jnp.asarray(grid.phi_edges, dtype))
        n_theta, n_phi = len(grid.theta_edges) - 1, len(grid.phi_edges) - 1

    def start(lanes: _Lanes, take: Array, photon: Array) -> _Lanes:
        """Begin photons in lanes ``take``: forced first collision, then scatter
        (smooth faces); or at the front face (rough faces, see `start_rough`);
        or, continuing (`resume`), the capped photons at places ``photon``."""
        if resume is not None:
            kept = resume[0]
            new = tuple(jnp.where(take, getattr(kept, f)[photon], getattr(lanes, f)) for f in CAPPED_FIELDS)
            lanes = eqx.tree_at(lambda s: tuple(getattr(s, f) for f in CAPPED_FIELDS), lanes, new)
            return eqx.tree_at(lambda s: s.active, lanes, lanes.active | take)
        if not smooth:
            return start_rough(lanes, take, photon)
        seed = _rng.photon_seed(word, photon)
        zero = jnp.zeros_like(photon)
        u, u_cos, u_azimuth = draw(seed, photon, zero, 3)
        forward = u < beam.p_forward
        v = jnp.where(forward, u / beam.p_forward, (u - beam.p_forward) / (1 - beam.p_forward))
        depth = -jnp.log1p(v * beam.expm1_neg_pass) * beam.nu_t  # along z, in mfp
        z = jnp.clip(jnp.where(forward, depth, tau - depth), 0, tau)
        uz0 = jnp.where(forward, beam.nu_t, -beam.nu_t)
        ux0 = jnp.broadcast_to(sin_t, uz0.shape)
        ux, uy, uz = _scatter(
            phase, ux0, jnp.zeros_like(uz0), uz0,
            u_cos, u_azimuth, config.track_azimuth,
        )
        pick = lambda new, old: jnp.where(take, new, old)
        return eqx.tree_at(
            lambda s: (s.photon, s.seed, s.step, s.z, s.ux, s.uy, s.uz, s.m, s.active),
            lanes,
            (
                pick(photon, lanes.photon), pick(seed, lanes.seed), pick(zero, lanes.step),
                pick(z, lanes.z), pick(ux, lanes.ux), pick(uy, lanes.uy), pick(uz, lanes.uz),
                pick(zero + 1, lanes.m), lanes.active | take,
            ),
        )

    def start_rough(lanes: _Lanes, take: Array, photon: Array) -> _Lanes:
        """A rough front: the photon waits at the front face, in air, for its
        first facet.  A smooth front over a rough back: it enters refracted (the
        mirror reflection is done analytically) and flies freely."""
        seed = _rng.photon_seed(word, photon)
        zero = jnp.zeros_like(photon)
        rough_front = isinstance(config.front, Rough)
        sin_i = jnp.sqrt(jnp.maximum(1 - nu_in * nu_in, 0))
        ux0 = jnp.broadcast_to(sin_i if rough_front else sin_t, photon.shape).astype(dtype)
        uz0 = jnp.broadcast_to(nu_in if rough_front else beam.nu_t, photon.shape).astype(dtype)
        pick = lambda new, old: jnp.where(take, new, old)
        flag = jnp.full(photon.shape, rough_front)
        return eqx.tree_at(
            lambda s: (s.photon, s.seed, s.step, s.z, s.ux, s.uy, s.uz, s.m, s.active, s.pending, s.outside),
            lanes,
            (
                pick(photon, lanes.photon), pick(seed, lanes.seed), pick(zero, lanes.step),
                pick(jnp.zeros_like(ux0), lanes.z), pick(ux0, lanes.ux), pick(jnp.zeros_like(ux0), lanes.uy),
                pick(uz0, lanes.uz), pick(zero, lanes.m), lanes.active | take,
                pick(flag, lanes.pending), pick(flag, lanes.outside),
            ),
        )

    def bounce(face, vx, vy, vz, n_i, n_t, u1, u2, u3, u4):
        """One meeting with a face (local frame, v = -direction, vz > 0).
        Returns the outgoing direction in that frame, whether it crossed the
        face, and whether it leaves the relief (else it meets it again)."""
        if isinstance(face, Smooth):
            zero = jnp.zeros_like(vz)
            ox, oy, oz, reflected = facet_scatter(vx, vy, vz, zero, zero, zero + 1, n_i, n_t, u3)
            return ox, oy, oz, ~reflected, jnp.ones_like(reflected)
        mx, my, mz = face.relief.sample_visible(vx, vy, vz, u1, u2)
        ox, oy, oz, reflected = facet_scatter(vx, vy, vz, mx, my, mz, n_i, n_t, u3)
        away = jnp.where(reflected, oz, -oz)  # > 0: heading away from the relief
        nu_o = jnp.clip(jnp.abs(oz), 1e-12, 1)
        leaves = (away > 0) & (u4 < face.relief.G1(nu_o))
        return ox, oy, oz, ~reflected, leaves

    def step_general(lanes: _Lanes) -> _Lanes:
        """One interaction, or one meeting with a face, for every active lane
        (any faces; no path folding, since a rough face has no critical angle)."""
        k = lanes.step
        u_path, u1, u2, u3, u4 = draw(lanes.seed, lanes.photon, k + 1, 5)
        s = -jnp.log(u_path)
        uz = lanes.uz
        nu = jnp.abs(uz)
        going_down = uz > 0
        to_face = jnp.where(going_down, tau - lanes.z, lanes.z)
        at_face = lanes.pending | (s * nu >= to_face)
        at_back = jnp.where(lanes.pending, lanes.z > 0.5 * tau, going_down)
        # interaction inside
        sx, sy, sz = _scatter(phase, lanes.ux, lanes.uy, uz, u1, u2, config.track_azimuth)
        z_int = jnp.clip(lanes.z + s * uz, 0, tau)
        # the face: local frame with z towards the side the light comes from
        from_air = lanes.pending & lanes.outside
        n_i = jnp.where(from_air, one, n)
        n_t = jnp.where(from_air, n, one)
        if config.track_azimuth:
            vx, vy = -lanes.ux, -lanes.uy
        else:  # an isotropic face only sees the polar angle
            vx, vy = -jnp.sqrt(jnp.maximum(1 - nu * nu, 0)), jnp.zeros_like(nu)
        args = (vx, vy, nu, n_i, n_t, u1, u2, u3, u4)
        front, back = config.front, config.back
        # one bounce with per-lane alpha only for the stretchable reliefs, whose
        # alpha is all they are; other reliefs (tables) bounce on both faces
        if type(front) is type(back) and (
            isinstance(front, Smooth)
            or (type(front.relief) is type(back.relief) and type(front.relief) in (Beckmann, GGX))
        ):
            if isinstance(front, Rough):  # one relief type: one bounce, per-lane roughness
                alpha = jnp.where(at_back, back.relief.alpha, front.relief.alpha).astype(dtype)
                front = eqx.tree_at(lambda f: f.relief.alpha, front, alpha)
            out = bounce(front, *args)
        else:
            f, b = bounce(front, *args), bounce(back, *args)
            out = tuple(jnp.where(at_back, bb, ff) for ff, bb in zip(f, b))
        ox, oy, oz, crossed, leaves = out
        outside_new = jnp.where(crossed, ~from_air, from_air)
        # back to the slab's frame: the local z points into the side the light
        # came from (+z inside at the front face and in air below the back face)
        side_sign = jnp.where(at_back == from_air, 1, -1).astype(dtype)
        uz_face = side_sign * oz
        ux_face, uy_face = (ox, oy) if config.track_azimuth else (lanes.ux, lanes.uy)
        exits = at_face & outside_new & leaves
        single = [isinstance(f_, Rough) and f_.single_scattering for f_ in (config.front, config.back)]
        lost = at_face & ~leaves & (jnp.where(at_back, single[1], single[0]) if any(single) else False)
        z_face = jnp.where(at_back, tau, jnp.zeros_like(tau))
        keep = lambda new, old: jnp.where(lanes.active, new, old)
        z_new = jnp.where(at_face, z_face, z_int)
        ux_new = jnp.where(at_face, ux_face, sx)
        uy_new = jnp.where(at_face, uy_face, sy)
        uz_new = jnp.where(at_face, uz_face, sz)
        m_new = lanes.m + jnp.where(at_face, 0, 1)
        k_new = k + 1
        leave = lanes.active & (exits | lost)
        capped = lanes.active & ~leave & (k_new >= stop)
        ended = leave | capped
        code = jnp.where(exits, jnp.where(at_back, BACK, FRONT), jnp.where(lost, LOST, INSIDE))
        return eqx.tree_at(
            lambda s: (s.step, s.z, s.ux, s.uy, s.uz, s.m, s.active, s.pending, s.outside, s.done, s.code),
            lanes,
            (
                keep(k_new, k), keep(z_new, lanes.z), keep(ux_new, lanes.ux), keep(uy_new, lanes.uy),
                keep(uz_new, uz), keep(m_new, lanes.m), lanes.active & ~ended,
                keep(at_face & ~leaves, lanes.pending), keep(outside_new, lanes.outside),
                lanes.done | ended, jnp.where(ended, code, lanes.code),
            ),
        )

    def step(lanes: _Lanes) -> _Lanes:
        """One interaction or one face hit for every active lane."""
        if not smooth:
            return step_general(lanes)
        k = lanes.step
        # counter 0 belongs to the forced first collision
        u_path, u_cos, u_azimuth, u_face = draw(lanes.seed, lanes.photon, k + 1, 4)
        s = -jnp.log(u_path)
        uz = lanes.uz
        nu = jnp.abs(uz)
        nu_out = cos_snell(nu, n, one)
        tir = nu_out <= 0
        # the path unfolded through the mirrors of both faces (exact when tir;
        # the identity when the free path ends inside the slab)
        period = 2 * tau
        t = (lanes.z + s * uz) / period
        unfolded = period * (t - jnp.floor(t))
        mirrored = unfolded > tau
        z_fold = jnp.where(mirrored, period - unfolded, unfolded)
        going_down = uz > 0
        to_face = jnp.where(going_down, tau - lanes.z, lanes.z)
        hit = (s * nu >= to_face) & ~tir
        # interaction (no face hit, or a folded path beyond the critical angle)
        uz_in = jnp.where(mirrored, -uz, uz)
        sx, sy, sz = _scatter(
            phase, lanes.ux, lanes.uy, uz_in,
            u_cos, u_azimuth, config.track_azimuth,
        )
        # face hit: reflect with probability R_F, else leave
        r_face = fresnel_r(nu, n, one)
        reflect = u_face < r_face
        leave = lanes.active & hit & ~reflect
        z_face = jnp.where(going_down, tau, jnp.zeros_like(tau))
        z_new = jnp.where(hit, z_face, jnp.clip(z_fold, 0, tau))
        ux_new = jnp.where(hit, lanes.ux, sx)
        uy_new = jnp.where(hit, lanes.uy, sy)
        uz_new = jnp.where(hit, -uz, sz)
        m_new = lanes.m + jnp.where(hit, 0, 1)
        k_new = k + 1
        capped = lanes.active & ~leave & (k_new >= stop)
        ended = leave | capped
        code = jnp.where(leave, jnp.where(going_down, BACK, FRONT), INSIDE)
        keep = lambda new, old: jnp.where(lanes.active, new, old)
        return eqx.tree_at(
            lambda s: (s.step, s.z, s.ux, s.uy, s.uz, s.m, s.active, s.done, s.code),
            lanes,
            (
                keep(k_new, k), keep(z_new, lanes.z), keep(ux_new, lanes.ux), keep(uy_new, lanes.uy),
                keep(uz_new, uz), keep(m_new, lanes.m), lanes.active & ~ended,
                lanes.done | ended, jnp.where(ended, code, lanes.code),
            ),
        )

    def record(lanes: _Lanes, tallies):
        """Add the endings of this block to the tallies and clear them."""
        counts, ang, ang_sq, steps, kept = tallies
        hits = lanes.done.astype(jnp.int32)
        counts = counts.at[lanes.code, lanes.m].add(hits)
        steps = steps + jnp.sum(jnp.where(lanes.done, lanes.step, 0).astype(jnp.int64))
        if grid is not None:
            left = lanes.done & ((lanes.code == FRONT) | (lanes.code == BACK))
            # exit direction in air: Snell for the polar angle, azimuth unchanged
            # (smooth walk: the last direction inside is kept); the general walk
            # keeps the direction in air
            exit_cos = cos_snell(jnp.abs(lanes.uz), n, one) if smooth else jnp.abs(lanes.uz)
            it, ip, inside_grid = exit_bins(exit_cos, lanes.ux, lanes.uy, theta_edges, phi_edges, config.track_azimuth)
            w = jnp.where(left & inside_grid, jnp.power(q, lanes.m.astype(dtype)), 0)
            face = jnp.where(lanes.code == BACK, 1, 0)
            ang = ang.at[face, it, ip].add(_fixed(w))
            ang_sq = ang_sq.at[face, it, ip].add(_fixed(w * w))
            if measured is not None:
                seen = left & inside_grid & measured[face, it, ip]
                counts = counts.at[MEASURED_FRONT + face, lanes.m].add(seen.astype(jnp.int32))
        if kept is not None:  # the capped photons into the next free places
            stay = lanes.done & (lanes.code == INSIDE)
            place = jnp.where(stay, kept.count + jnp.cumsum(stay, dtype=jnp.int32) - 1, S)
            kept = Capped(
                *(getattr(kept, f).at[place].set(getattr(lanes, f), mode="drop") for f in CAPPED_FIELDS),
                count=kept.count + jnp.sum(stay, dtype=jnp.int32),
            )
        lanes = eqx.tree_at(lambda s: s.done, lanes, jnp.zeros_like(lanes.done))
        return lanes, (counts, ang, ang_sq, steps, kept)

    def block(carry):
        lanes, next_photon, tallies = carry
        idle = ~lanes.active
        rank = jnp.cumsum(idle, dtype=jnp.int32) - 1
        photon = next_photon + rank
        take = idle & (photon < end)
        lanes = start(lanes, take, jnp.where(take, photon, 0))
        next_photon = jnp.minimum(next_photon + jnp.sum(idle, dtype=jnp.int32), end)
        lanes = lax.fori_loop(0, config.block, lambda _, s: step(s), lanes)
        lanes, tallies = record(lanes, tallies)
        return lanes, next_photon, tallies

    # all the lanes whatever the photon count, so walks of different counts
    # are one program (compiled once, `_cache.py`); spare lanes cost nothing
    # measurable (1000 photons of 12 rough configurations, tail phases on:
    # 1.03-1.14 s per call on 1000 lanes, 1.00-1.25 s on 2048, 2026-12-21)
    width = config.lanes
    widths = [width]
    while config.tail_lanes and widths[-1] // _NARROWING >= config.tail_lanes:
        widths.append(widths[-1] // _NARROWING)
    widths.append(0)  # the last phase runs until no photon is left

    def new_lanes(size):
        zi = jnp.zeros(size, jnp.int32)
        zf = jnp.zeros(size, dtype)
        no = zi.astype(bool)
        return _Lanes(zi, zi.astype(jnp.uint32), zi, zf, zf, zf, zf + 1, zi, no, no, no, no, zi)

    if grid is not None:
        ang = jnp.zeros((2, n_theta, n_phi), jnp.int64)
        ang_sq = jnp.zeros((2, n_theta, n_phi), jnp.int64)
    else:
        ang = ang_sq = jnp.zeros((), jnp.int64)
    if measured is not None and grid is None:
        raise ValueError("measured: needs an angular grid (config.grid)")
    rows = 4 if measured is None else 6
    counts, steps = jnp.zeros((rows, K + 2), jnp.int32), jnp.zeros((), jnp.int64)
    if resume is not None:  # go on from the earlier chunks' tallies, less the capped photons now walked on
        kept, before = resume
        counts = before.counts.at[INSIDE].set(0)
        steps = before.steps.astype(jnp.int64) - jnp.sum(
            jnp.where(jnp.arange(S, dtype=jnp.int32) < kept.count, kept.step, 0).astype(jnp.int64))
        if grid is not None:
            ang, ang_sq = _fixed(before.angular), _fixed(before.angular_sq)
    kept = None
    if config.keep_capped:
        fresh = new_lanes(S)
        kept = Capped(*(getattr(fresh, f) for f in CAPPED_FIELDS), count=jnp.zeros((), jnp.int32))
    tallies = (counts, ang, ang_sq, steps, kept)
    lanes = new_lanes(widths[0])
    next_photon = first
    for i, size in enumerate(widths[:-1]):
        narrower = widths[i + 1]
        cond = lambda c, narrower=narrower: (c[1] < end) | (jnp.sum(c[0].active, dtype=jnp.int32) > narrower)
        lanes, next_photon, tallies = lax.while_loop(cond, block, (lanes, next_photon, tallies))
        if narrower:
            # gather the (at most `narrower`) active lanes into a narrower array
            count = jnp.sum(lanes.active, dtype=jnp.int32)
            (idx,) = jnp.nonzero(lanes.active, size=narrower, fill_value=0)
            lanes = jax.tree_util.tree_map(lambda a: a[idx], lanes)
            lanes = eqx.tree_at(lambda s: s.active, lanes, lanes.active & (jnp.arange(narrower, dtype=jnp.int32) < count))
    counts, ang, ang_sq, steps, kept = tallies
    tally = WalkTally(
        counts, ang if grid is not None else None, ang_sq if grid is not None else None,
        N if resume is None else resume[1].photons, weight, R_specular, T_direct, steps,
    )
    return tally if kept is None else (tally, kept)
