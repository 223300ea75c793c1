"""The `vsjax` command line: the only module that prints or exits.

`--json` prints exactly one JSON document on stdout; progress and logs go to
stderr.  Invalid arguments or data exit with status 2 and a message that names
the field and its allowed range.
"""

import argparse
import csv
import json
import math
import os
import sys
import time

import numpy as np

from ._presets import PRESETS

EXIT_USAGE = 2


class _NotSteps(argparse.ArgumentTypeError, ValueError):
    pass


def count_or_auto(text: str):
    """--steps: a count or `auto`."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise _NotSteps(f"{text!r} is not a whole number of steps or auto") from None


_FORWARD_FIELDS = {
    # name: (type, default, help)
    "thickness": (float, None, "plate thickness h, mm (> 0)"),
    "n": (float, None, "host refractive index (>= 1)"),
    "mu": (float, None, "mean free path between interactions, mm (> 0)"),
    "kappa": (float, None, "probability that an interaction absorbs, [0, 1]"),
    "g": (float, None, "phase-function asymmetry parameter, (-1, 1)"),
    "gamma": (float, 1.5, "phase-function exponent Gamma (> 0; 1.5 = Henyey-Greenstein)"),
    "incidence": (float, 0.0, "incidence angle in air, degrees, [0, 90)"),
    "front": (str, "smooth", "front face: smooth, beckmann:ALPHA or ggx:ALPHA"),
    "back": (str, "smooth", "back face: smooth, beckmann:ALPHA or ggx:ALPHA"),
    "photons": (int, None, "photons to follow (default: from the preset)"),
    "steps": (count_or_auto, None, "most steps per photon, or auto: in chunks of 500 until the weight left inside is a tenth of the MC error (default: from the preset)"),
    "seed": (int, 0, "random seed (common random numbers)"),
    "precision": (str, "float64", "float32 or float64"),
    "devices": (int, 1, "JAX devices sharing the photons (the same counts as on one)"),
    "target": (float, 0.007, "preset auto: the relative standard error wanted on R and T, (0, 1)"),
}


_DEVICES_HELP = "JAX devices sharing each walk's photons (default 1; the same counts as on one)"


class UsageError(Exception):
    """Bad arguments or data: exit status 2 with this message."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _surface(spec: str, field: str):
    """`smooth`, `beckmann:ALPHA` or `ggx:ALPHA` -> a face."""
    from ._interface import Rough, Smooth
    from ._relief import GGX, Beckmann

    kind, _, arg = spec.strip().lower().partition(":")
    if kind == "smooth" and not arg:
        return Smooth()
    if kind in ("beckmann", "ggx"):
        try:
            alpha = float(arg)
        except ValueError:
            raise UsageError(f"{field} = {spec!r}: the roughness after '{kind}:' must be a number in (0, 2]") from None
        if not (0 < alpha <= 2):
            raise UsageError(f"{field} = {spec!r}: roughness {alpha:g} is outside the allowed range (0, 2]")
        return Rough(Beckmann(alpha) if kind == "beckmann" else GGX(alpha))
    if kind == "table" and arg:
        from ._relief import Tabulated

        try:
            return Rough(Tabulated.from_file(spec.strip()[len("table:"):]))
        except (OSError, ValueError) as err:
            raise UsageError(f"{field} = {spec!r}: {err}") from None
    raise UsageError(f"{field} = {spec!r} is not a surface; allowed: smooth, beckmann:ALPHA, ggx:ALPHA, table:FILE")


def _settings(case: dict, preset: str) -> dict:
    from ._version import __version__

    return {**case, "preset": preset, "vsjax_version": __version__, "engine": "recycled-lane MC, forced first collision"}


def _run_forward(case: dict, preset: str, once: bool = False) -> dict:
    """`once`: the process walks this one case and exits, so its walk runs
    without the tail phases (`Walk.tail_lanes`) unless `VSJAX_TAIL_LANES` says
    otherwise: `vsjax forward` of the PMMA plate took 12.9 s against 20.8 s
    with Beckmann 0.1 faces, 7.2 s against 11.1 s with smooth ones (100k
    photons, 2 cores, 2026-12-18)."""
    from . import forward
    from ._walk import tail_lanes_once

    p = PRESETS[preset]
    photons = case["photons"] if case.get("photons") is not None else p.photons
    steps = case["steps"] if case.get("steps") is not None else p.steps
    if case["precision"] not in ("float32", "float64"):
        raise UsageError(f"precision = {case['precision']!r}; allowed: float32, float64")
    for name in ("thickness", "n", "mu", "kappa", "g"):
        if case.get(name) is None:
            raise UsageError(f"{name} is required ({_FORWARD_FIELDS[name][2]})")
    front, back = _surface(case["front"], "front"), _surface(case["back"], "back")
    case = {**case, "photons": photons, "steps": steps}
    try:
        est = forward(
            case["thickness"], case["n"], case["mu"], case["kappa"], case["g"], case["gamma"], case["incidence"],
            photons=photons, steps=steps, seed=case["seed"], precision=case["precision"], front=front, back=back,
            devices=case["devices"], target=case["target"],
            tail_lanes=tail_lanes_once() if once and steps != "auto" else None,
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    out = {}
    for key in ("R", "T", "R_specular", "T_direct", "A", "residual"):
        out[key] = float(getattr(est, key))
        out[f"{key}_stderr"] = float(getattr(est, f"{key}_stderr"))
    out["steps_per_photon"] = float(est.steps_per_photon)
    # what `auto` chose, as numbers: the same result again with these and a fixed preset
    out["photons"], out["step_cap"] = int(est.photons), int(est.step_cap)
    out["settings"] = _settings(case, preset)
    return out


def _read_cases(path: str, defaults: dict) -> list[dict]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(line for line in f if not line.lstrip().startswith("#")))
    except OSError as err:
        raise UsageError(f"--cases {path}: {err.strerror}") from None
    if not rows:
        raise UsageError(f"--cases {path}: no rows")
    unknown = set(rows[0]) - set(_FORWARD_FIELDS)
    if unknown:
        raise UsageError(f"--cases {path}: unknown columns {sorted(unknown)}; allowed: {sorted(_FORWARD_FIELDS)}")
    cases = []
    for i, row in enumerate(rows, start=2):
        case = dict(defaults)
        for name, text in row.items():
            text = (text or "").strip()
            if text == "":
                continue
            kind = _FORWARD_FIELDS[name][0]
            try:
                value = kind(text)
            except ValueError:
                raise UsageError(f"--cases {path}, row {i}, column {name}: {text!r} is not a {kind.__name__.replace('_', ' ')}") from None
            if kind is float and not math.isfinite(value):
                raise UsageError(f"--cases {path}, row {i}, column {name}: {text!r} is not finite")
            case[name] = value
        cases.append((i, case))
    return cases


def _print_human(result: dict):
    for key in ("R", "T", "R_specular", "T_direct", "A", "residual"):
        print(f"{key:>11} = {result[key]:.6f} +/- {result[key + '_stderr']:.6f}")
    print(f"{'steps':>11} = {result['steps_per_photon']:.1f} per photon ({result['photons']} photons, capped at {result['step_cap']} steps)")


def _forward(args) -> int:
    defaults = {name: getattr(args, name) for name in _FORWARD_FIELDS}
    if args.cases:
        results = []
        for row, case in _read_cases(args.cases, defaults):
            t0 = time.perf_counter()
            try:
                results.append(_run_forward(case, args.preset))
            except UsageError as err:
                raise UsageError(f"--cases {args.cases}, row {row}: {err}") from None
            print(f"case {len(results)} (row {row}) done in {time.perf_counter() - t0:.2f} s", file=sys.stderr)
        if args.json:
            print(json.dumps(results))
        else:
            for r in results:
                _print_human(r)
                print()
        return 0
    result = _run_forward(defaults, args.preset, once=True)
    if args.json:
        print(json.dumps(result))
    else:
        _print_human(result)
    return 0


def _load(path: str, n=None):
    """A dataset, every problem turned into a usage error (exit 2)."""
    from ._dataset import read_dataset

    try:
        return read_dataset(path, n=n)
    except (OSError, ValueError) as err:
        raise UsageError(f"{path}: {err}") from None


def _validate(args) -> int:
    from ._dataset import validate

    try:
        report = validate(args.data) if args.n is None else validate(_load(args.data, args.n))
    except OSError as err:
        raise UsageError(f"{args.data}: {err}") from None
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(report.format())
    if not report.ok:
        if not args.json:
            print(f"vsjax: error: {args.data}: {len(report.errors)} problem(s), see above", file=sys.stderr)
        return EXIT_USAGE
    return 0


def _wavelength_list(text: str, field: str) -> list[float]:
    """`430:700:10` (inclusive) or `450,560,650`."""
    try:
        if ":" in text:
            lo, hi, step = (float(x) for x in text.split(":"))
            if step <= 0 or hi < lo:
                raise ValueError
            return [float(x) for x in np.round(np.arange(lo, hi + step / 2, step), 9)]
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{field} = {text!r}: give LOW:HIGH:STEP (nm, step > 0) or a comma-separated list") from None


def _synth(args) -> int:
    from ._synth import Noise, PAPER_PLATES, pmma_like_truth, synthesize
    from ._dataset import write_csv, write_netcdf

    truth = pmma_like_truth()
    for name in ("mu", "kappa", "g", "gamma"):
        if getattr(args, name) is not None:
            truth[name] = getattr(args, name)
    wl = _wavelength_list(args.wavelengths, "wavelengths")
    plates = PAPER_PLATES
    if args.plates:
        try:
            plates = {f"h{float(x):g}": float(x) for x in args.plates.split(",")}
        except ValueError:
            raise UsageError(f"plates = {args.plates!r}: give thicknesses in mm, comma-separated") from None
    p = PRESETS[args.preset]
    try:
        noise = Noise(rel=args.noise, scale_max=args.scale_max, smoothing=args.smoothing, seed=args.noise_seed)
        ds = synthesize(
            truth, wl, plates, n=args.n, front=_surface(args.front, "front"), back=_surface(args.back, "back"),
            noise=noise, photons=args.photons or p.photons, steps=args.steps or p.steps, seed=args.seed,
            precision=args.precision, progress=lambda m: print(f"synth: {m}", file=sys.stderr),
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    (write_csv if args.out.endswith(".csv") else write_netcdf)(ds, args.out)
    summary = dict(out=args.out, wavelengths=len(wl), plates=plates, noise=noise.__dict__)
    print(json.dumps(summary) if args.json else f"wrote {args.out}")
    return 0


def _fit_settings(args, ds=None):
    """The preset with the options given; `auto` is resolved on `ds` once (and
    stands for `standard` until a dataset is there, to check the options)."""
    import dataclasses

    from ._fit import FIT_PRESETS

    s = FIT_PRESETS.get(args.preset, FIT_PRESETS["standard"])
    if args.preset == "auto":
        if getattr(args, "auto_settings", None) is None and ds is not None:
            args.auto_settings, args.auto_report = _resolve_auto(ds, args)
        s = getattr(args, "auto_settings", None) or s
    changes = {k: getattr(args, k) for k in ("photons", "steps", "seed", "method", "precision", "devices")
               if getattr(args, k, None) is not None}
    try:
        return dataclasses.replace(s, **changes)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _resolve_auto(ds, args):
    """`--preset auto`: pilot walks at the wavelength nearest 560 nm size the
    photons and the step cap (`_fit.auto_settings`)."""
    import dataclasses

    from ._fit import FIT_PRESETS, auto_settings
    from ._objective import build_scene

    wl = np.asarray(_wavelength_list(args.wavelengths, "wavelengths") if args.wavelengths else ds["wavelength_nm"].values, float)
    w = float(wl[np.argmin(np.abs(wl - 560.0))])
    gamma = args.gamma if args.gamma is not None else float(np.median(_gamma_grid(args)))
    base = FIT_PRESETS["standard"]
    base = dataclasses.replace(base, **{k: getattr(args, k) for k in ("seed", "precision", "devices") if getattr(args, k, None) is not None})
    front, back = _surface(args.front, "front"), _surface(args.back, "back")

    def make_scene(photons, steps):
        return build_scene(ds, w, gamma_fixed_hg=gamma == 1.5, source=args.source, n=args.n, front=front, back=back,
                           photons=photons, steps=steps, seed=base.seed, precision=base.precision, devices=base.devices)

    try:
        settings, report = auto_settings(make_scene, gamma, base=base)
    except ValueError as err:
        raise UsageError(str(err)) from None
    print(f"auto preset at {w:g} nm: {settings.photons} photons, step cap {settings.steps} (the model's standard error "
          f"{report['fraction']:g} of the data's uncertainty; residual {report['residual_max']:.1e})", file=sys.stderr)
    return settings, dict(report, wavelength_nm=w)


def _fit_json(res) -> dict:
    out = []
    for i, w in enumerate(res["wavelength_nm"].values):
        if not bool(res["done"].values[i]):
            continue
        entry = {"wavelength_nm": float(w)}
        for k in ("mu", "kappa", "g", "gamma", "mean_cosine", "phi", "wall_s"):
            entry[k] = float(res[k].values[i])
        entry["evaluations"] = int(res["evaluations"].values[i])
        for k in ("mu", "kappa", "g", "mean_cosine"):
            entry[f"{k}_sigma"] = float(res[f"sigma_{k}"].values[i])
            entry[f"{k}_sigma_mc"] = float(res[f"sigma_{k}_mc"].values[i])
        entry["status"] = str(res["status"].values[i])
        entry["choice"] = str(res["choice"].values[i])
        gi = res["gamma_interval"].values[i]
        if np.all(np.isfinite(gi)):
            entry["gamma_interval"] = [float(gi[0]), float(gi[1])]
        out.append(entry)
    doc = {"wavelengths": out, "settings": json.loads(res.attrs["settings"])}
    if "gamma_search" in res.attrs:
        doc["gamma_search"] = json.loads(res.attrs["gamma_search"])
    return doc


def _run_fit(ds, args, out, data_path=None):
    from ._sweep import GAMMA_GRID, fit_dataset

    try:
        from tqdm import tqdm
    except ImportError:  # a plain counter on stderr
        tqdm = None
    wl = _wavelength_list(args.wavelengths, "wavelengths") if args.wavelengths else None
    total = len(wl) if wl else int(ds.sizes["wavelength_nm"])
    bar = tqdm(total=total, file=sys.stderr, unit="wl", desc="fit") if tqdm else None
    log = (lambda m: bar.write(m, file=sys.stderr)) if bar else (lambda m: print(m, file=sys.stderr))
    try:
        res = fit_dataset(
            ds, gamma=args.gamma, gamma_grid=_gamma_grid(args) if args.gamma is None else GAMMA_GRID,
            per_wavelength_gamma=args.per_wavelength_gamma, settings=_fit_settings(args, ds), wavelengths=wl,
            source=args.source, n=args.n, front=_surface(args.front, "front"), back=_surface(args.back, "back"),
            joint_shape=_JOINT[args.joint_shape], out=out, progress=log,
            attrs=_fit_attrs(args, data_path),
            on_wavelength=(lambda k, w: bar.update(k - bar.n)) if bar else None,
            parallel=args.parallel if args.command == "fit" else min(args.parallel, 2),
            central_starts=1 if args.preset == "quick" else 3,  # quick: only the Gamma search's (or the default) start
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    finally:
        if bar:
            bar.close()
    return res


def _fit_attrs(args, data_path) -> dict:
    """What the result file records beside its settings: the preset by name and,
    for `auto`, the pilot's report (what it measured to choose the numbers)."""
    attrs = {"preset": args.preset}
    if data_path is not None:
        attrs["data_path"] = data_path
    if getattr(args, "auto_report", None) is not None:
        attrs["auto_preset"] = json.dumps(args.auto_report)
    return attrs


def _gamma_grid(args):
    try:
        grid = tuple(float(x) for x in args.gamma_grid.split(","))
    except ValueError:
        raise UsageError(f"gamma-grid = {args.gamma_grid!r}: give comma-separated values > 0") from None
    if len(grid) < 3 or min(grid) <= 0 or list(grid) != sorted(set(grid)):
        raise UsageError(f"gamma-grid = {args.gamma_grid!r}: need at least 3 increasing values > 0")
    return grid


def _print_fit(res):
    print(f"{'nm':>6} {'mu mm':>9} {'kappa':>10} {'g':>7} {'Gamma':>6} {'<cos>':>7} {'Phi':>9}  status")
    for i, w in enumerate(res["wavelength_nm"].values):
        if bool(res["done"].values[i]):
            r = {k: float(res[k].values[i]) for k in ("mu", "kappa", "g", "gamma", "mean_cosine", "phi")}
            print(f"{w:6g} {r['mu']:9.5f} {r['kappa']:10.3e} {r['g']:7.4f} {r['gamma']:6.3f} {r['mean_cosine']:7.4f} "
                  f"{r['phi']:9.2e}  {res['status'].values[i]}")


def _fit(args) -> int:
    import os

    from ._files import check_output

    if args.out:
        try:
            check_output(args.out, "out", 10, folder=False)
        except ValueError as err:
            raise UsageError(str(err)) from None
    ds = _load(args.data, args.n)
    res = _run_fit(ds, args, args.out, data_path=os.path.abspath(args.data))
    print(json.dumps(_fit_json(res)) if args.json else "", end="\n" if args.json else "")
    if not args.json:
        _print_fit(res)
    return 0


DEMO_WAVELENGTHS = "460:660:50"  # 560 nm and two either side, across the spectrum
DEMO_SAMPLED = "560"
# what the demo's folder needs (measured: about 15 MiB for the default demo)
DEMO_MIB = 100
# seconds per fitted wavelength, for the Gamma search (besides the central
# wavelength's own fit), per sampled wavelength: the time-left estimate.
# Measured on the bundled PMMA (rough faces, 2 cores, docs/measurements.md): quick
# (2026-12-20) 144 s for the search with the 560 nm fit, 90 s for the four
# other wavelengths (two sides at once), 138 s for the posterior with two moves
# of the prior's bounds; standard (2026-12-15, before the faster Beckmann
# sampling) 914 s, 208-352 s, 369 s for the posterior, and an estimated 50 s
# for two moves (not measured)
DEMO_COSTS = {"quick": (20.0, 125.0, 150.0), "standard": (290.0, 620.0, 420.0)}


class _Stages:
    """The demo's stages on stderr: what runs, the time so far, and an estimate
    of the time left from `cost` (seconds per stage on the 2-core machine of
    the README's table), scaled by this machine's pace once a minute of that
    estimate has been done.  A stage that takes under a fifth of its estimate
    was found done (a resumed demo) and says nothing of the pace."""

    def __init__(self, cost: dict):
        self.cost, self.t0 = dict(cost), time.perf_counter()
        self.done_cost = self.spent = 0.0  # estimate and time of the stages that did their work

    def start(self, name: str, text: str):
        self.name, self.began = name, time.perf_counter()
        pace = self.spent / self.done_cost if self.done_cost >= 60 else 1.0
        left = pace * sum(self.cost.values())
        print(f"demo: {text} (elapsed {self.began - self.t0:.0f} s, about {left / 60:.1f} min left)", file=sys.stderr)

    def finish(self):
        cost, took = self.cost.pop(self.name, 0.0), time.perf_counter() - self.began
        if took >= 0.2 * cost:
            self.done_cost += cost
            self.spent += took


def _demo_costs(preset, n_fit, n_sampled, relief, search) -> dict:
    per_fit, per_search, per_sample = DEMO_COSTS.get(preset, DEMO_COSTS["standard"])
    return dict(validate=2.0, relief=5.0 if relief else 0.0, fit=per_search * search + per_fit * n_fit, model=25.0,
                sample=per_sample * n_sampled, report=10.0 + 5.0 * n_sampled)


def _model_distributions(res, ds, wl, front, back, photons, tail_lanes=None):
    """The fitted model's BRDF and BTDF on the dataset's instrument at `wl` (the
    paper's figure 2 analogue): a virtual measurement without noise.
    `tail_lanes`: `Walk.tail_lanes`."""
    from ._dataset import host_index
    from ._objective import goniometer_for
    from ._synth import synthesize

    i = int(np.flatnonzero(np.asarray(res["wavelength_nm"].values, float) == wl)[0])
    fitted = {k: float(res[k].values[i]) for k in ("mu", "kappa", "g", "gamma")}
    plates = {str(p): float(h) for p, h in zip(ds["plate"].values, ds["thickness_mm"].values)}
    inc = [float(x) for x in ds["incidence_deg"].values]
    return synthesize(fitted, [wl], plates, n=float(host_index(ds, wl)), front=front, back=back, goniometer=goniometer_for(ds),
                      brdf_incidences=[a for a in inc if a > 0], btdf_incidences=inc, photons=photons, steps=4000, tail_lanes=tail_lanes)


def _demo(args) -> int:
    import os

    from ._dataset import validate
    from ._files import check_output, save_figure, up_to_date, write_text
    from ._peak import plot_peaks
    from .data import default_dataset_path
    from .plot import plot_fit_distributions, plot_fit_integrals, plot_fit_spectra
    from .report import report_is_current, write_report

    out = args.out
    data = args.data or default_dataset_path()
    try:
        check_output(out, "out", DEMO_MIB)
    except ValueError as err:
        raise UsageError(str(err)) from None
    settings = _sample_settings(args)  # bad options fail before any work
    ds = _load(data, args.n)
    if args.full:
        args.wavelengths = ",".join(f"{float(w):g}" for w in ds["wavelength_nm"].values)
    fit_wl = _wavelength_list(args.wavelengths, "wavelengths")
    if args.full:
        sampled = fit_wl
    else:
        sampled = _wavelength_list(args.sample_wavelengths, "sample-wavelengths") if args.sample_wavelengths else []
    missing = [w for w in sampled if w not in fit_wl]
    if missing:
        raise UsageError(f"sample-wavelengths = {args.sample_wavelengths!r}: {missing} nm are not among the fitted {args.wavelengths}")
    recovered = "recovered" in (args.front, args.back)
    stages = _Stages(_demo_costs(args.preset, len(fit_wl), len(sampled), recovered, args.gamma is None))

    stages.start("validate", f"checking {data}")
    rep = validate(data)
    write_text(os.path.join(out, "validation.json"), json.dumps(rep.to_dict(), indent=1))
    print(f"demo: {len(rep.errors)} errors, {len(rep.warnings)} warnings (validation.json)", file=sys.stderr)
    stages.finish()
    relief = None
    if recovered:
        # the paper's first step: the relief from the specular peak (thinnest
        # plate, all wavelengths), summarised by its RMS slope as a Beckmann relief
        stages.start("relief", "the faces' relief from the specular peak")
        relief = _recover(ds)
        save_figure(plot_peaks(relief), os.path.join(out, "peaks.png"), 120)
        spec = f"beckmann:{relief.alpha_rms:.5f}"
        print(f"relief from the specular peak: RMS slope {relief.alpha_rms:.4f} -> {spec}", file=sys.stderr)
        args.front = spec if args.front == "recovered" else args.front
        args.back = spec if args.back == "recovered" else args.back
        stages.finish()
    front, back = _surface(args.front, "front"), _surface(args.back, "back")
    stages.start("fit", f"point fits at {len(fit_wl)} wavelengths" + (", Gamma searched at 560 nm" if args.gamma is None else ""))
    fit_path = os.path.join(out, "fit.nc")
    res = _run_fit(ds, args, fit_path, data_path=os.path.abspath(data))
    if not up_to_date([os.path.join(out, f) for f in ("spectra.png", "fit_integrals.png")], [fit_path, data]):
        save_figure(plot_fit_spectra(res, ds), os.path.join(out, "spectra.png"), 120)
        save_figure(plot_fit_integrals(res), os.path.join(out, "fit_integrals.png"), 110)
    stages.finish()
    centre = min(fit_wl, key=lambda w: abs(w - 560.0))
    stages.start("model", f"the fitted BRDF/BTDF at {centre:g} nm against the measured ones")
    panels = {f"fit_{q.lower()}_{plate}_{centre:g}nm.png": (plate, q) for plate in map(str, ds["plate"].values) for q in ("BRDF", "BTDF")}
    figures = list(panels)
    if not up_to_date([os.path.join(out, f) for f in figures], [fit_path]):  # else drawn before, from this same fit
        more = 1 if args.preset == "quick" else 4  # the fit's photons, or four times (smoother lines)
        # each program walks once: at the quick preset's photons compiling
        # outweighs walking, and without the tail phases it takes 16 s, not 28 s
        # (bundled PMMA); with more photons the walks outweigh it
        from ._walk import tail_lanes_once

        tails = tail_lanes_once() if args.preset == "quick" else None
        model = _model_distributions(res, ds, centre, front, back, photons=more * _fit_settings(args).photons, tail_lanes=tails)
        for name, (plate, q) in panels.items():
            save_figure(plot_fit_distributions(ds, model, plate, centre, q, log=True), os.path.join(out, name), 110)
    stages.finish()
    doc = _fit_json(res)
    if sampled:
        stages.start("sample", f"posteriors at {', '.join(f'{w:g}' for w in sampled)} nm (Gamma {'fixed' if args.gamma else 'sampled'})")
        rec = json.loads(res.attrs["settings"])
        starts = {w: v for w, v in _starts(res).items() if w in sampled}
        if args.preset == "auto":  # the fit's pilot sizes the emulator's walks too
            settings = _auto_sample_settings(ds, args, rec, (args.front, args.back), settings)
        doc["posteriors"] = _sample_starts(ds, starts, settings, out, args, rec, (args.front, args.back))["wavelengths"]
        stages.finish()
    stages.start("report", "the report")
    if report_is_current(out):  # a resumed demo that had finished
        page = os.path.join(out, "report.html")
    else:
        page = write_report(out) if sampled else write_report(fit_path)
    stages.finish()
    doc.update(out=out, report=page, figures=figures)
    if relief is not None:
        doc["relief"] = {k: v for k, v in _relief_json(relief).items() if k not in ("theta_m_deg", "density")}
    if args.json:
        print(json.dumps(doc))
    else:
        _print_fit(res)
        if sampled:
            _print_sample(dict(wavelengths=doc["posteriors"]))
        print(f"results and figures in {out}; open {page}")
    if args.preset == "quick":
        print("demo: quick preset (fewer photons, smaller posterior samples): for a first look, not for final numbers", file=sys.stderr)
    return 0 if all(e["converged"] for e in doc.get("posteriors", [])) else EXIT_NOT_CONVERGED


def _recover(ds, args_plate=None):
    from ._peak import recover_relief_from_dataset

    try:
        return recover_relief_from_dataset(ds, plate=args_plate)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _relief_json(fit) -> dict:
    return {
        "alpha_rms": float(fit.alpha_rms), "mass": float(fit.mass),
        "residual": {f"{k:g}": float(v) for k, v in fit.residual.items()},
        "iterations": int(fit.iterations), "converged": bool(fit.converged),
        "constrained_deg": [float(x) for x in fit.constrained_deg],
        "theta_m_deg": [float(x) for x in fit.theta_m_deg], "density": [float(x) for x in fit.density],
    }


def _relief(args) -> int:
    from ._peak import plot_peaks

    ds = _load(args.data, args.n)
    fit = _recover(ds, args.plate)
    if args.out:
        fit.relief().to_file(args.out)
    if args.figure:
        plot_peaks(fit).savefig(args.figure, dpi=120)
    if args.json:
        print(json.dumps(_relief_json(fit)))
    else:
        print(f"RMS slope {fit.alpha_rms:.4f}; relative peak residual " + ", ".join(
            f"{k:g} deg: {v:.3f}" for k, v in fit.residual.items()))
        if args.out:
            print(f"slope density written to {args.out} (use --front table:{args.out})")
    return 0


EXIT_NOT_CONVERGED = 3


def _prior_overrides(spec):
    """`mu=0.05:0.3,gamma=1:4` -> {name: (low, high)}."""
    out = {}
    for part in filter(None, (spec or "").split(",")):
        name, _, rng = part.partition("=")
        name = name.strip()
        if name not in ("mu", "kappa", "g", "gamma"):
            raise UsageError(f"prior = {part!r}: the parameter must be mu, kappa, g or gamma")
        try:
            lo, hi = (float(v) for v in rng.split(":"))
        except ValueError:
            raise UsageError(f"prior = {part!r}: give {name}=LOW:HIGH") from None
        if not lo <= hi:
            raise UsageError(f"prior {name} = ({lo:g}, {hi:g}): high must be >= low")
        out[name] = (lo, hi)
    return out


def _is_fit_result(path) -> bool:
    if not str(path).endswith(".nc"):
        return False
    import xarray as xr

    with xr.open_dataset(path, engine="h5netcdf") as f:
        return "settings_hash" in f.attrs and "done" in f.data_vars


def _sample_settings(args):
    import dataclasses

    from ._posterior import SAMPLE_PRESETS

    s = SAMPLE_PRESETS.get(args.preset, SAMPLE_PRESETS["standard"])  # auto: standard until `_auto_sample_settings`
    changes = {"seed": args.seed, "target_ess": args.ess, "max_steps": args.max_steps, "walkers": args.walkers,
               "devices": getattr(args, "devices", None)}
    try:
        return dataclasses.replace(s, **{k: v for k, v in changes.items() if v is not None})
    except ValueError as err:
        raise UsageError(str(err)) from None


def _auto_sample_settings(ds, args, rec, faces, settings):
    """`--preset auto` for the posteriors: the emulator's walks sized as the
    fit's auto preset (the model's standard error a tenth of the data's
    uncertainty, `_resolve_auto`; never fewer photons than the standard
    preset's, whose calibration is measured) and its step cap; the standard
    sampler budget.  Resolved once, at the wavelength nearest 560 nm."""
    import argparse
    import dataclasses

    if getattr(args, "auto_settings", None) is None:
        ns = argparse.Namespace(wavelengths=args.wavelengths, gamma=args.gamma, gamma_grid=args.gamma_grid,
                                source=rec["source"], n=args.n, front=faces[0], back=faces[1], seed=args.seed,
                                precision=None, devices=getattr(args, "devices", None))
        args.auto_settings, args.auto_report = _resolve_auto(ds, ns)
    fit = args.auto_settings
    try:
        return dataclasses.replace(settings, photons=max(settings.photons, fit.photons), steps=fit.steps)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _starts(res) -> dict:
    from ._sampling import starts_from_fit

    return starts_from_fit(res)


def _sample_job(args, out):
    """The point fit if needed, then the posteriors into folder `out`: the
    summary document."""
    import argparse
    import os

    import xarray as xr

    from ._files import check_output

    source = args.fit_or_data
    prior, settings = _prior_overrides(args.prior), _sample_settings(args)  # bad options fail before any work
    try:
        check_output(out, "out", 50)
    except ValueError as err:
        raise UsageError(str(err)) from None
    from_fit = _is_fit_result(source)
    if from_fit:
        with xr.open_dataset(source, engine="h5netcdf") as f:
            res = f.load()
        data = args.data or res.attrs.get("data_path")
        if not data:
            raise UsageError(f"{source}: a fit result without the path of its data; give --data")
        ds = _load(data, args.n)
    else:
        ds = _load(source, args.n)
        fit_args = argparse.Namespace(
            wavelengths=args.wavelengths, gamma=args.gamma, gamma_grid=args.gamma_grid, per_wavelength_gamma=False,
            preset=args.preset, photons=None, steps=None, seed=args.seed, method=None, precision=None, source=args.source,
            n=args.n, front=args.front, back=args.back, joint_shape=args.joint_shape, command="sample", parallel=args.parallel)
        res = _run_fit(ds, fit_args, os.path.join(out, "fit.nc"), data_path=os.path.abspath(source))
        for k in ("auto_settings", "auto_report"):  # the fit's auto pilot serves the posterior too
            setattr(args, k, getattr(fit_args, k, None))
    starts = _starts(res)
    if args.wavelengths:
        keep = set(_wavelength_list(args.wavelengths, "wavelengths"))
        starts = {w: v for w, v in starts.items() if w in keep}
        if not starts:
            raise UsageError(f"wavelengths = {args.wavelengths!r}: none of them was fitted")
    args.prior_bounds = prior
    rec = json.loads(res.attrs["settings"])
    faces = (rec["front"], rec["back"]) if from_fit else (args.front, args.back)  # a table keeps its file
    if args.preset == "auto":
        settings = _auto_sample_settings(ds, args, rec, faces, settings)
    return _sample_starts(ds, starts, settings, out, args, rec, faces)


def _sample_starts(ds, starts, settings, out, args, rec, faces):
    """Posteriors at the point fits `starts` into folder `out`, with the scene
    of the fit whose settings record is `rec` (source, angles, plates) and the
    faces `faces` (front, back: command-line spellings)."""
    from ._sampling import sample_dataset

    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    bars = {}

    def on_stage(wl, stage, done, total):
        if tqdm is None:
            return
        key = (wl, stage)
        if key not in bars:
            for b in bars.values():
                b.close()
            bars.clear()
            bars[key] = tqdm(total=total, file=sys.stderr, desc=f"{wl:g} nm {stage}", unit="slice" if stage == "emulator" else "step")
        bars[key].update(done - bars[key].n)

    try:
        return sample_dataset(
            ds, starts, settings, out=out, gamma=args.gamma, prior=getattr(args, "prior_bounds", None), angles=rec["angles"],
            plates=rec["plates"], source=rec["source"], n=args.n, front=_surface(faces[0], "front"),
            back=_surface(faces[1], "back"), face_specs=faces, check_modes=not args.no_modes,
            redo_unconverged=args.resume_unconverged, joint_shape=_JOINT[args.joint_shape],
            progress=lambda m: print(m, file=sys.stderr), on_stage=on_stage,
            parallel=getattr(args, "parallel", None) or 1)
    except ValueError as err:
        raise UsageError(str(err)) from None
    finally:
        for b in bars.values():
            b.close()


def _print_sample(doc):
    print(f"{'nm':>6} {'param':>11} {'median':>10} {'q05':>10} {'q95':>10} {'r_hat':>6} {'ess':>6}  verdict")
    for e in doc["wavelengths"]:
        for k in ("mu", "kappa", "g", "gamma", "mean_cosine"):
            v = e[k]
            rh = "-" if v.get("r_hat") is None else f"{v['r_hat']:.3f}"
            es = "-" if v.get("ess") is None else f"{v['ess']:.0f}"
            print(f"{e['wavelength_nm']:6g} {k:>11} {v['median']:10.4g} {v['q05']:10.4g} {v['q95']:10.4g} {rh:>6} {es:>6}  {v.get('verdict', '')}")
        print(f"{'':6} {e['status']}; {e['multimodality'].get('verdict', 'modes not checked')}")


def _sample(args) -> int:
    doc = _sample_job(args, args.out)
    doc = dict(doc, out=args.out)
    if args.json:
        print(json.dumps(doc))
    else:
        _print_sample(doc)
        print(f"posteriors in {args.out} (vsjax report {args.out})")
    converged = all(e["converged"] for e in doc["wavelengths"])
    if not converged:
        print("vsjax: not every chain converged (see status); rerun with --resume-unconverged and a larger --max-steps",
              file=sys.stderr)
    return 0 if converged else EXIT_NOT_CONVERGED


def _report(args) -> int:
    from .report import write_report

    try:
        page = write_report(args.result, args.out)
    except (OSError, ValueError) as err:
        raise UsageError(str(err)) from None
    print(json.dumps({"report": page}) if args.json else f"report: {page}")
    return 0


_JOINT = {"auto": "auto", "on": True, "off": False}


def _add_fit_options(p, preset_default: str, wavelengths=None, gamma_grid="1.5,2,2.5,3,3.5", face="smooth", presets=None,
                     parallel=1):
    from ._fit import FIT_PRESETS, METHODS

    p.add_argument("--gamma", type=float, help="fix Gamma (> 0); without it Gamma is searched as in the paper")
    p.add_argument("--gamma-grid", default=gamma_grid, help="Gamma values of the search (comma-separated, >= 3)")
    p.add_argument("--per-wavelength-gamma", action="store_true", help="search Gamma at every wavelength")
    p.add_argument("--n", type=float, help="host index (>= 1); default: from the dataset")
    p.add_argument("--wavelengths", default=wavelengths, help="subset: LOW:HIGH:STEP or a comma-separated list (nm)")
    p.add_argument("--source", choices=("auto", "sphere", "goniometer"), default="auto", help="where R_E, T_E come from")
    p.add_argument("--joint-shape", choices=("auto", "on", "off"), default="auto",
                   help="fit the thinnest plate's normal-incidence BTDF shape with the integrals (auto: in the Gamma search, "
                        "elsewhere if h/mu <= 6); in demo also in the posterior's likelihood")
    p.add_argument("--front", default=face, help="front face of every plate: smooth, beckmann:A, ggx:A, table:FILE")
    p.add_argument("--back", default=face, help="back face of every plate")
    p.add_argument("--preset", choices=sorted(presets or [*FIT_PRESETS, "auto"]), default=preset_default,
                   help="speed/accuracy (see README); auto: photons and steps from pilot walks on the data")
    p.add_argument("--method", choices=METHODS, help="profile (kappa profiled, 2-D Nelder-Mead) or nelder-mead (the paper's 3-D)")
    p.add_argument("--photons", type=int, help="photons per configuration at the end of a search")
    p.add_argument("--steps", type=int, help="most steps per photon")
    p.add_argument("--seed", type=int, help="random seed (common random numbers)")
    p.add_argument("--precision", choices=("float32", "float64"))
    p.add_argument("--devices", type=int, help=_DEVICES_HELP)
    p.add_argument("--parallel", type=int, default=parallel,
                   help="wavelengths at once, each on a JAX device of its own (the fit: the two sides of the sweep, 1 or 2)"
                        + ("" if parallel else "; default: 2 on a CPU of 2 or more cores without --devices, else 1"))
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vsjax", description="Volume-scattering parameters of translucent plates (Monte Carlo, JAX).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    fwd = sub.add_parser("forward", help="one forward model of a plate (R, T, ... with standard errors)")
    for name, (kind, default, text) in _FORWARD_FIELDS.items():
        fwd.add_argument(f"--{name}", type=kind, default=default, help=text)
    fwd.add_argument("--preset", choices=sorted(PRESETS), default="standard",
                     help="photons and steps (see README); auto: photons for --target, steps until the residual is negligible")
    fwd.add_argument("--cases", metavar="FILE.csv", help="evaluate many cases: one column per option, one row per case")
    fwd.add_argument("--json", action="store_true", help="print one JSON object (a list with --cases) on stdout")
    fwd.set_defaults(func=_forward)

    val = sub.add_parser("validate", help="load and check a dataset (CSV or netCDF)")
    val.add_argument("data", help="dataset file (.csv or .nc)")
    val.add_argument("--n", type=float, help="host index, for a CSV without an n column")
    val.add_argument("--json", action="store_true", help="print the report as one JSON object")
    val.set_defaults(func=_validate)

    syn = sub.add_parser("synth", help="a virtual measurement of given parameters into a dataset file")
    syn.add_argument("--out", required=True, help="dataset file to write (.nc or .csv)")
    for name, text in (("mu", "mm"), ("kappa", ""), ("g", ""), ("gamma", "")):
        syn.add_argument(f"--{name}", type=float, help=f"constant {name} {text}(default: the bundled material's spectrum)")
    syn.add_argument("--wavelengths", default="430:700:10", help="LOW:HIGH:STEP or a list, nm")
    syn.add_argument("--plates", help="thicknesses in mm, comma-separated (default 1.55,1.98,3.15)")
    syn.add_argument("--n", type=float, default=1.495, help="host index (>= 1)")
    syn.add_argument("--front", default="smooth", help="front face: smooth, beckmann:A, ggx:A, table:FILE")
    syn.add_argument("--back", default="smooth", help="back face")
    syn.add_argument("--noise", type=float, default=0.0, help="relative noise of every value (>= 0)")
    syn.add_argument("--scale-max", type=float, default=0.0, help="per-distribution scale factor in [1-s, 1+s], s in [0, 0.5)")
    syn.add_argument("--smoothing", type=int, default=1, help="noise moving-average width in theta points (>= 1)")
    syn.add_argument("--noise-seed", type=int, default=0, help="seed of the noise")
    syn.add_argument("--preset", choices=sorted(set(PRESETS) - {"auto"}), default="quick")
    syn.add_argument("--photons", type=int)
    syn.add_argument("--steps", type=int)
    syn.add_argument("--seed", type=int, default=0)
    syn.add_argument("--precision", choices=("float32", "float64"), default="float32")
    syn.add_argument("--json", action="store_true")
    syn.set_defaults(func=_synth)

    fit = sub.add_parser("fit", help="point fit per wavelength (resumable)")
    fit.add_argument("data", help="dataset file (.csv or .nc)")
    fit.add_argument("--out", help="result file (netCDF); an existing one is resumed")
    _add_fit_options(fit, "standard")
    fit.set_defaults(func=_fit)

    demo = sub.add_parser("demo", help="the main job on the bundled virtual PMMA dataset: validate, fit, sample, report")
    demo.add_argument("--out", default="vsjax-demo", help="folder for the results, figures and report (an existing one is resumed)")
    demo.add_argument("--data", help="another dataset for the same job (default: the bundled virtual PMMA)")
    demo.add_argument("--full", action="store_true", help="fit and sample every wavelength of the dataset")
    demo.add_argument("--sample-wavelengths", default=DEMO_SAMPLED, help="posteriors at these fitted wavelengths (nm; '' for none)")
    demo.add_argument("--ess", type=int, help="target effective sample size of the posteriors")
    demo.add_argument("--max-steps", type=int, help="most sampler steps per walker")
    demo.add_argument("--walkers", type=int, help="emcee walkers (>= 8)")
    demo.add_argument("--no-modes", action="store_true", help="skip the multimodality check's second ensemble")
    # faces: the relief recovered from the specular peak, as the paper does
    _add_fit_options(demo, "quick", wavelengths=DEMO_WAVELENGTHS, gamma_grid="1.5,2.5,3.5", face="recovered",
                     presets=("auto", "quick", "standard"), parallel=None)
    demo.set_defaults(resume_unconverged=False, prior_bounds=None)

    rel = sub.add_parser("relief", help="the front-face relief from the specular peak of the BRDF")
    rel.add_argument("data", help="dataset file (.csv or .nc) with BRDF at 10 (and 20, 30) degrees")
    rel.add_argument("--plate", help="plate to use (default: the thinnest)")
    rel.add_argument("--n", type=float, help="host index (>= 1); default: from the dataset")
    rel.add_argument("--out", help="write the slope density table (CSV, for --front table:FILE)")
    rel.add_argument("--figure", help="write the measured vs modelled peaks (PNG)")
    rel.add_argument("--json", action="store_true")
    rel.set_defaults(func=_relief)
    demo.set_defaults(func=_demo)

    smp = sub.add_parser("sample", help="posterior per wavelength (emcee on an emulator of the walks; resumable)")
    smp.add_argument("fit_or_data", metavar="FIT_OR_DATA", help="a fit result (.nc from vsjax fit) or a dataset (then it is fitted first)")
    smp.add_argument("--out", required=True, help="output folder (posteriors, chains, summary.json); an existing one is resumed")
    smp.add_argument("--data", help="the dataset of a fit result that does not record it")
    smp.add_argument("--gamma", type=float, help="fix Gamma (> 0); without it Gamma is sampled")
    smp.add_argument("--gamma-grid", default="1.5,2,2.5,3,3.5", help="Gamma values of the point fit's search (raw data only)")
    smp.add_argument("--n", type=float, help="host index (>= 1); default: from the dataset")
    smp.add_argument("--wavelengths", help="subset: LOW:HIGH:STEP or a comma-separated list (nm)")
    smp.add_argument("--source", choices=("auto", "sphere", "goniometer"), default="auto", help="where R_E, T_E come from (raw data)")
    smp.add_argument("--front", default="smooth", help="front face (raw data): smooth, beckmann:A, ggx:A, table:FILE")
    smp.add_argument("--back", default="smooth", help="back face (raw data)")
    smp.add_argument("--joint-shape", choices=("auto", "on", "off"), default="auto",
                     help="the thinnest plate's normal-incidence BTDF shape in the likelihood (auto: if its h/mu <= 6)")
    smp.add_argument("--prior", help="override prior bounds: mu=LOW:HIGH,kappa=...,g=...,gamma=... (default: around the fit; mu, kappa and g's low bound move out where the chain piles against them)")
    smp.add_argument("--preset", choices=("auto", "quick", "standard"), default="standard",
                     help="emulator walks and sampler budget (see README); auto: the emulator's photons and steps from pilot walks on the data")
    smp.add_argument("--ess", type=int, help="target effective sample size per parameter")
    smp.add_argument("--max-steps", type=int, help="most steps per walker")
    smp.add_argument("--walkers", type=int, help="emcee walkers (>= 8)")
    smp.add_argument("--seed", type=int, help="random seed (walks and sampler)")
    smp.add_argument("--devices", type=int, help=_DEVICES_HELP)
    smp.add_argument("--parallel", type=int, default=1, help="wavelengths sampled at once, each on a JAX device of its own")
    smp.add_argument("--no-modes", action="store_true", help="skip the second, dispersed ensemble of the multimodality check")
    smp.add_argument("--resume-unconverged", action="store_true", help="continue the chains that did not converge")
    smp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    smp.set_defaults(func=_sample)

    rep = sub.add_parser("report", help="figures and an HTML report of a vsjax sample folder or a fit result")
    rep.add_argument("result", help="a folder written by vsjax sample (or demo), or a fit result (.nc)")
    rep.add_argument("--out", help="folder for report.html and figures (default: the result's folder)")
    rep.add_argument("--json", action="store_true")
    rep.set_defaults(func=_report)
    return parser


# `vsjax demo` fits the two sides of its sweep at once, each on a CPU device of
# its own, where the CPU has at least this many cores (the results are those of
# one side after the other).  Measured (5 wavelengths of the bundled PMMA,
# Gamma fixed, quick preset, 2 cores, 2026-12-20): 113 s against 145 s.
SIDES_MIN_CORES = 2


def _sides_at_once(clustered: bool) -> int:
    """The demo's --parallel: 2 where JAX runs on a CPU of `SIDES_MIN_CORES`
    or more cores, else 1.  Makes two CPU devices if JAX has not started its
    backend and the user has not chosen a device count."""
    import jax

    if clustered or (os.cpu_count() or 1) < SIDES_MIN_CORES:
        return 1
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", "") and jax.config.values.get("jax_num_cpu_devices", -1) < 0:
        try:
            jax.config.update("jax_num_cpu_devices", 2)
        except RuntimeError:  # the backend has started: its devices are what they are
            pass
    return 2 if jax.default_backend() == "cpu" and len(jax.devices()) >= 2 else 1


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        from ._cache import enable_compile_cache
        from .cluster import join_from_environment

        try:
            join_from_environment()  # several processes as one set of devices (vsjax.cluster)
        except ValueError as err:
            raise UsageError(str(err)) from None
        if getattr(args, "parallel", 1) is None:  # the demo's default; a walk's photons on devices exclude it
            shared = (getattr(args, "devices", None) or 1) > 1
            args.parallel = 1 if shared else _sides_at_once(clustered=bool(os.environ.get("VSJAX_COORDINATOR", "").strip()))
        enable_compile_cache()
        return args.func(args)
    except UsageError as err:
        print(f"vsjax: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # e.g. `vsjax validate DATA | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
