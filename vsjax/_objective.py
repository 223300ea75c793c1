"""The objective of the paper's inverse problem at one wavelength.

Protocol
--------
- `Scene` holds both sides of the comparison for one wavelength: the model's
  configurations (plate thickness x incidence angle, the compiled walk
  configuration, the instrument's masks) and the data's integral reflectance
  and transmittance R_E, T_E with their weights w.  `build_scene(ds, ...)` makes
  one from a dataset (`_dataset.py` schema).
- `scene_tally(scene, mu, g, gamma, photons)` runs every configuration in one
  compiled call; configuration c walks with `fold_in(scene.key, c)`.  Common
  random numbers across parameter values (the walks of a configuration depend
  on (mu, g, gamma) only, so Phi is smooth), independent ones across
  configurations: with one key for all, the MC errors of all plates and angles
  were coherent (at the truth R +0.5 percent in every one, T -0.5 percent),
  and a coherent error looks like a parameter change.
- `model_values(scene, tally, kappa)`: R_T, T_T of every configuration as the
  instrument reports them, for any kappa, from the same walks (the counts by
  interaction number; `_estimate.py`).
- `phi(scene, R_T, T_T)`:  Phi = sum w {[R_T/R_E - 1]^2 + [T_T/T_E - 1]^2}.
- `profile_kappa(scene, tally)`: the kappa that minimises Phi for those walks,
  so the search over (mu, g) is two-dimensional and kappa is almost free.
- A joint fit (`build_scene(shape_plate=p)`, `Shape`): plate p's
  normal-incidence BTDF, as theta-ring means with the paper's scale factor
  profiled out, joins the residual vector (`joint_terms`: the integrals',
  then one per ring) and the chi^2 of the Gamma search.  Phi
  itself stays the paper's (integrals only), so it compares across scenes.

Sources of R_E, T_E (``source``):

- ``"sphere"``: the dataset's integral `R`, `T` (integrating sphere, specular
  reflection and direct beam included); the model gives its total R and T.
- ``"goniometer"``: the measured BRDF/BTDF integrated by the instrument's
  quadrature (`Goniometer.integrate`) over the bins that hold data and that
  the instrument measures; the model counts its exits into the very same bins
  (`walk(..., measured=...)`), plus the delta functions of smooth faces where
  their bin is measured.  Masks and quadrature are therefore identical.
- ``"auto"``: sphere values where every configuration has them, else the
  goniometer.

Shapes: C configurations (plates x angles that have data), in the order of
`Scene.labels`.  Everything the objective touches is jnp, so the whole fit
compiles into one program.
"""

from __future__ import annotations

import dataclasses
import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from ._estimate import AUTO_MAX_STEPS, estimate, integrals, walk_in_chunks
from ._instrument import Goniometer
from ._interface import AbstractFace, Smooth
from ._phase import GeneralizedHG, HenyeyGreenstein
from ._slab import check_count, check_range
from ._walk import BACK, FRONT, MEASURED_BACK, MEASURED_FRONT, Walk, WalkTally, lanes_default, walk

# the paper's angles and weights: w(45) = 1/2 (less accurate), 1 otherwise
PAPER_ANGLES = (10.0, 20.0, 30.0, 45.0)
PAPER_WEIGHTS = {45.0: 0.5}

# kappa is profiled on logit(kappa) in this range (kappa from 1e-7 to 0.9999),
# first on a grid, then by golden-section search around the best grid point
_LOGIT_LO, _LOGIT_HI = -16.0, 9.2
_KAPPA_GRID = 64
_GOLDEN_STEPS = 40
# the shape plate's walks: a stream apart from the configurations' (0 .. C-1),
# with SHAPE_PHOTONS times the configurations' photons: the rings' MC error is
# larger than the integrals' (measured: 1-3 percent per ring at 2e4 photons on a
# plate of h/mu = 2).  Cheap where the plate is thin; not where the thinnest is
# thick (the bundled PMMA's, h/mu ~13: a third of its Gamma search, 2026-12-21)
SHAPE_STREAM = 2**30
SHAPE_PHOTONS = 8


class Scene(eqx.Module):
    """One wavelength's configurations, instrument and data (see the module docstring)."""

    config: Walk
    thickness: Array  # (C,) mm
    n: Array  # host index
    nu_in: Array  # (C,) cosine of the incidence angle
    key: Array
    R_E: Array  # (C,)
    T_E: Array  # (C,)
    weight: Array  # (C,)
    rel_uncertainty: Array  # (2C,): relative uncertainty of R_E (C), then T_E (C)
    measured: Array | None  # (C, 2, n_theta, n_phi) bool, goniometer source only
    delta_R: Array  # (C,) bool: the specular reflection's bin is measured
    delta_T: Array  # (C,) bool: the direct beam's bin is measured
    phase_hg: bool = eqx.field(static=True)  # Gamma fixed at 3/2: the cheaper sampler
    labels: tuple = eqx.field(static=True)  # ((plate, incidence_deg), ...)
    shape: "Shape | None" = None  # a BTDF shape fitted jointly (`build_scene(shape_plate=...)`)


class Shape(eqx.Module):
    """The normal-incidence BTDF of one plate as ring means (the distribution is
    azimuth-averaged there, design.md), compared with the model's up to the
    paper's per-distribution scale factor: the shape residuals a joint fit adds
    to the integrals' (`shape_residuals`).

    Why: a thin plate's BTDF shape pins Gamma, but the integrals alone leave a
    valley in (mu, g) along which inner fits wander, and that moves the shape
    more than Gamma does; with the shape in the residual vector the valley is
    pinned too."""

    config: Walk  # the goniometer's grid, no azimuth (normal incidence)
    thickness: Array  # () mm
    ring_weights: Array  # (rings, n_theta * n_phi): measured bins' projected solid angle, rows summing to 1
    delta: Array  # (rings,): per unit T_direct, the direct beam's share of each ring mean
    f_E: Array  # (rings,) measured ring means
    rel: Array  # (rings,) their relative uncertainty (a ring's points are one azimuth-averaged value, design.md)
    weight: float = eqx.field(static=True)  # of each ring's residual, as w of an integral
    plate: str = eqx.field(static=True)


def _phase(scene: Scene, g, gamma):
    C = scene.thickness.shape[0]
    g = jnp.broadcast_to(jnp.asarray(g, scene.thickness.dtype), (C,))
    if scene.phase_hg:
        return HenyeyGreenstein(g)
    return GeneralizedHG(g, jnp.broadcast_to(jnp.asarray(gamma, g.dtype), (C,)))


def _walk_args(scene: Scene, mu, g, gamma, photons) -> tuple:
    """Per configuration (leading axis C): tau, n, nu_in, phase, photons, key."""
    dtype = scene.config.dtype
    tau = (scene.thickness / mu).astype(dtype)
    phase = jax.tree_util.tree_map(lambda x: x.astype(dtype), _phase(scene, g, gamma))
    C = tau.shape[0]
    count = jnp.broadcast_to(jnp.asarray(photons, jnp.int32), (C,))
    n = jnp.broadcast_to(scene.n.astype(dtype), (C,))
    keys = jax.vmap(lambda c: jax.random.fold_in(scene.key, c))(jnp.arange(C, dtype=jnp.uint32))
    return tau, n, scene.nu_in.astype(dtype), phase, count, keys


def scene_tally(scene: Scene, mu, g, gamma, photons) -> WalkTally:
    """Walks of every configuration (leading axis C) at (mu, g, gamma); `photons`
    a traced count <= scene.config.n_photons (fewer early in a search, same
    compilation, same first photons)."""
    mapped = _walk_args(scene, mu, g, gamma, photons)
    zero = jnp.zeros((), scene.config.dtype)
    if scene.measured is None:
        one = lambda a: walk(scene.config, a[0], a[1], a[2], a[3], a[5], zero, a[4])
        return lax.map(one, mapped)
    one = lambda a: walk(scene.config, a[0], a[1], a[2], a[3], a[5], zero, a[4], a[6])
    return lax.map(one, mapped + (scene.measured,))


def scene_step_cap(scene: Scene, mu, kappa, g, gamma, photons: int, tolerance: float) -> tuple[int, float]:
    """The step cap at which the weight left inside every configuration is at
    most `tolerance`, and the largest residual there: the scene's walks (no
    instrument: the residual does not depend on it) continued in chunks
    (`_estimate.walk_in_chunks`)."""
    config = dataclasses.replace(scene.config, n_photons=int(photons), n_steps=AUTO_MAX_STEPS, grid=None, keep_capped=True,
                                 devices=1)  # a pilot: small, on one device
    tau, n, nu_in, phase, count, keys = _walk_args(scene, jnp.asarray(mu), jnp.asarray(g), jnp.asarray(gamma), photons)
    kappa = jnp.full(tau.shape, kappa, config.dtype)
    tally, cap = walk_in_chunks(config, tau, n, nu_in, phase, keys, kappa, count, tolerance=jnp.asarray(tolerance, config.dtype))
    return cap, float(jnp.max(jax.vmap(lambda t, k: integrals(t, k)["residual"])(tally, kappa)))


def shape_rings(scene: Scene, mu, g, gamma, kappa, photons) -> tuple[Array, Array]:
    """The model's ring means of the shape plate's normal-incidence BTDF and
    their standard errors, at (mu, kappa, g, gamma), from SHAPE_PHOTONS x
    `photons` walks on their own stream (`SHAPE_STREAM`)."""
    shape = scene.shape
    dtype = shape.config.dtype
    tau = (shape.thickness / mu).astype(dtype)
    phase = HenyeyGreenstein(jnp.asarray(g, dtype)) if scene.phase_hg else GeneralizedHG(
        jnp.asarray(g, dtype), jnp.asarray(gamma, dtype))
    key = jax.random.fold_in(scene.key, SHAPE_STREAM)
    tally = walk(shape.config, tau, scene.n.astype(dtype), jnp.ones((), dtype), phase, key, jnp.asarray(kappa, dtype),
                 SHAPE_PHOTONS * jnp.asarray(photons, jnp.int32))
    e = estimate(tally, jnp.asarray(kappa, dtype), shape.config)
    A = shape.ring_weights
    dt = shape.f_E.dtype
    f = A @ e.btdf.reshape(-1).astype(dt) + shape.delta * e.T_direct.astype(dt)
    err = jnp.sqrt(A @ (e.btdf_stderr.reshape(-1).astype(dt) ** 2))
    return f, err


def shape_residuals(shape: Shape, f_T) -> Array:
    """sqrt(weight) (s f_T / f_E - 1) per ring, the scale factor s profiled out."""
    x = f_T / shape.f_E
    s = jnp.sum(x) / jnp.maximum(jnp.sum(x * x), 1e-300)
    return math.sqrt(shape.weight) * (s * x - 1)


def model_values(scene: Scene, tally: WalkTally, kappa) -> tuple[Array, Array, Array, Array]:
    """(R_T, T_T, R_stderr, T_stderr), each (C,), as the instrument reports them."""
    out = jax.vmap(lambda t: integrals(t, kappa))(tally)
    if scene.measured is None:
        return out["R"], out["T"], out["R_stderr"], out["T_stderr"]
    R = out["R_measured"] + jnp.where(scene.delta_R, out["R_specular"], 0)
    T = out["T_measured"] + jnp.where(scene.delta_T, out["T_direct"], 0)
    return R, T, out["R_measured_stderr"], out["T_measured_stderr"]


def residuals(scene: Scene, R_T, T_T) -> Array:
    """The 2C weighted relative residuals sqrt(w) (model/data - 1): R's, then T's."""
    s = jnp.sqrt(scene.weight)
    dt = scene.R_E.dtype  # the data's precision, whatever the walk's
    return jnp.concatenate([s * (R_T.astype(dt) / scene.R_E - 1), s * (T_T.astype(dt) / scene.T_E - 1)])


def joint_terms(scene: Scene, tally: WalkTally, mu, kappa, g, gamma, photons) -> tuple[Array, Array]:
    """(joint residuals, their standard deviations).  The residuals: the
    integrals' (`residuals`), then the shape's where the scene has one
    (`shape_residuals`, from `photons` x SHAPE_PHOTONS walks).  Each standard
    deviation: its declared relative uncertainty and the model's relative MC
    error in quadrature, so chi^2 = sum((r / sigma)^2)."""
    R, T, Rs, Ts = model_values(scene, tally, kappa)
    r = residuals(scene, R, T)
    mc = jnp.concatenate([Rs / R, Ts / T]).astype(r.dtype)
    sigma = jnp.sqrt(scene.rel_uncertainty**2 + mc**2)
    if scene.shape is None:
        return r, sigma
    f, err = shape_rings(scene, mu, g, gamma, kappa, photons)
    rs = shape_residuals(scene.shape, f)
    return jnp.concatenate([r, rs.astype(r.dtype)]), jnp.concatenate([sigma, jnp.sqrt(scene.shape.rel**2 + (err / f) ** 2).astype(r.dtype)])


def phi(scene: Scene, R_T, T_T) -> Array:
    """The paper's objective Phi."""
    r = residuals(scene, R_T, T_T)
    return jnp.sum(r * r)


def phi_at_kappa(scene: Scene, tally: WalkTally, kappa) -> Array:
    R, T, _, _ = model_values(scene, tally, kappa)
    return phi(scene, R, T)


def _sigmoid(z):
    return 1 / (1 + jnp.exp(-z))


def _means(scene: Scene, tally: WalkTally, kappa) -> tuple[Array, Array]:
    """R_T, T_T (C,) only (no standard errors): one dot product per row."""
    dtype = tally.weight.dtype
    m = jnp.arange(tally.counts.shape[-1], dtype=dtype)
    left = jnp.exp(m * jnp.log1p(-jnp.asarray(kappa, dtype)))  # (1 - kappa)^m
    per = tally.counts.astype(dtype) @ left * (tally.weight / tally.photons.astype(dtype))[:, None]  # (C, rows)
    if scene.measured is None:
        return per[:, FRONT] + tally.R_specular, per[:, BACK] + tally.T_direct
    R = per[:, MEASURED_FRONT] + jnp.where(scene.delta_R, tally.R_specular, 0)
    T = per[:, MEASURED_BACK] + jnp.where(scene.delta_T, tally.T_direct, 0)
    return R, T


def profile_kappa(scene: Scene, tally: WalkTally) -> tuple[Array, Array]:
    """(kappa, Phi) minimising Phi over kappa for fixed walks: a grid in
    logit(kappa), then golden-section search between the grid neighbours of
    its best point.  Deterministic, so the profiled Phi is as smooth in (mu, g)
    as the walks are."""
    dtype = tally.weight.dtype
    f = lambda z: phi(scene, *_means(scene, tally, _sigmoid(z)))
    zs = jnp.linspace(_LOGIT_LO, _LOGIT_HI, _KAPPA_GRID, dtype=dtype)
    values = jax.vmap(f)(zs)
    i = jnp.argmin(values)
    step = zs[1] - zs[0]
    lo, hi = zs[i] - step, zs[i] + step
    invphi = (math.sqrt(5) - 1) / 2

    def golden(_, c):
        a, b = c
        x1, x2 = b - invphi * (b - a), a + invphi * (b - a)
        left = f(x1) < f(x2)
        return jnp.where(left, a, x1), jnp.where(left, x2, b)

    a, b = lax.fori_loop(0, _GOLDEN_STEPS, golden, (lo, hi))
    z = 0.5 * (a + b)
    fz = f(z)
    better = fz <= values[i]
    z = jnp.where(better, z, zs[i])
    return _sigmoid(z), jnp.minimum(fz, values[i])


# ----------------------------------------------------------------------------
# From a dataset to a Scene


def goniometer_for(ds) -> Goniometer:
    """The instrument of a dataset: bins centred on its (theta, phi) points,
    with the dataset's recorded cone and grazing limit (`instrument` attribute)."""
    inst = json.loads(ds.attrs.get("instrument", "{}") or "{}")
    fields = {k: inst[k] for k in ("specular_cone_deg", "theta_max_deg", "brdf_at_normal_incidence") if k in inst}
    incidence = tuple(float(x) for x in ds["incidence_deg"].values)
    if "theta_edges" in inst and "phi_edges" in inst:  # the bins the data were made on
        return Goniometer(incidence_deg=incidence, theta_edges=tuple(inst["theta_edges"]), phi_edges=tuple(inst["phi_edges"]), **fields)
    return Goniometer.from_points(
        np.asarray(ds["theta_deg"].values, float), np.asarray(ds["phi_deg"].values, float),
        incidence_deg=tuple(float(x) for x in ds["incidence_deg"].values), **fields,
    )


def _has(ds, name) -> bool:
    return name in ds.data_vars


def measured_integrals(ds, plate, wavelength_nm, incidence_deg, gon: Goniometer | None = None):
    """R_E, T_E from the measured BRDF/BTDF of one plate, wavelength and
    incidence: the instrument's quadrature over the bins that hold data and that
    the instrument measures, and the two boolean masks (n_theta, n_phi) used.
    NaN where the dataset has no angular data there."""
    gon = goniometer_for(ds) if gon is None else gon
    out = []
    for name in ("BRDF", "BTDF"):
        if not _has(ds, name):
            out += [math.nan, None]
            continue
        f = np.asarray(ds[name].sel(plate=plate, wavelength_nm=wavelength_nm, incidence_deg=incidence_deg).values, float)
        mask = np.isfinite(f) & gon.mask(name, incidence_deg)
        value = float(gon.integrate(np.where(mask, f, 0.0), name, incidence_deg, where=mask)) if mask.any() else math.nan
        out += [value, mask]
    return out[0], out[2], out[1], out[3]


def normal_btdf_rings(ds, plate, wavelength_nm: float, gon: Goniometer):
    """The measured normal-incidence BTDF of `plate` as ring means over the bins
    that hold data and that the instrument measures: (A, delta, f_E, rel) with
    A (rings, n_theta * n_phi) the averaging weights (projected solid angle),
    delta the direct beam's share per unit T_direct (spread over its polar cap,
    as `synthesize` puts it), f_E and rel the rings' values and relative
    uncertainties (at normal incidence the distribution is azimuth-averaged,
    design.md: a ring's points are copies of one value, not independent
    measurements, so the ring is as uncertain as its points)."""
    sel = dict(plate=plate, wavelength_nm=float(wavelength_nm), incidence_deg=0.0)
    f = np.asarray(ds["BTDF"].sel(sel).values, float)
    acc = float(ds.attrs.get("declared_rel_accuracy", 0.07))
    rel = np.full_like(f, acc)
    if "BTDF_rel_uncertainty" in ds.data_vars:
        r = np.asarray(ds["BTDF_rel_uncertainty"].sel(sel).values, float)
        rel = np.where(np.isfinite(r), r, acc)
    mask = np.isfinite(f) & gon.mask("BTDF", 0.0)
    omega = gon.projected_solid_angle()
    w = np.where(mask, omega, 0.0)
    rings = np.flatnonzero(w.sum(axis=1) > 0)
    nt, nphi = w.shape
    A = np.zeros((rings.size, nt * nphi))
    it, _ = gon.delta_bin(0.0)
    delta = np.zeros(rings.size)
    for j, t in enumerate(rings):
        A[j, t * nphi:(t + 1) * nphi] = w[t] / w[t].sum()
        if t == it:
            delta[j] = 1 / omega[it].sum()
    return A, delta, A @ np.where(mask, f, 0.0).ravel(), A @ np.where(mask, rel, 0.0).ravel()


def shape_unusable(ds, plate, wavelength_nm: float) -> str | None:
    """Why `plate`'s normal-incidence BTDF at that wavelength cannot serve as a
    `Shape` (None if it can)."""
    if str(plate) not in [str(p) for p in ds["plate"].values]:
        return "not a plate of the dataset"
    if not _has(ds, "BTDF") or 0.0 not in set(np.asarray(ds["incidence_deg"].values, float)):
        return "the dataset has no normal-incidence BTDF"
    _, _, f_E, _ = normal_btdf_rings(ds, plate, wavelength_nm, goniometer_for(ds))
    if f_E.size < 3 or not np.all(np.isfinite(f_E) & (f_E > 0)):
        return f"its normal-incidence BTDF at {float(wavelength_nm):g} nm has fewer than 3 measured rings"
    return None


def build_scene(
    ds,
    wavelength_nm: float,
    *,
    gamma_fixed_hg: bool = False,
    angles=PAPER_ANGLES,
    weights: dict | None = None,
    plates=None,
    source: str = "auto",
    n: float | None = None,
    photons: int = 20_000,
    steps: int = 2000,
    seed: int = 0,
    precision: str = "float32",
    lanes: int | None = None,
    front: AbstractFace = Smooth(),
    back: AbstractFace = Smooth(),
    shape_plate: str | None = None,
    shape_weight: float = 1.0,
    devices: int = 1,
) -> Scene:
    """The Scene of one wavelength of dataset `ds` (plates x `angles` where the
    data have values; `weights` per angle, default the paper's w(45) = 1/2).
    `shape_plate`: that plate's normal-incidence BTDF shape joins the fit
    (`Shape`), each ring with weight `shape_weight`.  `devices`: the walks'
    photons shared out across that many JAX devices (`_devices.py`).  `lanes`:
    photons walked side by side (None: `Walk`'s default, `lanes_default`)."""
    from ._cache import make_room_for_programs
    from ._dataset import host_index

    make_room_for_programs()

    check_count("photons", photons)
    check_count("steps", steps)
    if source not in ("auto", "sphere", "goniometer"):
        raise ValueError(f"source = {source!r} must be 'auto', 'sphere' or 'goniometer'")
    weights = PAPER_WEIGHTS if weights is None else {float(k): float(v) for k, v in weights.items()}
    wl = float(wavelength_nm)
    if wl not in set(np.asarray(ds["wavelength_nm"].values, float)):
        raise ValueError(f"wavelength_nm = {wl:g} is not in the dataset")
    plates = list(ds["plate"].values) if plates is None else list(plates)
    if n is not None:
        check_range("n", n, 1)
    n = float(host_index(ds, wl)) if n is None else float(n)
    incs = [float(x) for x in ds["incidence_deg"].values]
    for a in angles:
        if float(a) not in incs:
            raise ValueError(f"angles: {float(a):g} degrees is not an incidence angle of the dataset ({incs})")
    gon = goniometer_for(ds) if _has(ds, "BRDF") or _has(ds, "BTDF") else None

    def sphere(p, a):
        if not (_has(ds, "R") and _has(ds, "T")):
            return math.nan, math.nan
        sel = dict(plate=p, wavelength_nm=wl, incidence_deg=a)
        return float(ds["R"].sel(sel)), float(ds["T"].sel(sel))

    rows = []
    for p in plates:
        h = float(ds["thickness_mm"].sel(plate=p))
        for a in angles:
            a = float(a)
            rows.append((p, h, a, weights.get(a, 1.0), sphere(p, a)))
    if source == "auto":
        source = "sphere" if all(np.isfinite(s).all() for *_, s in rows) else "goniometer"
    if source == "goniometer" and gon is None:
        raise ValueError("source = 'goniometer': the dataset has no BRDF/BTDF")
    acc = float(ds.attrs.get("declared_rel_accuracy", 0.07))

    def rel(name, p, a):
        var = f"{name}_rel_uncertainty"
        if source != "sphere" or var not in ds.data_vars:
            return acc
        u = float(ds[var].sel(plate=p, wavelength_nm=wl, incidence_deg=a))
        return u if np.isfinite(u) else acc

    labels, h_, nu_, RE, TE, w_, masks, dR, dT, uR, uT = [], [], [], [], [], [], [], [], [], [], []
    for p, h, a, w, (Rs, Ts) in rows:
        if source == "sphere":
            R_E, T_E, mR, mT = Rs, Ts, None, None
        else:
            R_E, T_E, mR, mT = measured_integrals(ds, p, wl, a, gon)
        if not (np.isfinite(R_E) and np.isfinite(T_E)) or R_E <= 0 or T_E <= 0:
            continue  # no data for this configuration at this wavelength
        labels.append((str(p), a))
        uR.append(rel("R", p, a)), uT.append(rel("T", p, a))
        h_.append(h), nu_.append(math.cos(math.radians(a))), RE.append(R_E), TE.append(T_E), w_.append(w)
        if source == "goniometer":
            masks.append(np.stack([mR, mT]))
            dR.append(gon.delta_measured("BRDF", a) and bool(mR[gon.delta_bin(a)]))
            dT.append(gon.delta_measured("BTDF", a) and bool(mT[gon.delta_bin(a)]))
        else:
            dR.append(False), dT.append(False)
    if not labels:
        raise ValueError(f"wavelength {wl:g} nm: no plate and angle has both R and T data")
    grid = gon.grid() if source == "goniometer" else None
    lanes = lanes_default() if lanes is None else int(lanes)
    config = Walk(
        n_photons=int(photons), n_steps=int(steps), lanes=lanes, grid=grid,
        track_azimuth=grid is not None and any(a > 0 for _, a in labels),
        precision=precision, front=front, back=back, devices=devices,
    )
    f64 = lambda x: jnp.asarray(np.asarray(x, float))
    shape = None
    if shape_plate is not None:
        check_range("shape_weight", shape_weight, 0, low_open=True)
        why = shape_unusable(ds, shape_plate, wl)
        if why:
            raise ValueError(f"shape_plate = {shape_plate!r}: {why}")
        A, delta, f_E, rel_rings = normal_btdf_rings(ds, shape_plate, wl, gon)
        shape = Shape(
            config=Walk(n_photons=SHAPE_PHOTONS * int(photons), n_steps=int(steps), lanes=lanes, grid=gon.grid(), track_azimuth=False,
                        precision=precision, front=front, back=back, devices=devices),
            thickness=f64(float(ds["thickness_mm"].sel(plate=shape_plate))), ring_weights=f64(A), delta=f64(delta),
            f_E=f64(f_E), rel=f64(rel_rings), weight=float(shape_weight), plate=str(shape_plate),
        )
    return Scene(
        config=config, thickness=f64(h_), n=f64(n), nu_in=f64(nu_), key=jax.random.key(seed),
        R_E=f64(RE), T_E=f64(TE), weight=f64(w_), rel_uncertainty=f64(uR + uT),
        measured=None if source == "sphere" else jnp.asarray(np.stack(masks)),
        delta_R=jnp.asarray(dR), delta_T=jnp.asarray(dT), phase_hg=bool(gamma_fixed_hg), labels=tuple(labels),
        shape=shape,
    )
