"""Round trips of the fit on virtual samples: errors against the known truth.

    python benchmarks/roundtrip.py            # everything (about 35 minutes on 2 cores)
    python benchmarks/roundtrip.py --quick    # 2 sets, standard preset, 3 noise seeds
    python benchmarks/roundtrip.py --fixed-only   # part 1 alone (about 25 minutes; --resume after a cut)

The paper's three plates (1.55, 1.98, 3.15 mm), n = 1.495, smooth faces, the
virtual goniometer, one wavelength, for five parameter sets spanning the paper's
range (h/mu from 8 to 39).  Data "noise-free" means the model itself with many
photons (`--data-photons`, default 4e5, another seed than the fit's), so the
data's own MC noise is a fraction of the fit's.

1. Gamma fixed at its true value: (mu, kappa, g) from the standard and precise
   presets, with the linearized MC standard deviation of each (`*_mc`).
2. Gamma searched (`fit_dataset` on the Gamma grid): the paper's plates, and the
   same with a fourth plate of h/mu = 2 added, where the normal-incidence BTDF
   of the thinnest plate can pin Gamma.
3. The paper's noise (7 percent per point, scale factors within 3 percent),
   10 noise seeds on the same walks (`add_noise`), Gamma fixed: mean, spread and
   worst of the fitted parameters against the truth.

Prints the tables and writes benchmarks/results/roundtrip.json
(`--searched-only`: part 2 alone, into roundtrip_searched.json).

    python benchmarks/roundtrip.py --thin     # all five sets with the h/mu 2 plate (about 45 minutes)

`--thin`: every set with the paper's plates plus one of h/mu 2 (its BTDF shape
fitted jointly), Gamma fixed at the truth and Gamma searched, standard preset;
into roundtrip_thin.json.
"""

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

import vsjax
from vsjax._fit import FIT_PRESETS, fit_wavelength
from vsjax._objective import build_scene
from vsjax._phase import ghg_mean_cosine
from vsjax._sweep import fit_dataset
from vsjax._synth import PAPER_PLATES, Noise, add_noise, synthesize

HERE = os.path.dirname(os.path.abspath(__file__))
WL = 560.0
SETS = [
    dict(mu=0.125, kappa=1.5e-3, g=0.70, gamma=2.4),  # the bundled PMMA at 560 nm
    dict(mu=0.08, kappa=3e-4, g=0.80, gamma=2.0),
    dict(mu=0.15, kappa=5e-3, g=0.60, gamma=3.0),
    dict(mu=0.10, kappa=1e-2, g=0.75, gamma=1.5),
    dict(mu=0.20, kappa=1e-4, g=0.50, gamma=3.5),
]
KEYS = ("mu", "kappa", "g")


def mean_cosine(g, gamma):
    return float(ghg_mean_cosine(np.float64(g), np.float64(gamma)))


def data(truth, photons, thin=False):
    plates = dict(PAPER_PLATES)
    if thin:
        plates["thin"] = round(2 * truth["mu"], 4)
    return synthesize(truth, [WL], plates, photons=photons, steps=6000, seed=11)


def fixed_gamma(ds, truth, preset):
    s = FIT_PRESETS[preset]
    scene = build_scene(ds, WL, photons=s.photons, steps=s.steps, gamma_fixed_hg=truth["gamma"] == 1.5)
    t0 = time.perf_counter()
    fit = fit_wavelength(scene, truth["gamma"], None, s)
    return dict(
        wall_s=time.perf_counter() - t0, evaluations=fit.evaluations, status=fit.status, phi=fit.phi,
        determined=fit.uncertainty["determined"],
        mean_cosine_error=fit.mean_cosine / mean_cosine(truth["g"], truth["gamma"]) - 1,
        mean_cosine_sigma_mc=fit.uncertainty["mean_cosine_mc"] / mean_cosine(truth["g"], truth["gamma"]),
        **{f"{k}_error": getattr(fit, k) / truth[k] - 1 for k in KEYS},
        **{f"{k}_sigma_mc": fit.uncertainty[f"{k}_mc"] / truth[k] for k in KEYS},
        **{f"{k}_sigma": fit.uncertainty[k] / truth[k] for k in KEYS},
    )


def searched_gamma(ds, truth, preset):
    t0 = time.perf_counter()
    res = fit_dataset(ds, settings=FIT_PRESETS[preset], central_starts=1)
    r = res.sel(wavelength_nm=WL)
    mc_true = mean_cosine(truth["g"], truth["gamma"])
    gs = json.loads(res.attrs["gamma_search"])
    lo, hi = gs["interval"]
    return dict(
        wall_s=time.perf_counter() - t0, gamma=float(r["gamma"]), gamma_error=float(r["gamma"]) / truth["gamma"] - 1,
        gamma_interval=[lo, hi], gamma_determined=gs["determined"], gamma_grid=gs["grid"], chi2=gs["chi2"],
        interval_contains_truth=bool(lo <= truth["gamma"] <= hi), chi2_noise=gs.get("noise"),
        mean_cosine_error=float(r["mean_cosine"]) / mc_true - 1,
        **{f"{k}_error": float(r[k]) / truth[k] - 1 for k in KEYS},
    )


def thin_fixed_gamma(ds, truth, preset):
    """Gamma fixed, through `fit_dataset` (the user's path: with a plate this
    thin its BTDF shape joins the fit)."""
    t0 = time.perf_counter()
    res = fit_dataset(ds, gamma=truth["gamma"], settings=FIT_PRESETS[preset], central_starts=1)
    r = res.sel(wavelength_nm=WL)
    return dict(
        wall_s=time.perf_counter() - t0, evaluations=int(r["evaluations"]), status=str(r["status"].values),
        mean_cosine_error=float(r["mean_cosine"]) / mean_cosine(truth["g"], truth["gamma"]) - 1,
        **{f"{k}_error": float(r[k]) / truth[k] - 1 for k in KEYS},
        **{f"{k}_sigma_mc": float(r[f"sigma_{k}_mc"]) / truth[k] for k in KEYS},
    )


def thin_rows(args, out, save):
    print("## Paper plates + h/mu 2, noise-free, standard preset: error % (linearized MC sigma %)")
    print("| set (mu, kappa, g, Gamma) | Gamma | interval | determined | mean cosine | mu | kappa | g | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for truth in SETS:
        d = data(truth, args.data_photons, thin=True)
        label = f"{truth['mu']}, {truth['kappa']}, {truth['g']}, {truth['gamma']}"
        row = dict(truth=truth, **thin_fixed_gamma(d, truth, "standard"))
        out["fixed"].append(row)
        save()
        print(f"| {label} | fixed | | | {pct(row['mean_cosine_error'])} | "
              + " | ".join(f"{pct(row[f'{k}_error'])} ({100 * row[f'{k}_sigma_mc']:.2f})" for k in KEYS)
              + f" | {row['wall_s']:.0f} |", flush=True)
        row = dict(truth=truth, thin_plate=True, **searched_gamma(d, truth, "standard"))
        out["searched"].append(row)
        save()
        lo, hi = row["gamma_interval"]
        print(f"| {label} | {row['gamma']:.3f} ({pct(row['gamma_error'])}) | [{lo:.2f}, {hi:.2f}] | {row['gamma_determined']} | "
              + " | ".join(pct(row[k]) for k in ("mean_cosine_error", "mu_error", "kappa_error", "g_error"))
              + f" | {row['wall_s']:.0f} |", flush=True)


def source_commit():
    """The git commit of the source tree, with "+dirty" where it has changes; None outside git."""
    try:
        run = lambda *a: subprocess.run(["git", *a], cwd=HERE, capture_output=True, text=True, check=True).stdout.strip()
        return run("rev-parse", "HEAD") + ("+dirty" if run("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def pct(x):
    return f"{100 * x:+.2f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--data-photons", type=int, default=400_000)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--searched-only", action="store_true",
                    help="only the Gamma-searched rows (about 20 minutes), into results/roundtrip_searched.json")
    ap.add_argument("--thin", action="store_true",
                    help="all sets with an h/mu 2 plate, Gamma fixed and searched (about 45 minutes), into results/roundtrip_thin.json")
    ap.add_argument("--fixed-only", action="store_true",
                    help="only the Gamma-fixed rows, both presets (about 25 minutes), into results/roundtrip_fixed.json")
    ap.add_argument("--noise-only", action="store_true",
                    help="only the noise-seed table (set 0, Gamma fixed), into results/roundtrip_noise.json")
    ap.add_argument("--resume", action="store_true",
                    help="keep the Gamma-fixed rows already in the result file when it was made by this commit")
    args = ap.parse_args(argv)
    sets = SETS[:1] if args.noise_only else SETS[:2] if args.quick else SETS
    presets = ("standard",) if args.quick else ("standard", "precise")
    seeds = 3 if args.quick else args.seeds
    out = dict(
        vsjax_version=vsjax.__version__, commit=source_commit(),
        machine=f"{platform.machine()}, {os.cpu_count()} cores", python=sys.version.split()[0],
        data_photons=args.data_photons, data_seed=11, wavelength_nm=WL, plates=PAPER_PLATES,
        presets={p: dataclasses.asdict(FIT_PRESETS[p]) for p in ("standard", "precise")},
        fixed=[], searched=[], noise=[],
    )
    name = "roundtrip_fixed.json" if args.fixed_only else "roundtrip_noise.json" if args.noise_only else "roundtrip_thin.json" if args.thin else "roundtrip_searched.json" if args.searched_only else "roundtrip.json"
    path = os.path.join(HERE, "results", name)

    def save():
        with open(path, "w") as f:
            json.dump(out, f, indent=1)

    if args.thin:
        thin_rows(args, out, save)
        print(f"\nwrote {path}")
        return

    if not args.searched_only:
        print("## Gamma fixed, noise-free: error % (linearized MC sigma %)")
        print("| set (mu, kappa, g, Gamma) | preset | mu | kappa | g | mean cosine | evaluations | s |")
        print("|---|---|---|---|---|---|---|---|")
    clean = [data(truth, args.data_photons) for truth in (sets[:1] if args.searched_only else sets)]
    # every set at the standard preset before any at the precise one: a run
    # cut short still has the whole standard table
    done = {}
    if args.resume and os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old.get("commit") == out["commit"] and old.get("data_photons") == args.data_photons:
            done = {(json.dumps(r["truth"], sort_keys=True), r["preset"]): r for r in old.get("fixed", [])}
    for preset in () if args.searched_only or args.noise_only else presets:
        for truth, ds in zip(sets, clean):
            row = done.get((json.dumps(truth, sort_keys=True), preset))
            if row is None:
                row = dict(truth=truth, preset=preset, **fixed_gamma(ds, truth, preset))
            out["fixed"].append(row)
            save()
            print(f"| {truth['mu']}, {truth['kappa']}, {truth['g']}, {truth['gamma']} | {preset} | "
                  + " | ".join(f"{pct(row[f'{k}_error'])} ({100 * row[f'{k}_sigma_mc']:.2f})" for k in (*KEYS, "mean_cosine"))
                  + f" | {row['evaluations']} | {row['wall_s']:.0f} |", flush=True)

    if args.fixed_only:
        print(f"\nwrote {path}")
        return

    print("\n## Gamma searched, noise-free, standard preset: error %")
    print("| set | plates | Gamma | interval | determined | chi^2 noise | mean cosine | mu | kappa | g | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for truth, ds in zip(sets[:1], [] if args.noise_only else clean):
        for thin in (False, True):
            d = data(truth, args.data_photons, thin=True) if thin else ds
            row = dict(truth=truth, thin_plate=thin, **searched_gamma(d, truth, "standard"))
            out["searched"].append(row)
            save()
            lo, hi = row["gamma_interval"]
            print(f"| {truth['mu']}, {truth['kappa']}, {truth['g']}, {truth['gamma']} | {'paper + h/mu 2' if thin else 'paper'} | "
                  f"{row['gamma']:.3f} ({pct(row['gamma_error'])}) | [{lo:.2f}, {hi:.2f}] | {row['gamma_determined']} | {row['chi2_noise']:.2f} | "
                  + " | ".join(pct(row[k]) for k in ("mean_cosine_error", "mu_error", "kappa_error", "g_error"))
                  + f" | {row['wall_s']:.0f} |", flush=True)

    if not args.searched_only:
        print(f"\n## The paper's noise (7 %, scale within 3 %), {seeds} seeds, Gamma fixed, standard preset: error %")
        print("| set | | mu | kappa | g | mean cosine |")
        print("|---|---|---|---|---|---|")
    for truth, ds in zip(sets[:1], [] if args.searched_only else clean):
        errs = []
        for seed in range(seeds):
            noisy = add_noise(ds, Noise(rel=0.07, scale_max=0.03, seed=100 + seed))
            errs.append(fixed_gamma(noisy, truth, "standard"))
        table = {}
        for k in ("mu", "kappa", "g", "mean_cosine"):
            e = np.array([r[f"{k}_error"] for r in errs])
            table[k] = dict(mean=float(e.mean()), sd=float(e.std(ddof=1)), worst=float(e[np.argmax(np.abs(e))]),
                            truth_within_spread=bool(e.min() <= 0 <= e.max()))
        sig = {k: float(np.median([r[f"{k}_sigma"] for r in errs])) for k in KEYS}
        out["noise"].append(dict(truth=truth, seeds=seeds, fits=errs, summary=table, median_linearized_sigma=sig))
        save()
        label = f"{truth['mu']}, {truth['kappa']}, {truth['g']}, {truth['gamma']}"
        for stat in ("mean", "sd", "worst"):
            print(f"| {label} | {stat} | " + " | ".join(pct(table[k][stat]) for k in ("mu", "kappa", "g", "mean_cosine")) + " |")
        print(f"| {label} | median linearized sigma | " + " | ".join(f"{100 * sig[k]:.1f}" for k in KEYS) + " | |")
        print(f"| {label} | truth within the spread | " + " | ".join(str(table[k]["truth_within_spread"]) for k in ("mu", "kappa", "g", "mean_cosine")) + " |", flush=True)
    save()
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
