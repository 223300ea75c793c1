"""Posteriors of a whole dataset, wavelength by wavelength, into an output folder.

`sample_dataset(ds, starts, settings, out=...)` writes, per wavelength:

- `posterior_<nm>nm.nc`: the chain after burn-in as `arviz.InferenceData`
  (groups posterior, sample_stats, posterior_predictive: R_T, T_T of every
  configuration at 200 posterior draws, observed_data: R_E, T_E), with the
  summary, diagnostics, prior, settings, seed and version in its attributes:
  everything `vsjax report` needs, so a report never reruns a sampler;
- `chain_<nm>nm.npz`: the chain so far, one sample every `thin` steps, with
  the sampler's random state, for resuming;
- `emulator_<nm>nm.npz`: the emulator's walks so far, for resuming;

and after every wavelength `summary.json` (atomic).  A wavelength whose
posterior file exists with the same data and settings is not redone; one
made with other settings is refused (choose another folder).

`parallel=D` samples D wavelengths at once, each on a JAX device of its own
(threads; the walks, the emulator and the vectorised log-probability release
Python while they run): each wavelength's posterior is computed as it would be
alone (`tests/test_devices.py`), only the order in which they finish changes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time

import numpy as np

from ._devices import run_on_devices
from ._files import replace_atomically, write_text
from ._objective import PAPER_ANGLES, build_scene
from ._posterior import (
    CHAIN_FIELDS, NAMES, Likelihood, Prior, SampleSettings, box_edges_touched, build_emulator, compare_with_walks,
    emulator_box, multimodality, pushed_bounds, ring_scale, sample, validate_emulator,
)
from ._version import __version__

PREDICTIVE_DRAWS = 200
# the emulator's first box: l_tr and mu_a within these factors of the point
# fit's; where the posterior reaches an edge, the factor is squared, at most twice
BOX_WIDTHS = (2.0, 4.0)
MAX_WIDENINGS = 2
BOX_NAMES = ("transport mean free path", "mean cosine", "Gamma", "absorption coefficient")


def _flat_x(post) -> np.ndarray:
    p = post.idata.posterior
    return np.column_stack([np.log(p["mu"].values.ravel()), p["g"].values.ravel(), p["gamma"].values.ravel(),
                            np.log(p["kappa"].values.ravel())])


def _tag(wl: float) -> str:
    return f"{wl:g}nm"


def _digest_of(ds, record: dict) -> str:
    from ._sweep import _settings_hash

    return _settings_hash(ds, record)[:16]


def _write_json_atomic(doc, path):
    write_text(path, json.dumps(doc, indent=1))


def _save_idata(idata, path):
    replace_atomically(path, lambda tmp: idata.to_netcdf(tmp, engine="h5netcdf"))

def wavelength_entry(post, emu_report: dict, wl: float, wall_s: float) -> dict:
    """The JSON of one wavelength (design.md: per parameter median, q05, q95, r_hat, ess)."""
    entry = {"wavelength_nm": float(wl)}
    for k in NAMES:
        entry[k] = {a: post.summary[k][a] for a in ("median", "q025", "q05", "q16", "q84", "q95", "q975", "sd", "r_hat", "ess", "tau", "verdict")
                    if a in post.summary[k]}
    entry.update(status=post.status, converged=post.converged, steps=post.steps, discard=post.discard,
                 acceptance=post.acceptance, correlation=post.correlation, multimodality=post.multimodality,
                 emulator={k: emu_report[k] for k in ("rms", "max", "points", "at_posterior", "box_touched", "widths")},
                 prior={k: emu_report[k] for k in ("prior", "prior_moves", "prior_pushed")},
                 wall_s=wall_s)
    return entry


def sample_dataset(ds, starts: dict, settings: SampleSettings, *, out: str, gamma: float | None = None,
                   prior: dict | None = None, angles=PAPER_ANGLES, plates=None, source="auto", n=None, front=None, back=None,
                   face_specs=("smooth", "smooth"), check_modes: bool = True, redo_unconverged: bool = False,
                   joint_shape: bool | str = "auto", progress=None, on_stage=None, parallel: int = 1) -> dict:
    """Sample every wavelength of `starts` ({nm: {mu, kappa, g, gamma}}, from a
    point fit) into folder `out` (module docstring).  `gamma` fixes Gamma;
    `prior` overrides bounds of `Prior.around` ({name: (low, high)}); the
    default bounds of mu, kappa and g's low one move out where the chain
    piles against them (`sample_wavelength`), the ones given here stay.
    `redo_unconverged`: continue the chains of wavelengths that did not
    converge (with this call's budget: `max_steps`, `target_ess`).
    `joint_shape`: the thinnest plate's normal-incidence BTDF shape joins the
    likelihood where it was measured: True, False, or "auto" (default) where
    that plate's h/mu at the start is at most `_sweep.JOINT_MAX_TAU`, as in
    the fit (on thicker plates the shape barely feels Gamma, and its walks
    would cost more than they tell).
    `progress(msg)`; `on_stage(wl, stage, done, total)` for progress bars
    (not called with `parallel` > 1); `parallel`: wavelengths at once, one
    JAX device each (module docstring).
    **Returns:** the summary document (also in `out/summary.json`)."""
    import jax

    from ._interface import Smooth

    available = len(jax.devices())
    if not (isinstance(parallel, int) and 1 <= parallel <= available):
        raise ValueError(f"parallel = {parallel!r} must be an integer within [1, {available}] (the JAX devices here)")
    if parallel > 1 and settings.devices != 1:
        raise ValueError(f"parallel = {parallel}: each wavelength takes one device; devices = {settings.devices} must be 1")

    from ._sweep import shape_plate_for

    if joint_shape not in (True, False, "auto"):
        raise ValueError(f"joint_shape = {joint_shape!r} must be True, False or 'auto'")
    front = Smooth() if front is None else front
    back = Smooth() if back is None else back
    os.makedirs(out, exist_ok=True)
    record = dict(settings={k: getattr(settings, k) for k in CHAIN_FIELDS}, gamma=gamma, prior=prior, angles=[float(a) for a in angles],
                  plates=None if plates is None else [str(p) for p in plates], source=source, n=n,
                  front=face_specs[0], back=face_specs[1], starts={f"{k:g}": v for k, v in starts.items()}, joint_shape=joint_shape,
                  vsjax_version=__version__)
    digest = _digest_of(ds, record)
    summary_path = os.path.join(out, "summary.json")
    doc = dict(vsjax_version=__version__, seed=settings.seed, settings_hash=digest, settings=record, wavelengths=[])
    budget = dict(chunk=settings.chunk, max_steps=settings.max_steps, target_ess=settings.target_ess)
    if os.path.exists(summary_path):
        with open(summary_path) as f:
            old = json.load(f)
        if old.get("settings_hash") != digest:
            raise ValueError(f"out = {out}: holds posteriors made with other data or settings; remove them or choose another --out")
        doc = old
        if redo_unconverged:
            doc["wavelengths"] = [e for e in doc["wavelengths"] if e["converged"]]
    done = {e["wavelength_nm"] for e in doc["wavelengths"]}
    todo = []
    for wl in sorted(starts, key=lambda w: abs(w - 560.0)):
        if float(wl) in done:
            if progress:
                progress(f"{wl:g} nm: done earlier")
        else:
            todo.append(wl)
    lock = threading.Lock()  # one writer of summary.json at a time

    def one(wl):
        t0 = time.perf_counter()
        s = dict(starts[wl])
        if gamma is not None:
            s["gamma"] = gamma
        bounds = dataclasses.asdict(Prior.around(s["mu"], s["kappa"], s["g"], gamma))
        bounds.update(prior or {})
        if gamma is not None:
            bounds["gamma"] = (gamma, gamma)
        pr = Prior(**bounds)
        scene = build_scene(ds, wl, gamma_fixed_hg=gamma == 1.5, angles=angles, plates=plates, source=source, n=n,
                            photons=settings.photons, steps=settings.steps, seed=settings.seed, precision=settings.precision,
                            front=front, back=back, devices=settings.devices, shape_plate=shape_plate_for(ds, wl, s["mu"], joint_shape, plates))
        tag = _tag(wl)
        stage = (lambda st, i, k: on_stage(wl, st, i, k)) if on_stage and parallel == 1 else None
        say = (lambda m: progress(f"{wl:g} nm: {m}")) if progress else None
        movable = [k for k in ("mu", "kappa", "g") if k not in (prior or {})]
        post, emu, emu_report = sample_wavelength(scene, pr, s, settings, folder=out, tag=tag, check_modes=check_modes,
                                                  progress=say, on_stage=stage, movable=movable)
        _predictive(post, emu, scene, settings)
        wall = time.perf_counter() - t0
        entry = wavelength_entry(post, emu_report, wl, wall)
        entry["shape_plate"] = None if scene.shape is None else scene.shape.plate
        post.idata.posterior.attrs.update(
            vsjax_version=__version__, seed=settings.seed, settings_hash=digest, settings=json.dumps(record),
            summary=json.dumps(entry), emulator=json.dumps(emu_report), wavelength_nm=float(wl),
            labels=json.dumps([list(x) for x in scene.labels]))
        _save_idata(post.idata, os.path.join(out, f"posterior_{tag}.nc"))
        with lock:
            doc["wavelengths"].append(entry)
            doc["wavelengths"].sort(key=lambda e: e["wavelength_nm"])
            doc["budget"] = budget
            _write_json_atomic(doc, summary_path)
        if progress:
            m = entry["mean_cosine"]
            progress(f"{wl:g} nm: {post.status}; mean cosine {m['median']:.4f} [{m['q05']:.4f}, {m['q95']:.4f}] ({wall:.0f} s)")

    if parallel == 1:
        for wl in todo:
            one(wl)
    else:
        run_on_devices([lambda wl=wl: one(wl) for wl in todo], parallel)
    return doc


def sample_wavelength(scene, prior: Prior, start: dict, settings: SampleSettings, *, folder: str | None = None,
                      tag: str = "posterior", check_modes: bool = True, progress=None, on_stage=None, movable=()):
    """One wavelength: the emulator around `start` (`emulator_box`), checked
    against walks, the chain, and, where the posterior reaches an edge of the
    emulator's box in l_tr or mu_a, the box widened (that factor squared), or
    piles against a bound of the prior that is `movable` (names: the default
    box's, not the user's), that bound moved out (`Prior.moved`), and
    everything redone, at most `MAX_WIDENINGS` times (a chain that reaches an
    edge stops at the end of its chunk: its box is to change anyway); then
    the emulator at posterior draws against walks, and the multimodality
    check.  `folder` keeps the emulator's walks and the chain
    (`chain_<tag>.npz`) so an interrupted run resumes, and a later box takes
    the earlier boxes' walks at the points it shares.
    **Returns:** (Posterior, Emulator, report)."""
    widths = list(BOX_WIDTHS)
    moves = []
    names = [tag] + [f"{tag}_box{a}" for a in range(1, MAX_WIDENINGS + 1)]
    walks = [os.path.join(folder, f"emulator_{n}.npz") if folder else None for n in names]
    for attempt, name in enumerate(names):
        # the walks of the earlier boxes at points this one shares are taken, not redone
        emu = build_emulator(scene, emulator_box(prior, start, widths), settings, prior, cache=walks[attempt], reuse=walks[:attempt],
                             progress=(lambda i, k: on_stage("emulator", i, k)) if on_stage else None)
        emu, report = validate_emulator(emu, scene, prior, settings)
        if progress:
            progress(f"emulator vs walks at {report['points']} points: RMS {report['rms']:.3f}, max {report['max']:.3f} relative")
        like = Likelihood.of(scene, emu, settings.scale_max)
        last = attempt == len(names) - 1
        edges = lambda x: (box_edges_touched(emu, x), pushed_bounds(prior, x, movable))
        post = sample(emu, like, prior, start, settings, checkpoint=os.path.join(folder, f"chain_{name}.npz") if folder else None,
                      progress=(lambda i, k, e: on_stage("sample", i, k)) if on_stage else None,
                      stop=None if last else (lambda p: any(edges(_flat_x(p)))))
        touched, pushed = edges(_flat_x(post))
        if not (touched or pushed) or last:
            break
        for i in {i for i, _ in touched}:
            widths[0 if i == 0 else 1] **= 2
        if touched and progress:
            progress(f"the posterior reaches the emulator's box ({touched}); widening it to factors {widths}")
        if pushed:
            prior = prior.moved(pushed)
            moves.append([list(p) for p in pushed])
            if progress:
                progress(f"the posterior piles against the prior's bounds {pushed}; moving them out: {prior.to_dict()}")
    report.update(box_touched=[list(t) for t in touched], widths=widths, prior=prior.to_dict(), prior_moves=moves,
                  prior_pushed=[list(p) for p in pushed])
    if touched:
        post.status += "; the emulator's box cuts the posterior at " + ", ".join(f"{BOX_NAMES[i]} {side}" for i, side in touched)
        post.converged = False
    xs = _flat_x(post)
    xs = xs[np.random.default_rng([settings.seed, 19]).choice(len(xs), max(settings.validation // 2, 1), replace=False)]
    d = compare_with_walks(emu, scene, xs, settings)
    report["at_posterior"] = dict(points=len(xs), rms=float(np.sqrt(np.mean(d**2))), max=float(np.max(np.abs(d))))
    if check_modes:
        post.multimodality = multimodality(emu, like, prior, post, settings)
    return post, emu, report


def _predictive(post, emu, scene, settings):
    """Add the posterior predictive R_T, T_T (emulator at draws) and the data."""
    import jax.numpy as jnp
    import xarray as xr

    x = _flat_x(post)
    pick = np.random.default_rng([settings.seed, 17]).choice(len(x), size=min(PREDICTIVE_DRAWS, len(x)), replace=False)
    v = np.asarray(emu(jnp.asarray(x[pick], emu.coef.dtype)), float)
    C = len(scene.labels)
    cfg = [f"{a}@{b:g}" for a, b in scene.labels]
    pred = xr.Dataset({"R_T": (("chain", "draw", "config"), v[None, :, :C]), "T_T": (("chain", "draw", "config"), v[None, :, C:2 * C])},
                      coords=dict(chain=[0], draw=np.arange(len(pick)), config=cfg))
    obs = xr.Dataset({"R_E": ("config", np.asarray(scene.R_E, float)), "T_E": ("config", np.asarray(scene.T_E, float)),
                      "rel_uncertainty_R": ("config", np.asarray(scene.rel_uncertainty, float)[:C]),
                      "rel_uncertainty_T": ("config", np.asarray(scene.rel_uncertainty, float)[C:])}, coords=dict(config=cfg))
    if emu.rings:
        # the shape plate's ring means, each draw scaled to the data by the
        # likelihood's profiled scale factor: the shape is what it compares
        sh = scene.shape
        like = Likelihood.of(scene, emu, settings.scale_max)
        f = v[:, 2 * C:]
        f = f * ring_scale(np.asarray(like.f_E, float) / f, 1 / np.asarray(like.var_f, float))
        edges = np.asarray(sh.config.grid.theta_edges, float)
        n_phi = len(sh.config.grid.phi_edges) - 1
        t = [int(np.flatnonzero(row)[0]) // n_phi for row in np.asarray(sh.ring_weights)]
        theta = 0.5 * (edges[t] + edges[np.add(t, 1)])
        pred["BTDF_rings"] = (("chain", "draw", "theta_deg"), f[None])
        obs = obs.assign(BTDF_rings_E=("theta_deg", np.asarray(sh.f_E, float)),
                         rel_uncertainty_rings=("theta_deg", np.asarray(sh.rel, float)))
        pred, obs = (d.assign_coords(theta_deg=theta) for d in (pred, obs))
        obs.attrs["shape_plate"] = sh.plate
    post.idata.add_groups(posterior_predictive=pred, observed_data=obs)


def starts_from_fit(res) -> dict:
    """{nm: {mu, kappa, g, gamma}} of the finished wavelengths of a fit result."""
    out = {}
    for i, w in enumerate(np.asarray(res["wavelength_nm"].values, float)):
        if bool(res["done"].values[i]):
            out[float(w)] = {k: float(res[k].values[i]) for k in ("mu", "kappa", "g", "gamma")}
    return out

