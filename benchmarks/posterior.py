"""Posterior benchmark: one wavelength of the bundled virtual PMMA, end to end.

    python benchmarks/posterior.py [--preset standard] [--wavelength 560]

The bundled data at one wavelength (three plates x 10-45 degrees, integral R
and T with the paper's noise, rough faces as generated), a point fit (quick
preset, Gamma at 2.5, the middle of the prior), then `sample_wavelength` with
the preset: the emulator's walks, its check against walks, emcee to an ESS of
`target_ess` per parameter, the emulator at posterior draws, the multimodality
check.  Reports the time of each stage, the log-posterior's throughput
(walkers x calls per second, one compiled call per step), the time to the
target ESS, the intervals against the truth, and the correlations.  Prints a
table and writes benchmarks/results/posterior.json.
"""

import argparse
import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import vsjax
from vsjax._fit import FIT_PRESETS, fit_wavelength
from vsjax._objective import build_scene
from vsjax._posterior import SAMPLE_PRESETS, Likelihood, Prior, _lp_function
from vsjax._sampling import sample_wavelength
from vsjax.data import default_dataset_path
from vsjax.data.make_default import RELIEF_ALPHA

HERE = os.path.dirname(os.path.abspath(__file__))
NAMES = ("mu", "kappa", "g", "gamma", "mean_cosine")


def throughput(emu, like, prior, walkers: int, calls: int = 200) -> float:
    """Walker-evaluations per second of the function emcee calls (`_lp_function`:
    free coordinates in, log posterior out, one compiled call)."""
    lo, hi = prior.bounds()
    rng = np.random.default_rng(0)
    x = (lo + rng.uniform(size=(walkers, 4)) * (hi - lo))[:, prior.free]
    lp = _lp_function(emu, like, prior)
    lp(x)
    t0 = time.perf_counter()
    for _ in range(calls):
        lp(x)
    return walkers * calls / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(SAMPLE_PRESETS), default="standard")
    ap.add_argument("--wavelength", type=float, default=560.0)
    ap.add_argument("--seeds", type=int, default=2, help="runs with seeds 0.. (walks and sampler): how far the posterior moves")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "posterior.json"))
    args = ap.parse_args(argv)
    runs = [run(args, seed) for seed in range(args.seeds)]
    doc = dict(runs[0])
    if len(runs) > 1:
        doc["seed_shift_sd"] = {k: max(abs(r["parameters"][k]["median"] - runs[0]["parameters"][k]["median"]) for r in runs[1:])
                                / runs[0]["parameters"][k]["sd"] for k in NAMES}
        doc["other_seeds"] = [dict(seed=r["seed"], parameters=r["parameters"], status=r["status"], wall_s=r["wall_s"]) for r in runs[1:]]
        print("largest shift of a median between seeds, in posterior sd:", {k: round(v, 2) for k, v in doc["seed_shift_sd"].items()})
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)


def run(args, seed):
    ds = vsjax.read_dataset(default_dataset_path())
    wl = args.wavelength
    face = vsjax.Rough(vsjax.Beckmann(RELIEF_ALPHA))
    truth = {k: float(ds[f"true_{k}"].sel(wavelength_nm=wl)) for k in ("mu", "kappa", "g", "gamma")}
    from vsjax._phase import ghg_mean_cosine

    truth["mean_cosine"] = float(ghg_mean_cosine(jnp.float64(truth["g"]), jnp.float64(truth["gamma"])))
    settings = dataclasses.replace(SAMPLE_PRESETS[args.preset], seed=seed)
    t0 = time.perf_counter()
    fs = FIT_PRESETS["quick"]
    scene = build_scene(ds, wl, photons=fs.photons, steps=fs.steps, seed=0, front=face, back=face)
    fit = fit_wavelength(scene, 2.5, None, fs)
    t_fit = time.perf_counter() - t0
    start = dict(mu=fit.mu, kappa=fit.kappa, g=fit.g, gamma=2.5)
    prior = Prior.around(fit.mu, fit.kappa, fit.g)
    scene = build_scene(ds, wl, photons=settings.photons, steps=settings.steps, seed=settings.seed,
                        precision=settings.precision, front=face, back=face)
    stages = {}
    last = [time.perf_counter()]

    def on_stage(stage, done, total):
        now = time.perf_counter()
        stages[stage] = stages.get(stage, 0.0) + now - last[0]
        last[0] = now

    t1 = time.perf_counter()
    post, emu, report = sample_wavelength(scene, prior, start, settings, on_stage=on_stage, movable=("mu", "kappa", "g"))
    t_sample = time.perf_counter() - t1
    like = Likelihood.of(scene, emu, settings.scale_max)
    rate = throughput(emu, like, prior, settings.walkers)
    rows = {}
    for k in NAMES:
        s = post.summary[k]
        rows[k] = dict(truth=truth[k], median=s["median"], sd=s["sd"], q05=s["q05"], q95=s["q95"], inside90=bool(s["q05"] <= truth[k] <= s["q95"]),
                       r_hat=s["r_hat"], ess=s["ess"], tau=s["tau"], verdict=s.get("verdict"))
    doc = dict(
        seed=seed, preset=args.preset, settings=dataclasses.asdict(settings), wavelength_nm=wl, truth=truth,
        point_fit=dict(mu=fit.mu, kappa=fit.kappa, g=fit.g, gamma=2.5, wall_s=t_fit),
        emulator=report, status=post.status, steps=post.steps, acceptance=post.acceptance,
        multimodality=post.multimodality, correlation=post.correlation, parameters=rows,
        wall_s=dict(point_fit=t_fit, emulator_walks=stages.get("emulator"), sample_and_checks=t_sample, total=t_fit + t_sample),
        log_posterior_per_s=rate,
        machine=dict(processor=platform.processor() or platform.machine(), cpus=os.cpu_count(), jax=jax.__version__,
                     vsjax=vsjax.__version__, date=time.strftime("%Y-%m-%d")),
    )
    print(f"seed {seed}: {wl:g} nm, preset {args.preset}: {post.status}; {post.steps} steps x {settings.walkers} walkers")
    print(f"point fit {t_fit:.0f} s; emulator walks {stages.get('emulator', 0):.0f} s; sampling and checks "
          f"{t_sample - stages.get('emulator', 0):.0f} s; total {t_fit + t_sample:.0f} s")
    print(f"emulator vs walks: RMS {report['rms']:.3f} (box), {report['at_posterior']['rms']:.3f} (posterior draws); "
          f"log posterior {rate:.3g} walker-evaluations/s")
    print(f"{'':>12} {'truth':>9} {'median':>9} {'q05':>9} {'q95':>9} {'in':>3} {'r_hat':>6} {'ess':>6}  verdict")
    for k, r in rows.items():
        print(f"{k:>12} {r['truth']:9.4g} {r['median']:9.4g} {r['q05']:9.4g} {r['q95']:9.4g} {'y' if r['inside90'] else 'n':>3} "
              f"{r['r_hat']:6.3f} {r['ess']:6.0f}  {r['verdict'] or ''}")
    print(post.multimodality.get("verdict", ""))
    print("correlations", post.correlation["names"])
    print(np.round(np.array(post.correlation["matrix"]), 2))
    return doc


if __name__ == "__main__":
    main()
