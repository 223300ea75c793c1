"""The paper's spectral procedure: Gamma at the central wavelength, then a sweep.

Protocol: `fit_dataset(ds, ...)` -> an `xarray.Dataset` of results (one entry
per wavelength), written to `out` after every wavelength and resumed from it.

1. Gamma (`search_gamma`), unless fixed: at the wavelength nearest `start_nm`
   (560 nm), inner fits of (mu, kappa, g) on a grid of Gamma values (each
   warm-started from the previous one with g moved to keep the mean cosine),
   then for each the normal-incidence BTDF of the thinnest plate against the
   measured one: chi^2 over its theta rings, with the per-distribution
   scale factor of the paper profiled out (so only the shape counts) and
   sigma^2 = (accuracy x model)^2 + (model's MC standard error)^2.  The
   parabola through the lowest chi^2 and its two neighbours, two more inner
   fits a quarter grid step either side of its vertex, and the parabola again
   give the minimum and the interval
   where chi^2 rises by 1 (68 percent for one parameter; by chi2_min/dof where
   that exceeds 1, the errors scaled to the misfit).  The profile has MC noise
   of its own: each grid value's chi^2 is re-evaluated at its fit on
   `PROFILE_REPEATS` other streams, their pooled scatter is the noise of one
   value, and the parabola is redrawn with that noise; Gamma counts as
   determined only if nearly all redraws still curve upwards with the vertex
   inside the grid, and the interval widens by the vertices' spread.  Where
   chi^2 still falls at an end of the grid (beyond its noise), the grid grows
   a step that way first (`EXTEND_STEPS`, within `GAMMA_LIMITS`, and only
   where some GHG function has the fitted mean cosine).  If the
   parabola does not open upwards, or the noise could flatten it, or the
   interval reaches the ends of the grid, the data do not pin Gamma: the
   result says so (`gamma_determined = False`, the interval is the part of the
   grid that chi^2 does not exclude beyond its noise)
   and only the mean cosine is meaningful.
   With `joint_shape` (by default in the search, and in the sweep's fits
   when that plate is optically thin, `JOINT_MAX_TAU`) that plate's BTDF shape
   also joins the inner fits, where it was measured (`_objective.Shape`),
   and the chi^2 on the Gamma grid is that of the joint residuals (integrals
   and rings, `_objective.joint_terms`) at each inner optimum: the profile of
   the objective the inner fits minimise.  Why: the integrals alone leave a
   valley in (mu, g) along which the fits wander, and on a thin plate that
   moves the BTDF shape more than Gamma does (measured: Gamma 2.77 for 2.4);
   and a criterion other than the minimised objective, evaluated where a fit
   stopped, changes to first order with where in the flat valley it stopped,
   while the minimum of the objective changes only to second order.
2. Sweep: the central wavelength first (several starts, the first from the
   Gamma search's fit nearest the chosen Gamma, moved to keep its mean cosine;
   distinct minima are recorded), then outwards in both directions, each wavelength warm-started
   from its finished neighbour and anchored there (`fit_wavelength(anchored=True)`): g is held
   while mu follows the transport path (kappa profiled), and g moves along the mu-g valley only
   where this wavelength's data say so significantly, as the paper finds g changing by under 5
   percent over the spectrum; without it the fits took each wavelength's noise along the valley
   the data of thick plates leave open.  Where the warm-started fit is much worse than
   the neighbour's (Phi more than `SUSPICIOUS` times larger) a second start from
   the default point is tried; when the two land apart, the one closer to the
   neighbour (continuity, as in the paper) is kept unless its Phi is clearly
   worse.  The choice is recorded in `choice`.
3. Resumption: the result file carries a hash of the data and settings; a rerun
   with the same ones skips the finished wavelengths (their stored values also
   seed the warm starts, so the resumed run ends where an uninterrupted one
   would).  The file is replaced atomically after each wavelength and after
   each inner fit of a Gamma search (its finished grid values, `SEARCH_POINTS`,
   taken as they are on resumption), so an interruption loses at most one
   inner fit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import threading
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._devices import run_on_devices
from ._estimate import forward
from ._files import replace_atomically
from ._fit import DEFAULT_START, G_MAX, FitSettings, PointFit, fit_chi2, fit_wavelength
from ._interface import AbstractFace, Smooth
from ._objective import PAPER_ANGLES, build_scene, goniometer_for, normal_btdf_rings, shape_unusable
from ._phase import ghg_g_for_mean_cosine
from ._synth import face_spec
from ._version import __version__

GAMMA_GRID = (1.5, 2.0, 2.5, 3.0, 3.5)
SUSPICIOUS = 3.0
# joint_shape="auto": the thinnest plate's BTDF shape joins the Gamma search
# always (measured on the paper's plates: with the paper's BTDF chi^2 at
# integrals-only fits the search reported Gamma 1.99 in [1.87, 2.10] for 2.4,
# the jitter of where the inner fits stopped taken for information), and the
# other fits when that plate's h/mu is at most this.  Measured (noise-free round trips, paper plates plus
# one of h/mu 2): with it Gamma 2.39 for 2.4 and mu +1.2 percent, without
# 2.77 and -15 percent; on the paper's plates alone (h/mu 8 and more) the
# shape carries little (BTDF shape change below 1.3 percent over Gamma
# 1.5-3.5 at h/mu 13) and its rings' MC noise moved a fit further along the
# valley (mu -53 against -38 percent), at 30 percent more cost per evaluation
JOINT_MAX_TAU = 6.0
# the profile's noise: chi^2 at each grid value's fit re-evaluated on this many
# streams of their own (fold_in(key, PROFILE_STREAM + r); the paper's criterion:
# seed + PROFILE_STREAM + r).  Measured on the bundled PMMA (quick preset, rough
# faces): one chi^2 value scatters by ~20 between streams (the narrow ring at
# the normal carries most of it), the grid's chi^2 differences were 5-30, and
# the repeats cost ~5 percent of the search (one evaluation each, against
# 26-62 for an inner fit)
PROFILE_REPEATS = 3
PROFILE_STREAM = 2**29
# where chi^2 still falls at an end of the grid, by more than the profile's
# noise explains, the minimum lies beyond it (a truth of 1.5 on the default
# grid): the grid grows by one step that way, at most EXTEND_STEPS times and
# within GAMMA_LIMITS; otherwise the interval would always reach the end and
# say "not determined"
EXTEND_STEPS = 2
GAMMA_LIMITS = (0.5, 5.0)
# two fits are the same minimum when their parameters agree this well (relative)
SAME_MINIMUM = 0.02


@dataclasses.dataclass(frozen=True)
class GammaSearch:
    gamma: float
    interval: tuple[float, float]
    determined: bool
    grid: tuple[float, ...]
    chi2: tuple[float, ...]
    points: int  # residuals in chi^2 (BTDF rings; with joint_shape also the integrals)
    note: str
    noise: float = 0.0  # MC standard deviation of one chi^2 value (pooled over `repeats`)
    repeats: tuple = ()  # per grid value: chi^2 at its fit on PROFILE_REPEATS other streams


def thinnest_plate(ds, plates=None) -> str:
    """The thinnest of `plates` (default: all of the dataset's)."""
    plates = [str(p) for p in (ds["plate"].values if plates is None else plates)]
    return min(plates, key=lambda p: float(ds["thickness_mm"].sel(plate=p)))


def shape_plate_for(ds, wl: float, mu: float, joint_shape: bool | str = "auto", plates=None) -> str | None:
    """The plate whose normal-incidence BTDF shape joins a fit or posterior
    at wavelength `wl`, or None: the thinnest, if its BTDF was measured there
    and `joint_shape` is True, or "auto" and its h/mu at `mu` is at most
    `JOINT_MAX_TAU`."""
    if joint_shape not in (True, False, "auto"):
        raise ValueError(f"joint_shape = {joint_shape!r} must be True, False or 'auto'")
    thin = thinnest_plate(ds, plates)
    use = joint_shape is True or (joint_shape == "auto" and float(ds["thickness_mm"].sel(plate=thin)) / mu <= JOINT_MAX_TAU)
    return thin if use and shape_unusable(ds, thin, wl) is None else None


def btdf_chi2(ds, plate, wl, fit: PointFit, n, settings: FitSettings, front, back) -> tuple[float, int]:
    """chi^2 of the normal-incidence BTDF shape of `plate` at the fitted
    parameters, ring by ring (`normal_btdf_rings`), with 4x the fit's photons."""
    gon = goniometer_for(ds)
    A, delta, fE, r = normal_btdf_rings(ds, plate, wl, gon)
    e = forward(
        float(ds["thickness_mm"].sel(plate=plate)), n, fit.mu, fit.kappa, fit.g, fit.gamma, 0.0,
        photons=settings.photons * 4, steps=settings.steps, seed=settings.seed, precision=settings.precision,
        grid=gon.grid(), front=front, back=back,
    )
    fT = A @ np.asarray(e.btdf, float).ravel() + delta * float(e.T_direct)
    s_mc = np.sqrt(A @ np.asarray(e.btdf_stderr, float).ravel() ** 2)  # the model's ring error
    # the scale factor that best matches the shapes (weights 1/(rel f_T)^2)
    w = 1 / np.maximum(r * fT, 1e-300) ** 2
    s = float(np.sum(w * fT * fE) / np.sum(w * fT * fT))
    sigma2 = (r * s * fT) ** 2 + (s * s_mc) ** 2
    return float(np.sum((s * fT - fE) ** 2 / sigma2)), int(fE.size)


def _parabolas(x, c):
    """Vertex and curvature of the parabola through the lowest point of each row
    of `c` (values at sorted `x`) and its two neighbours (chi^2 is not a parabola
    over the whole range: it climbs steeply towards small Gamma)."""
    i = np.clip(np.argmin(c, axis=-1), 1, x.size - 2)
    x0, x1, x2 = x[i - 1], x[i], x[i + 1]
    c0, c1, c2 = (np.take_along_axis(c, (i + d)[..., None], -1)[..., 0] for d in (-1, 0, 1))
    d0, d2 = (c0 - c1) / (x0 - x1), (c2 - c1) / (x2 - x1)  # slopes from the lowest point
    a = (d2 - d0) / (x2 - x0)
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = x1 - (d0 * (x2 - x1) + d2 * (x1 - x0)) / (x2 - x0) / (2 * a)
    return vertex, a


# draws of the profile's noise that decide whether Gamma is determined
NOISE_DRAWS = 4000
# Gamma is determined only if this share of the noisy profiles still curves
# upwards with its vertex inside the grid
NOISE_CONFIDENCE = 0.95


def _interval_from_parabola(grid, chi2, dof: int | None = None, noise: float = 0.0):
    """(Gamma, interval, determined, note) from chi^2 on a Gamma grid: the
    parabola through the lowest point and its two neighbours, the interval where
    it rises by 1, or by chi2_min / dof when the fit is worse than its errors
    say (the Birge ratio: the errors are scaled to match).

    `noise`: the standard deviation of each chi^2 value from the model's MC
    noise (`search_gamma` measures it).  The parabola is redrawn with that noise
    added (`NOISE_DRAWS` draws, a fixed stream): Gamma is determined only if
    `NOISE_CONFIDENCE` of them still curve upwards with the vertex inside the
    grid, and the interval widens by the vertices' spread (in quadrature).

    Where Gamma is not determined the interval is the part of the grid the
    data do not exclude (`_allowed`), the whole grid at worst."""
    order = np.argsort(np.asarray(grid, float))
    g, c = np.asarray(grid, float)[order], np.asarray(chi2, float)[order]
    lo_end, hi_end = float(g[0]), float(g[-1])
    lowest = float(g[np.argmin(c)])
    rise, note = 1.0, "chi^2 parabola, interval where it rises by 1"
    if dof and float(np.min(c)) > dof:
        rise = float(np.min(c)) / dof
        note = f"chi^2 parabola; chi2_min/dof = {rise:.2f} > 1, interval where it rises by that much"
    allowed = _allowed(g, c, rise, noise)

    def undetermined(gamma, why):
        if allowed != (lo_end, hi_end):
            why += f"; chi^2 excludes Gamma outside {allowed[0]:.3g}-{allowed[1]:.3g} (the interval)"
        return gamma, allowed, False, why

    if g.size < 3:
        return undetermined(lowest, "fewer than 3 Gamma values")
    best, a = (float(v[0]) for v in _parabolas(g, c[None]))
    if not a > 0:
        return undetermined(lowest, "chi^2 does not curve upwards in Gamma: the data do not pin Gamma, only the mean cosine is determined")
    half = math.sqrt(rise / a)
    if noise > 0:
        noisy = c + np.random.default_rng(0).normal(0.0, noise, (NOISE_DRAWS, c.size))
        v, a_n = _parabolas(g, noisy)
        held = (a_n > 0) & (v > lo_end) & (v < hi_end)
        if held.mean() < NOISE_CONFIDENCE:
            return undetermined(min(max(best, lo_end), hi_end), (
                f"the chi^2 profile's MC noise ({noise:.3g} per value) could flatten it or move its minimum out of "
                f"the grid ({100 * (1 - held.mean()):.0f} percent of noisy redraws): the data do not pin Gamma at "
                "this accuracy, only the mean cosine is determined"
            ))
        spread = 0.5 * float(np.subtract(*np.percentile(v[held], [84, 16])))
        half = math.hypot(half, spread)
        note += f", widened by the vertex's spread under the profile's MC noise ({noise:.3g} per value)"
    lo, hi = best - half, best + half
    if lo <= lo_end or hi >= hi_end or not (lo_end <= best <= hi_end):
        return undetermined(min(max(best, lo_end), hi_end),
                            "the data do not pin Gamma within the searched range: only the mean cosine is determined")
    return best, (lo, hi), True, note


def _allowed(g, c, rise: float, noise: float) -> tuple[float, float]:
    """The range of the sorted grid `g` that chi^2 `c` does not exclude: from
    the grid value below the lowest one within `rise` plus 2 sigma of a
    difference of two noisy values of the minimum, to the one above the
    highest such (the bounds are excluded values, so Gamma between them and
    their neighbours stays allowed), or the grid's ends."""
    inside = np.flatnonzero(c <= np.min(c) + rise + 2 * math.sqrt(2) * noise)
    return float(g[max(inside[0] - 1, 0)]), float(g[min(inside[-1] + 1, g.size - 1)])


def _beyond_end(grid, chi2, noise: float, limits=GAMMA_LIMITS) -> float | None:
    """One grid step past the end where chi^2 is lowest, if it falls towards
    that end by more than 2 sigma of a difference of two noisy values and the
    step stays within `limits`; otherwise None."""
    order = np.argsort(np.asarray(grid, float))
    g, c = np.asarray(grid, float)[order], np.asarray(chi2, float)[order]
    i = int(np.argmin(c))
    if g.size < 2 or 0 < i < g.size - 1:
        return None
    if i == 0:
        new, drop = g[0] - (g[1] - g[0]), c[1] - c[0]
    else:
        new, drop = g[-1] + (g[-1] - g[-2]), c[-2] - c[-1]
    if drop <= 2 * math.sqrt(2) * noise or not limits[0] <= new <= limits[1]:
        return None
    return float(new)


# a start where the mean cosine to keep is out of the GHG function's reach at
# that Gamma (below Gamma 1 its supremum is Gamma / (2 - Gamma), 1/3 at 0.5):
# near the top of the reachable range
G_OUT_OF_REACH = 0.98


def _g_keeping(mean_cosine, gamma) -> float | None:
    """The g with this mean cosine at Gamma; None where none has it."""
    g = float(ghg_g_for_mean_cosine(jnp.asarray(float(mean_cosine)), jnp.asarray(float(gamma))))
    return g if math.isfinite(g) and abs(g) < G_MAX else None


def _profile_value(scene, fit, photons, ds, plate, wl, n, settings, front, back) -> tuple[float, list[float], int]:
    """The chi^2 of the Gamma profile at `fit`, the same on `PROFILE_REPEATS`
    streams of their own (other keys, the same parameters: their scatter is the
    MC noise of one profile value), and the number of residuals."""
    if scene.shape is None:  # the paper's criterion
        c, points = btdf_chi2(ds, plate, wl, fit, n, settings, front, back)
        return c, [btdf_chi2(ds, plate, wl, fit, n, dataclasses.replace(settings, seed=settings.seed + PROFILE_STREAM + r),
                             front, back)[0] for r in range(PROFILE_REPEATS)], points
    # the profile of the joint objective (see the module docstring)
    (c, *reps), points = fit_chi2(scene, fit, photons, streams=(None, *(PROFILE_STREAM + r for r in range(PROFILE_REPEATS))))
    return c, reps, points


def _pooled_sd(samples) -> float:
    """The standard deviation pooled over groups of repeated values."""
    ss = sum(float(np.sum((np.asarray(x) - np.mean(x)) ** 2)) for x in samples)
    return math.sqrt(ss / sum(len(x) - 1 for x in samples))


def search_gamma(ds, wl, scene_for, start, settings: FitSettings, n, front, back, grid=GAMMA_GRID, progress=None, warm=False,
                 done=None, on_point=None):
    """Gamma at wavelength `wl` (see the module docstring); returns (GammaSearch,
    fits).  `warm`: `start` is a neighbour's optimum (every later Gamma is
    warm-started from the previous one anyway).  `done`: grid values an
    interrupted run finished, {Gamma: (fit, chi2, repeats, points)}, taken as
    they are (the later values start from them as they did);
    `on_point(gamma, fit, chi2, repeats, points)` after each new one."""
    thinnest = thinnest_plate(ds)
    fits, chi2, repeats, points = [], [], [], 0
    done = done or {}

    def fit_at(gamma, cur, warm_start):
        nonlocal points
        if gamma in done:
            fit, c, reps, points = done[gamma]
        else:
            scene = scene_for(gamma)
            fit = fit_wavelength(scene, gamma, cur, settings, warm=warm_start)
            c, reps, points = _profile_value(scene, fit, settings.photons, ds, thinnest, wl, n, settings, front, back)
            if on_point:
                on_point(gamma, fit, c, reps, points)
        fits.append(fit)
        chi2.append(c)
        repeats.append(reps)
        if progress:
            again = " (fitted before the interruption)" if gamma in done else ""
            progress(f"Gamma {gamma:.3g}: chi2 {c:.1f} (on other streams {', '.join(f'{x:.1f}' for x in reps)}){again}")

    def keeping_mean_cosine(fit, gamma):  # the direction R and T barely feel
        g = _g_keeping(fit.mean_cosine, gamma)
        return dict(mu=fit.mu, kappa=fit.kappa, g=G_OUT_OF_REACH if g is None else g)

    for gamma in grid:
        fit_at(gamma, keeping_mean_cosine(fits[-1], gamma) if fits else dict(start), warm or bool(fits))
    grid, extended, out_of_reach = tuple(grid), [], ""
    for _ in range(EXTEND_STEPS):
        new = _beyond_end(grid, chi2, _pooled_sd(repeats))
        if new is None:
            break
        edge = fits[int(np.argmin([abs(x - new) for x in grid]))]
        if _g_keeping(edge.mean_cosine, new) is None:  # no fit there could keep the integrals' mean cosine
            out_of_reach = (f"; chi^2 still fell towards {new:.3g}, but no GHG function there has the mean cosine "
                            f"{edge.mean_cosine:.3f} (below Gamma 1 it is at most Gamma / (2 - Gamma))")
            break
        if progress:
            progress(f"chi2 still falls at the end of the Gamma grid: one step further, to {new:.3g}")
        fit_at(new, keeping_mean_cosine(edge, new), True)
        grid, extended = (*grid, new), [*extended, new]
    best, interval, determined, note = _interval_from_parabola(grid, chi2, points, noise := _pooled_sd(repeats))
    if determined:
        # two more inner fits, a quarter of the grid step either side of the
        # vertex: the parabola then runs through nearer points, so the coarse
        # grid's shape error (chi^2 is not symmetric about its minimum) shrinks
        h = 0.25 * float(np.min(np.diff(np.sort(np.asarray(grid, float)))))
        near = fits[int(np.argmin([abs(x - best) for x in grid]))]
        for x in (best - h, best + h):
            fit_at(x, keeping_mean_cosine(near, x), True)
        grid = (*grid, best - h, best + h)
        best, interval, determined, note = _interval_from_parabola(grid, chi2, points, noise := _pooled_sd(repeats))
    if extended:
        note += f"; the grid was extended to {', '.join(f'{x:.3g}' for x in extended)} (chi^2 still fell at its end)"
    note += out_of_reach
    return GammaSearch(best, interval, determined, tuple(grid), tuple(chi2), points, note, noise,
                       tuple(map(tuple, repeats))), fits


def _order(wavelengths: np.ndarray, start_nm: float) -> list[tuple[int, int | None]]:
    """(index, neighbour index it warm-starts from): the centre, then outwards."""
    c = int(np.argmin(np.abs(wavelengths - start_nm)))
    up = [(i, i - 1) for i in range(c + 1, wavelengths.size)]
    down = [(i, i + 1) for i in range(c - 1, -1, -1)]
    return [(c, None)] + up + down


def _distance(a: PointFit, b: PointFit) -> float:
    return max(abs(math.log(a.mu / b.mu)), abs(math.log(max(a.kappa, 1e-12) / max(b.kappa, 1e-12))) / 10, abs(a.g - b.g))


def _choose(fits: list[PointFit], neighbour: PointFit | None) -> tuple[PointFit, str]:
    best = min(fits, key=lambda f: f.phi)
    distinct = [f for f in fits if _distance(f, best) > SAME_MINIMUM]
    if not distinct:
        return best, "single minimum" if len(fits) > 1 else "warm start"
    if neighbour is None:
        return best, f"{len(distinct) + 1} distinct minima from {len(fits)} starts; lowest Phi kept"
    near = min(fits, key=lambda f: _distance(f, neighbour))
    if near.phi <= 2 * best.phi + 1e-12:
        return near, f"distinct minima; the one continuous with the neighbour kept (Phi {near.phi:.3g} vs {best.phi:.3g})"
    return best, f"distinct minima; lowest Phi kept (the continuous one had Phi {near.phi:.3g})"


RESULT_VARS = ("mu", "kappa", "g", "gamma", "mean_cosine", "phi", "evaluations", "wall_s")
# result-file attribute: the finished grid values of a Gamma search still
# running, so an interruption loses at most the inner fit in progress
SEARCH_POINTS = "gamma_search_points"
# linearized standard deviations (`_fit.linearized_uncertainty`), stored as sigma_<key>
SIGMA_KEYS = ("mu", "kappa", "g", "mean_cosine", "mu_mc", "kappa_mc", "g_mc", "mean_cosine_mc")


def _settings_hash(ds, settings: dict) -> str:
    h = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    for name in sorted(ds.data_vars):
        h.update(name.encode())
        h.update(np.ascontiguousarray(np.asarray(ds[name].values, dtype=float)).tobytes())
    return h.hexdigest()


def _result_dataset(wl, labels, done: dict, settings: dict, digest: str, gamma_search, extra=None):
    import xarray as xr

    W, C = wl.size, len(labels)
    nan = lambda *shape: np.full(shape, np.nan)
    v = {k: nan(W) for k in RESULT_VARS}
    v.update({f"sigma_{k}": nan(W) for k in SIGMA_KEYS})
    per = {k: nan(W, C) for k in ("R_E", "T_E", "R_T", "T_T", "R_stderr", "T_stderr")}
    status, choice = np.full(W, "", dtype=object), np.full(W, "", dtype=object)
    gi = nan(W, 2)
    for i, entry in done.items():
        fit, meta = entry
        for k in RESULT_VARS:
            v[k][i] = getattr(fit, k)
        for k in SIGMA_KEYS:
            v[f"sigma_{k}"][i] = fit.uncertainty.get(k, np.nan)
        for k in ("R_T", "T_T", "R_stderr", "T_stderr"):
            per[k][i, : len(getattr(fit, k))] = getattr(fit, k)
        per["R_E"][i, : len(meta["R_E"])] = meta["R_E"]
        per["T_E"][i, : len(meta["T_E"])] = meta["T_E"]
        status[i], choice[i] = fit.status, meta["choice"]
        gi[i] = meta.get("gamma_interval", (np.nan, np.nan))
    data = {k: ("wavelength_nm", x) for k, x in v.items()}
    data.update({k: (("wavelength_nm", "config"), x) for k, x in per.items()})
    data["status"] = ("wavelength_nm", status.astype(str))
    data["choice"] = ("wavelength_nm", choice.astype(str))
    data["done"] = ("wavelength_nm", np.isin(np.arange(W), list(done)))
    data["gamma_interval"] = (("wavelength_nm", "bound"), gi)
    attrs = dict(
        vsjax_version=__version__, settings=json.dumps(settings, sort_keys=True), settings_hash=digest,
        seed=int(settings["fit"]["seed"]), **(extra or {}),
    )
    if gamma_search is not None:
        attrs["gamma_search"] = json.dumps(dataclasses.asdict(gamma_search))
    coords = dict(wavelength_nm=wl, config=[f"{p}@{a:g}" for p, a in labels], bound=["low", "high"])
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _write_atomic(res, out):
    replace_atomically(out, lambda tmp: res.to_netcdf(tmp, engine="h5netcdf"))


def _point_fit(d: dict) -> PointFit:
    """A PointFit from its `to_dict` (JSON floats round-trip exactly)."""
    arrays = {k: np.asarray(d[k], float) for k in ("R_T", "T_T", "R_stderr", "T_stderr", "residuals")}
    return PointFit(**{**d, **arrays})


def _load_done(out, digest):
    """Finished wavelengths of an earlier run with the same data and settings,
    its Gamma search, and the grid values of searches it left unfinished
    ({nm: [{gamma, fit (`PointFit.to_dict`), chi2, repeats, points}]})."""
    import xarray as xr

    if out is None or not os.path.exists(out):
        return {}, None, {}
    with xr.open_dataset(out, engine="h5netcdf") as old:
        old = old.load()
    if old.attrs.get("settings_hash") != digest:
        raise ValueError(
            f"out = {out}: holds a run with other data or settings; remove it or choose another --out"
        )
    done = {}
    for i in np.flatnonzero(np.asarray(old["done"].values)):
        sel = lambda k: np.asarray(old[k].values[i], float)
        fit = PointFit(
            **{k: float(old[k].values[i]) for k in RESULT_VARS if k not in ("evaluations",)},
            evaluations=int(old["evaluations"].values[i]), status=str(old["status"].values[i]),
            R_T=sel("R_T"), T_T=sel("T_T"), R_stderr=sel("R_stderr"), T_stderr=sel("T_stderr"),
            residuals=np.array([]), stages=[],
            uncertainty={k: float(old[f"sigma_{k}"].values[i]) for k in SIGMA_KEYS},
        )
        meta = dict(R_E=sel("R_E"), T_E=sel("T_E"), choice=str(old["choice"].values[i]),
                    gamma_interval=tuple(np.asarray(old["gamma_interval"].values[i], float)))
        done[int(i)] = (fit, meta)
    gs = old.attrs.get("gamma_search")
    gamma_search = None
    if gs:
        d = json.loads(gs)
        gamma_search = GammaSearch(**{**d, "interval": tuple(d["interval"]), "grid": tuple(d["grid"]), "chi2": tuple(d["chi2"]),
                                      "repeats": tuple(map(tuple, d.get("repeats", ())))})
    search_points = {float(w): p for w, p in json.loads(old.attrs.get(SEARCH_POINTS, "{}")).items()}
    return done, gamma_search, search_points


def fit_dataset(
    ds,
    *,
    gamma: float | None = None,
    gamma_grid=GAMMA_GRID,
    per_wavelength_gamma: bool = False,
    settings: FitSettings = FitSettings(),
    start_nm: float = 560.0,
    wavelengths=None,
    angles=PAPER_ANGLES,
    weights: dict | None = None,
    plates=None,
    source: str = "auto",
    n: float | None = None,
    front: AbstractFace = Smooth(),
    back: AbstractFace = Smooth(),
    start: dict | None = None,
    central_starts: int = 3,
    joint_shape: bool | str = "auto",
    out: str | None = None,
    attrs: dict | None = None,
    progress: Callable[[str], None] | None = None,
    on_wavelength: Callable[[int, float], None] | None = None,
    parallel: int = 1,
):
    """Fit every wavelength of `ds` (see the module docstring).

    **Arguments:** `gamma` fixes Gamma (None: searched on `gamma_grid` at the
    wavelength nearest `start_nm`, or at every wavelength with
    `per_wavelength_gamma`); `settings` (`FitSettings`); `wavelengths` a subset
    (nm); `angles`, `weights`, `plates`, `source` as in `build_scene`; `n`
    overrides the dataset's host index; the faces; `start` {mu, kappa, g};
    `central_starts` how many starts at the first wavelength (to find distinct
    minima); `joint_shape`: True, every fit includes the thinnest plate's
    normal-incidence BTDF shape where it was measured (`_objective.Shape`);
    "auto" (default): the Gamma search's fits do, the others only if that
    plate's h/mu at the start's mu is at most `JOINT_MAX_TAU`; False: none
    (the paper's BTDF chi^2 in the search); `out` the result file (netCDF; resumed if it
    exists); `attrs` extra attributes of the result (not part of its settings,
    e.g. the data file's path); `progress(msg)` and
    `on_wavelength(k, nm)` callbacks (after the k-th finished wavelength);
    `parallel=2`: after the central wavelength, the two sides of the sweep
    (each warm-started only from its own neighbours) at once, each on a JAX
    device of its own; the results are those of `parallel=1`.

    **Returns:** the result as an `xarray.Dataset`.
    """
    from ._dataset import host_index

    wl_all = np.asarray(ds["wavelength_nm"].values, float)
    if wavelengths is None:
        wl = wl_all
    else:
        wl = np.asarray(sorted(float(w) for w in np.atleast_1d(wavelengths)))
        missing = [w for w in wl if w not in set(wl_all)]
        if missing:
            raise ValueError(f"wavelengths: {missing} nm not in the dataset ({wl_all.min():g}-{wl_all.max():g} nm)")
    if gamma is not None and not (gamma > 0):
        raise ValueError(f"gamma = {gamma!r} must be > 0")
    if joint_shape not in (True, False, "auto"):
        raise ValueError(f"joint_shape = {joint_shape!r} must be True, False or 'auto'")
    if parallel not in (1, 2) or parallel > len(jax.devices()):
        raise ValueError(f"parallel = {parallel!r} must be 1 or 2 (the two sides of the sweep), at most the "
                         f"{len(jax.devices())} JAX devices here")
    if parallel > 1 and settings.devices != 1:
        raise ValueError(f"parallel = {parallel}: each side of the sweep takes one device; devices = {settings.devices} must be 1")
    base = {**DEFAULT_START, **(start or {})}
    thin = thinnest_plate(ds)
    joint = joint_shape is True or (
        joint_shape == "auto" and float(ds["thickness_mm"].sel(plate=thin)) / base["mu"] <= JOINT_MAX_TAU
    )
    record = dict(
        fit=dataclasses.asdict(settings), gamma=gamma, gamma_grid=list(gamma_grid),
        per_wavelength_gamma=per_wavelength_gamma, start_nm=start_nm, central_starts=central_starts, joint_shape=joint_shape,
        shape_plate=thin if joint else None, angles=[float(a) for a in angles],
        weights=weights, plates=None if plates is None else [str(p) for p in plates], source=source, n=n,
        front=face_spec(front), back=face_spec(back), start=start, wavelengths=wl.tolist(), vsjax_version=__version__,
    )
    digest = _settings_hash(ds, record)
    labels_ref = None
    done, gamma_search, search_points = _load_done(out, digest)
    if progress and done:
        progress(f"resuming: {len(done)} of {wl.size} wavelengths already fitted")
    finished = len(done)

    def save():  # the result file, with the grid values of searches not finished
        if out is not None:
            extra = dict(attrs or {})
            if search_points:
                extra[SEARCH_POINTS] = json.dumps({f"{w!r}": p for w, p in search_points.items()})
            _write_atomic(_result_dataset(wl, labels_ref, done, record, digest, gamma_search, extra), out)

    def scene_at(w, g_value, shape_plate=None, hg=None):
        return build_scene(
            ds, w, gamma_fixed_hg=(g_value == 1.5) if hg is None else hg, angles=angles, weights=weights, plates=plates, source=source, n=n,
            photons=settings.photons, steps=settings.steps, seed=settings.seed, precision=settings.precision,
            front=front, back=back, shape_plate=shape_plate, devices=settings.devices,
        )

    def shape_at(w, search=False):  # the thinnest plate's BTDF shape joins the fits where it was measured
        return shape_plate_for(ds, w, base["mu"], True if search and joint_shape == "auto" else joint_shape)

    lock = threading.Lock()

    def fit_one(i, j):
        """Wavelength i, warm-started from its finished neighbour j."""
        nonlocal labels_ref, finished, gamma_search
        w = float(wl[i])
        n_w = float(host_index(ds, w)) if n is None else float(n)
        if labels_ref is None:
            labels_ref = scene_at(w, 1.5 if gamma is None else gamma).labels
        if i in done:
            return
        t0 = time.perf_counter()
        neighbour = done[j][0] if j is not None and j in done else None
        meta = {}
        g_here = gamma
        searched = []
        if gamma is None and (per_wavelength_gamma or gamma_search is None):
            warm = base if neighbour is None else dict(mu=neighbour.mu, kappa=neighbour.kappa, g=neighbour.g)

            def keep_point(gm, fit, c, reps, k):
                with lock:
                    search_points.setdefault(w, []).append(dict(gamma=gm, fit=fit.to_dict(), chi2=c, repeats=list(reps), points=k))
                    save()

            saved = {p["gamma"]: (_point_fit(p["fit"]), p["chi2"], p["repeats"], p["points"]) for p in search_points.get(w, [])}

            gs, searched = search_gamma(
                # one program for every Gamma of the grid (the GHG sampler; its Gamma 1.5 is
                # HG): the HG sampler at 1.5 compiled programs of its own (measured on the
                # bundled PMMA's rough faces, quick preset: three fewer, about 40 s of
                # compiling saved; GHG costs 4 percent more per evaluation)
                ds, w, lambda gm: scene_at(w, gm, shape_at(w, search=True), hg=False), warm, settings, n_w, front, back, gamma_grid,
                progress,
                warm=neighbour is not None, done=saved, on_point=keep_point,
            )
            if not per_wavelength_gamma:
                gamma_search = gs
            g_here = gs.gamma
            meta["gamma_interval"] = gs.interval
        elif gamma is None:
            g_here = gamma_search.gamma
            meta["gamma_interval"] = gamma_search.interval
        scene = scene_at(w, g_here, shape_at(w))
        if neighbour is None:
            starts = [base, dict(base, mu=base["mu"] * 2, g=base["g"] - 0.15), dict(base, mu=base["mu"] / 2, g=min(base["g"] + 0.15, 0.95))]
            starts = starts[: max(central_starts, 1)]
        else:
            starts = [dict(mu=neighbour.mu, kappa=neighbour.kappa, g=neighbour.g)]
        warm = [neighbour is not None] * len(starts)
        if searched:  # the search's fit nearest the chosen Gamma, at its mean cosine, replaces the first cold start
            near = min(searched, key=lambda f: abs(f.gamma - g_here))
            g_near = _g_keeping(near.mean_cosine, g_here)
            starts[0], warm[0] = dict(mu=near.mu, kappa=near.kappa, g=G_OUT_OF_REACH if g_near is None else g_near), True
        # from the neighbour's optimum: anchored there (its g held unless these
        # data say otherwise); the simplex methods stay the paper's plain warm start
        anchored = neighbour is not None and not searched and settings.method == "gauss-newton"
        fits = [fit_wavelength(scene, g_here, s, settings, warm=w_, anchored=anchored) for s, w_ in zip(starts, warm)]
        if neighbour is not None and fits[0].phi > SUSPICIOUS * max(neighbour.phi, 1e-12):
            fits.append(fit_wavelength(scene, g_here, base, settings))
        fit, meta["choice"] = _choose(fits, neighbour)
        fit.wall_s = time.perf_counter() - t0
        fit.evaluations = sum(f.evaluations for f in fits)
        meta["R_E"], meta["T_E"] = np.asarray(scene.R_E, float), np.asarray(scene.T_E, float)
        with lock:
            done[i] = (fit, meta)
            finished += 1
            search_points.pop(w, None)  # its search is in the result now
            save()
        if progress:
            progress(f"{w:g} nm: mu {fit.mu:.4g} kappa {fit.kappa:.3g} g {fit.g:.4f} Phi {fit.phi:.2e} ({fit.wall_s:.1f} s)")
        if on_wavelength:
            with lock:
                on_wavelength(finished, w)

    order = _order(wl, start_nm)
    if parallel == 1:
        for i, j in order:
            fit_one(i, j)
    else:  # the centre, then the two sides at once, each on a device of its own
        fit_one(*order[0])
        c = order[0][0]
        sides = [[(i, j) for i, j in order[1:] if i > c], [(i, j) for i, j in order[1:] if i < c]]

        run_on_devices([lambda side=side: [fit_one(i, j) for i, j in side] for side in sides], 2)
    return _result_dataset(wl, labels_ref, done, record, digest, gamma_search, attrs)
