"""Fit benchmark: wall time, evaluations and errors of the point-fit methods.

    python benchmarks/fit.py            # thin-plate comparison + the bundled 560 nm
    python benchmarks/fit.py --quick    # the thin-plate comparison only

1. Methods on one wavelength of a virtual sample of three thin plates (h/mu 2-5,
   smooth faces, Gamma fixed at its true 1.5, integral R and T made with 4e4
   photons and another seed): Gauss-Newton (kappa profiled), Nelder-Mead with
   kappa profiled, the paper's 3-D Nelder-Mead.  Errors against the truth and
   the linearized MC standard deviations.
2. The bundled virtual PMMA at 560 nm (three thick plates x 10-45 deg, rough
   faces as generated, Gamma fixed at 2.4), the default method at the quick and
   standard presets; then 570 nm warm-started from that fit as the sweep does
   (anchored: g held unless the data say otherwise) and, for comparison, as a
   plain warm start.

Wall times include compilation (a few seconds per method).  Prints a table and
writes benchmarks/results/fit.json.
"""

import argparse
import json
import os
import platform
import sys
import time

import jax

import vsjax
from vsjax._fit import FIT_PRESETS, FitSettings, fit_wavelength
from vsjax._objective import build_scene
from vsjax._synth import synthesize
from vsjax.data import default_dataset_path
from vsjax.data.make_default import RELIEF_ALPHA

HERE = os.path.dirname(os.path.abspath(__file__))
TRUTH = dict(mu=0.1, kappa=0.01, g=0.7, gamma=1.5)


def thin_plates():
    ds = synthesize(TRUTH, [560.0], {"a": 0.2, "b": 0.3, "c": 0.5}, brdf_incidences=(10.0, 20.0, 30.0, 45.0),
                    btdf_incidences=(0.0,), photons=40_000, steps=400, seed=1)
    rows = []
    for method in ("gauss-newton", "profile", "nelder-mead"):
        settings = FitSettings(photons=8000, photons_start=2000, steps=400, restarts=1, rtol=2e-3, method=method)
        scene = build_scene(ds, 560.0, photons=settings.photons, steps=400, gamma_fixed_hg=True)
        t0 = time.perf_counter()
        fit = fit_wavelength(scene, 1.5, None, settings)
        rows.append(dict(
            case="thin plates, 8e3 photons", method=method, wall_s=time.perf_counter() - t0, evaluations=fit.evaluations,
            **{f"{k}_error": getattr(fit, k) / TRUTH[k] - 1 for k in ("mu", "kappa", "g")},
            **{f"{k}_sigma_mc": fit.uncertainty[f"{k}_mc"] / TRUTH[k] for k in ("mu", "kappa", "g")},
            phi=fit.phi, status=fit.status,
        ))
        print_row(rows[-1])
    return rows


def bundled(presets=("quick", "standard")):
    ds = vsjax.read_dataset(default_dataset_path())
    face = vsjax.Rough(vsjax.Beckmann(RELIEF_ALPHA))
    rows = []

    def run(name, wl, start=None, **kw):
        s = FIT_PRESETS[name]
        truth = {k: float(ds[f"true_{k}"].sel(wavelength_nm=wl)) for k in ("mu", "kappa", "g")}
        scene = build_scene(ds, wl, photons=s.photons, steps=s.steps, front=face, back=face, precision=s.precision)
        t0 = time.perf_counter()
        fit = fit_wavelength(scene, 2.4, start, s, **kw)
        how = "" if start is None else ", from the 560 nm fit, " + ("anchored" if kw.get("anchored") else "plain warm start")
        rows.append(dict(
            case=f"bundled PMMA {wl:g} nm, {name}{how}", method=s.method, wall_s=time.perf_counter() - t0,
            evaluations=fit.evaluations, **{f"{k}_error": getattr(fit, k) / truth[k] - 1 for k in truth},
            **{f"{k}_sigma_mc": fit.uncertainty[f"{k}_mc"] / truth[k] for k in truth},
            **{f"{k}_sigma": fit.uncertainty[k] / truth[k] for k in truth}, phi=fit.phi, status=fit.status,
        ))
        print_row(rows[-1])
        return fit

    for name in presets:
        fit = run(name, 560.0)
        start = dict(mu=fit.mu, kappa=fit.kappa, g=fit.g)
        run(name, 570.0, start, anchored=True)
        run(name, 570.0, start, warm=True)
    return rows


def print_row(r):
    print(f"| {r['case']} | {r['method']} | {r['wall_s']:.0f} | {r['evaluations']} | "
          f"{100 * r['mu_error']:+.1f} ({100 * r['mu_sigma_mc']:.1f}) | {100 * r['kappa_error']:+.1f} ({100 * r['kappa_sigma_mc']:.1f}) | "
          f"{100 * r['g_error']:+.1f} ({100 * r['g_sigma_mc']:.1f}) | {r['status']} |", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "fit.json"))
    args = parser.parse_args()
    print("| case | method | wall s | evaluations | mu error % (MC sigma) | kappa error % | g error % | status |")
    print("|---|---|---|---|---|---|---|---|")
    rows = thin_plates()
    if not args.quick:
        rows += bundled()
    meta = dict(vsjax_version=vsjax.__version__, jax_version=jax.__version__, machine=platform.processor() or platform.machine(),
                cores=os.cpu_count(), date=time.strftime("%Y-%m-%d"))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(dict(meta=meta, rows=rows, devices=[str(d) for d in jax.devices()]), f, indent=1)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
