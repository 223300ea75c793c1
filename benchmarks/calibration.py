"""Simulation-based calibration of the posterior (issue 6's acceptance).

Virtual samples are drawn from a fixed prior over (mu, kappa, g, Gamma); each
is measured (integral R and T of three thin plates at the paper's four angles
and the thinnest plate's normal-incidence BTDF, the paper's noise: 7 percent
per point and scale factors up to 1.03), point-fitted as a user would
(`fit_wavelength`, Gamma at the middle of its prior), and sampled with the
same prior (`sample_wavelength`, the quick preset unless --preset), the
thinnest plate's BTDF shape in the likelihood where its h/mu is at most 6
(`--joint-shape auto`, as `vsjax sample` does; results into
calibration_shape.json / .png) or never (`off`: calibration.json / .png).
Per parameter it reports how often the 90 percent credible interval holds the
truth (target 85-95 percent) and the rank of the truth among thinned draws
(uniform if calibrated; histogram in the PNG).

    python benchmarks/calibration.py [--samples 30] [--preset quick] [--out benchmarks/results]

Interrupted runs resume: every finished sample is appended to the JSON.
"""

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

import vsjax
from vsjax._fit import FIT_PRESETS, fit_wavelength
from vsjax._instrument import Goniometer
from vsjax._objective import build_scene
from vsjax._phase import ghg_mean_cosine
from vsjax._posterior import SAMPLE_PRESETS, Prior
from vsjax._sampling import sample_wavelength
from vsjax._sweep import shape_plate_for
from vsjax._synth import Noise, synthesize

PLATES = {"a": 0.3, "b": 0.5, "c": 0.8}
PRIOR = Prior(mu=(0.08, 0.2), kappa=(2e-3, 2e-2), g=(0.5, 0.85), gamma=(1.2, 3.0))
NAMES = ("mu", "kappa", "g", "gamma", "mean_cosine")
# the data are integral R and T; a coarse goniometer keeps the synthesis cheap
COARSE = Goniometer.from_points(np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0), incidence_deg=(0.0, 10.0, 20.0, 30.0, 45.0))


def draw_truth(rng) -> dict:
    lo, hi = PRIOR.bounds()
    x = lo + rng.uniform(size=4) * (hi - lo)
    return dict(mu=float(np.exp(x[0])), g=float(x[1]), gamma=float(x[2]), kappa=float(np.exp(x[3])))


def one(i: int, settings, data_photons: int, joint_shape="auto") -> dict:
    rng = np.random.default_rng([2026, i])
    truth = draw_truth(rng)
    ds = synthesize(truth, [560.0], PLATES, goniometer=COARSE, brdf_incidences=(10.0, 20.0, 30.0, 45.0), btdf_incidences=(0.0,),
                    photons=data_photons, steps=settings.steps, seed=1000 + i, precision="float32",
                    noise=Noise(rel=0.07, scale_max=0.03, seed=i))
    fs = dataclasses.replace(FIT_PRESETS["quick"], steps=settings.steps, seed=i)
    scene = build_scene(ds, 560.0, photons=fs.photons, steps=fs.steps, seed=i, precision="float32")
    mid_gamma = float(np.mean(PRIOR.gamma))
    fit = fit_wavelength(scene, mid_gamma, None, fs)
    start = dict(mu=float(np.clip(fit.mu, *PRIOR.mu)), kappa=float(np.clip(fit.kappa, *PRIOR.kappa)),
                 g=float(np.clip(fit.g, *PRIOR.g)), gamma=mid_gamma)
    s = dataclasses.replace(settings, seed=i)
    scene = build_scene(ds, 560.0, photons=s.photons, steps=s.steps, seed=i, precision=s.precision,
                        shape_plate=shape_plate_for(ds, 560.0, start["mu"], joint_shape))
    post, _, report = sample_wavelength(scene, PRIOR, start, s, check_modes=False)
    p = post.idata.posterior
    truth["mean_cosine"] = float(ghg_mean_cosine(np.float64(truth["g"]), np.float64(truth["gamma"])))
    out = dict(sample=i, truth=truth, status=post.status, shape_plate=None if scene.shape is None else scene.shape.plate, emulator=report["rms"], at_posterior=report["at_posterior"]["rms"])
    for k in NAMES:
        v = p[k].values.ravel()
        thin = v[:: max(1, v.size // 100)][:100]
        lo, hi = np.quantile(v, [0.05, 0.95])
        out[k] = dict(inside90=bool(lo <= truth[k] <= hi), rank=int(np.sum(thin < truth[k])), draws=int(thin.size),
                      median=float(np.median(v)), q05=float(lo), q95=float(hi))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=30)
    ap.add_argument("--preset", choices=sorted(SAMPLE_PRESETS), default="quick")
    ap.add_argument("--data-photons", type=int, default=20_000)
    ap.add_argument("--joint-shape", choices=("auto", "off"), default="auto")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args(argv)
    joint = "auto" if args.joint_shape == "auto" else False
    name = "calibration_shape" if joint else "calibration"
    settings = dataclasses.replace(SAMPLE_PRESETS[args.preset], steps=1000)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"{name}.json")
    doc = dict(prior=PRIOR.to_dict(), plates=PLATES, joint_shape=args.joint_shape, noise=dict(rel=0.07, scale_max=0.03), preset=args.preset,
               settings=dataclasses.asdict(settings), data_photons=args.data_photons, vsjax_version=vsjax.__version__, samples=[])
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if all(old.get(k) == doc[k] for k in ("settings", "prior", "joint_shape", "data_photons")):
            doc = old
    done = {s["sample"] for s in doc["samples"]}
    for i in range(args.samples):
        if i in done:
            continue
        t0 = time.perf_counter()
        r = one(i, settings, args.data_photons, joint)
        r["wall_s"] = time.perf_counter() - t0
        doc["samples"].append(r)
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, path)
        print(f"sample {i}: " + " ".join(f"{k} {'in' if r[k]['inside90'] else 'OUT'}" for k in NAMES)
              + f" ({r['wall_s']:.0f} s, emulator RMS {r['emulator']:.3f})", file=sys.stderr, flush=True)
    rows = doc["samples"][: args.samples]
    print(f"{'parameter':>12} {'in 90 %':>8} {'of':>4}  rank histogram (10 bins)")
    summary = {}
    for k in NAMES:
        inside = sum(r[k]["inside90"] for r in rows)
        ranks = np.array([r[k]["rank"] / max(r[k]["draws"], 1) for r in rows])
        hist = np.histogram(ranks, bins=10, range=(0, 1))[0]
        summary[k] = dict(inside90=inside, samples=len(rows), coverage=inside / max(len(rows), 1), rank_histogram=hist.tolist())
        print(f"{k:>12} {inside:8d} {len(rows):4d}  {hist.tolist()}")
    doc["summary"] = summary
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
    _figure(rows, os.path.join(args.out, f"{name}.png"))


def _figure(rows, path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 2.6), layout="constrained")
    axes = fig.subplots(1, len(NAMES))
    for ax, k in zip(axes, NAMES):
        ranks = [r[k]["rank"] / max(r[k]["draws"], 1) for r in rows]
        ax.hist(ranks, bins=10, range=(0, 1), color="C0")
        ax.axhline(len(rows) / 10, color="k", linestyle="--", linewidth=0.8)
        cov = np.mean([r[k]["inside90"] for r in rows])
        ax.set_title(f"{k}: {100 * cov:.0f} % in 90 % CI")
        ax.set_xlabel("rank of the truth")
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
