"""Speed against accuracy, measured: what photons, steps, precision and the
presets buy, on the paper's plates.  Prints tables, writes
benchmarks/results/tradeoff.json and tradeoff.png.

    python benchmarks/tradeoff.py            # full grid (about 40 minutes on 2 cores)
    python benchmarks/tradeoff.py --quick    # reduced grid (under 10 minutes)

1. Standard error against photons: the spread of R and T over independent
   streams (not the reported standard error, which is 1/sqrt(N) by
   construction) for N over two (full: three) decades, its log-log slope, and
   its ratio to the reported standard error.
2. Truncation bias against the step cap: R and T with the same seed (common
   random numbers, so the difference is the truncation alone) against a cap
   16 times larger, in standard errors, for the thickest plate.
3. float32 against float64: the same seed over a grid of optical thickness,
   g, kappa and incidence; the largest difference in standard errors, and the
   speed ratio.
4. Presets: point fits (Gamma fixed at the truth) of virtual samples of known
   truth, integral R and T of the three plates at 10-45 degrees from noise-free
   data (4e5 photons, another seed); per preset the median and worst relative
   error of mu, kappa, g and the mean cosine, and the wall time per wavelength;
   the posterior's 90 percent width per sampling preset; a Pareto plot.
5. The auto preset on the bundled dataset: the photons and step cap it picks,
   and the model's spread over seeds against its target.
"""

import argparse
import dataclasses
import json
import math
import os
import platform
import time

import jax
import numpy as np

import vsjax
from vsjax._fit import AUTO_FRACTION, FIT_PRESETS, auto_settings, evaluate, fit_wavelength
from vsjax._objective import build_scene
from vsjax._phase import ghg_mean_cosine
from vsjax._posterior import SAMPLE_PRESETS, Prior
from vsjax._sampling import sample_wavelength
from vsjax._synth import PAPER_PLATES, synthesize
from vsjax.data import default_dataset_path
from vsjax.data.make_default import RELIEF_ALPHA

jax.config.update("jax_enable_x64", True)  # float64 available for section 3

HERE = os.path.dirname(os.path.abspath(__file__))
N_HOST = 1.495
PMMA = dict(mu=0.155, kappa=0.001, g=0.75)  # the paper's plate: h/mu 10, 12.8, 20.3
SETS = [  # virtual samples (as benchmarks/roundtrip.py)
    dict(mu=0.125, kappa=1.5e-3, g=0.70, gamma=2.4),
    dict(mu=0.08, kappa=3e-4, g=0.80, gamma=2.0),
    dict(mu=0.15, kappa=5e-3, g=0.60, gamma=3.0),
    dict(mu=0.10, kappa=1e-2, g=0.75, gamma=1.5),
]
KEYS = ("mu", "kappa", "g", "mean_cosine")
DERIVED = ("mu_a", "l_tr")


def plate_cases(incidence=0.0):
    return [dict(thickness=h, n=N_HOST, incidence=incidence, **PMMA) for h in PAPER_PLATES.values()]


def stderr_vs_photons(counts, streams):
    """Spread of R, T over `streams` independent streams per photon count."""
    cases = plate_cases()
    rows = []
    for N in counts:
        est = vsjax.forward_batch(cases * streams, photons=N, steps=4000, precision="float32",
                                  streams=list(range(len(cases) * streams)))
        for i, h in enumerate(PAPER_PLATES.values()):
            mine = est[i::len(cases)]
            for key in ("R", "T"):
                vals = np.array([float(getattr(e, key)) for e in mine])
                reported = float(np.mean([float(getattr(e, f"{key}_stderr")) for e in mine]))
                rows.append(dict(thickness=h, quantity=key, photons=N, spread=float(np.std(vals, ddof=1)),
                                 reported=reported, mean=float(vals.mean())))
    fits = {}
    for h in PAPER_PLATES.values():
        for key in ("R", "T"):
            r = [x for x in rows if x["thickness"] == h and x["quantity"] == key]
            slope = np.polyfit(np.log([x["photons"] for x in r]), np.log([x["spread"] for x in r]), 1)[0]
            ratio = [x["spread"] / x["reported"] for x in r]
            fits[f"{h:g}:{key}"] = dict(slope=float(slope), spread_over_reported=ratio)
    print(f"{'plate':>6} {'':2} " + " ".join(f"N={N:<9g}" for N in counts) + "  slope  (1/sqrt(N): -0.5)")
    for name, f in fits.items():
        h, key = name.split(":")
        spreads = [x["spread"] for x in rows if f"{x['thickness']:g}" == h and x["quantity"] == key]
        print(f"{h:>6} {key:2} " + " ".join(f"{s:<11.3g}" for s in spreads) + f"  {f['slope']:+.3f}   spread/reported "
              + " ".join(f"{q:.2f}" for q in f["spread_over_reported"]))
    worst = max(abs(f["slope"] / -0.5 - 1) for f in fits.values())
    print(f"worst slope off -1/2 by {100 * worst:.1f} percent (the acceptance: 20 percent; the spread of "
          f"{streams} streams is itself uncertain by ~{100 / math.sqrt(2 * (streams - 1)):.0f} percent per point)")
    return dict(rows=rows, fits=fits, worst_slope_deviation=worst, streams=streams)


def bias_vs_steps(caps, photons):
    """The thickest plate: R, T at each cap minus those at 16 x the largest, same seed."""
    case = [plate_cases()[-1]]
    ref = vsjax.forward_batch(case, photons=photons, steps=16 * max(caps), precision="float64")[0]
    rows = []
    print(f"{'cap':>6} {'steps/ph':>8} {'residual':>9} {'dR/se':>7} {'dT/se':>7}")
    for cap in caps:
        e = vsjax.forward_batch(case, photons=photons, steps=cap, precision="float64")[0]
        row = dict(step_cap=cap, residual=float(e.residual), steps_per_photon=float(e.steps_per_photon))
        for key in ("R", "T"):
            row[f"{key}_bias_in_se"] = (float(getattr(e, key)) - float(getattr(ref, key))) / float(getattr(ref, f"{key}_stderr"))
        rows.append(row)
        print(f"{cap:>6} {row['steps_per_photon']:8.1f} {row['residual']:9.2e} {row['R_bias_in_se']:7.2f} {row['T_bias_in_se']:7.2f}")
    return dict(thickness=case[0]["thickness"], photons=photons, reference_cap=16 * max(caps), rows=rows)


def precision_grid(taus, gs, kappas, incidences, photons):
    cases = [dict(thickness=t, n=N_HOST, mu=1.0, kappa=k, g=g, incidence=a)
             for t in taus for g in gs for k in kappas for a in incidences]
    out, times = {}, {}
    for p in ("float32", "float64"):
        vsjax.forward_batch(cases[:1], photons=photons, steps=4000, precision=p)  # compile
        t0 = time.perf_counter()
        out[p] = vsjax.forward_batch(cases, photons=photons, steps=4000, precision=p)
        jax.block_until_ready([e.R for e in out[p]])
        times[p] = time.perf_counter() - t0
    z = []
    for c, a, b in zip(cases, out["float32"], out["float64"]):
        for key in ("R", "T"):
            z.append(dict(case=c, quantity=key, diff_in_se=(float(getattr(a, key)) - float(getattr(b, key)))
                          / max(float(getattr(b, f"{key}_stderr")), 1e-300)))
    worst = max(z, key=lambda r: abs(r["diff_in_se"]))
    ratio = times["float64"] / times["float32"]
    within = sum(abs(r["diff_in_se"]) <= 1 for r in z)
    print(f"{len(cases)} cases x (R, T), {photons} photons: largest |f32 - f64| = {abs(worst['diff_in_se']):.3f} se "
          f"({worst['quantity']} at {worst['case']}); {within}/{len(z)} within 1 se; float64 takes {ratio:.2f}x as long")
    return dict(cases=len(cases), photons=photons, diffs=z, largest_in_se=abs(worst["diff_in_se"]), worst=worst,
                within_1_se=within, wall_s=times, float64_over_float32=ratio)


def preset_fits(sets, presets, data_photons):
    rows = []
    for i, truth in enumerate(sets):
        ds = synthesize(truth, [560.0], PAPER_PLATES, photons=data_photons, steps=6000, seed=11 + i,
                         brdf_incidences=(10.0, 20.0, 30.0, 45.0), btdf_incidences=())
        mc_true = float(ghg_mean_cosine(np.float64(truth["g"]), np.float64(truth["gamma"])))
        for name in presets:
            s = FIT_PRESETS[name]
            t0 = time.perf_counter()
            scene = build_scene(ds, 560.0, photons=s.photons, steps=s.steps, gamma_fixed_hg=truth["gamma"] == 1.5)
            fit = fit_wavelength(scene, truth["gamma"], None, s)
            wall = time.perf_counter() - t0
            err = {k: getattr(fit, k) / truth[k] - 1 for k in KEYS[:3]}
            err["mean_cosine"] = fit.mean_cosine / mc_true - 1
            # what thick plates pin: the absorption coefficient kappa/mu and the
            # transport mean free path mu/(1 - <cos>)
            err["mu_a"] = (fit.kappa / fit.mu) / (truth["kappa"] / truth["mu"]) - 1
            err["l_tr"] = (fit.mu / (1 - fit.mean_cosine)) / (truth["mu"] / (1 - mc_true)) - 1
            rows.append(dict(set=i, truth=truth, preset=name, wall_s=wall, status=fit.status, errors=err,
                             sigma_mc={k: fit.uncertainty[f"{k}_mc"] / (truth[k] if k != "mean_cosine" else mc_true) for k in KEYS}))
            print(f"set {i} {name:9} {wall:6.0f} s  " + "  ".join(f"{k} {100 * v:+6.2f}%" for k, v in err.items()))
    summary = {}
    for name in presets:
        r = [x for x in rows if x["preset"] == name]
        summary[name] = dict(
            wall_s_median=float(np.median([x["wall_s"] for x in r])),
            **{f"{k}_median_abs": float(np.median([abs(x["errors"][k]) for x in r])) for k in KEYS + DERIVED},
            **{f"{k}_worst_abs": float(np.max([abs(x["errors"][k]) for x in r])) for k in KEYS + DERIVED},
        )
    print(f"{'preset':9} {'s/wl':>6} " + " ".join(f"{k + ' med/worst %':>22}" for k in KEYS + DERIVED))
    for name, s in summary.items():
        print(f"{name:9} {s['wall_s_median']:6.0f} " + " ".join(
            f"{100 * s[k + '_median_abs']:10.2f} /{100 * s[k + '_worst_abs']:9.2f}" for k in KEYS + DERIVED))
    return dict(rows=rows, summary=summary, data_photons=data_photons)


def auto_on_bundled(seeds, fit):
    """The auto preset on the bundled PMMA at 560 nm (rough faces as generated,
    Gamma 2.4): the resolved photons and step cap, then the spread of every
    modelled R and T over `seeds` other seeds at those photons, against the
    target (AUTO_FRACTION of the data's uncertainty); with `fit`, the fit's
    wall time at the resolved settings."""
    ds = vsjax.read_dataset(default_dataset_path())
    face = vsjax.Rough(vsjax.Beckmann(RELIEF_ALPHA))
    gamma, wl = 2.4, 560.0
    start = {k: float(ds[f"true_{k}"].sel(wavelength_nm=wl)) for k in ("mu", "kappa", "g")}
    make = lambda photons, steps, seed=0: build_scene(ds, wl, photons=photons, steps=steps, seed=seed, front=face, back=face)
    t0 = time.perf_counter()
    settings, report = auto_settings(make, gamma, start)
    t_resolve = time.perf_counter() - t0
    values = []
    for seed in range(1, seeds + 1):
        _, R, T, *_ = evaluate(make(settings.photons, settings.steps, seed), start["mu"], start["kappa"], start["g"], gamma,
                               settings.photons)
        values.append(np.concatenate([np.asarray(R, float), np.asarray(T, float)]))
    values = np.array(values)
    u = np.asarray(report["relative_uncertainty"])
    ratio = values.std(0, ddof=1) / (AUTO_FRACTION * u * values.mean(0))
    out = dict(settings=dataclasses.asdict(settings), resolve_s=t_resolve, seeds=seeds, pilot=report,
               spread_over_target=ratio.tolist(), pooled=float(np.mean(ratio**2)),
               pooled_limit=float(1 + 2 * math.sqrt(2 / ((values.shape[1] // 2) * (seeds - 1)))))
    print(f"auto at 560 nm: {settings.photons} photons, step cap {settings.steps} (resolved in {t_resolve:.0f} s); "
          f"spread/target over {seeds} seeds: max {ratio.max():.2f}, pooled rms {math.sqrt(out['pooled']):.2f} "
          f"(1 = the target; 2-sigma limit of the pooled mean square {out['pooled_limit']:.2f})")
    if fit:
        scene = make(settings.photons, settings.steps)
        t0 = time.perf_counter()
        f = fit_wavelength(scene, gamma, start, settings)
        out["fit"] = dict(wall_s=time.perf_counter() - t0, status=f.status, mu=f.mu, kappa=f.kappa, g=f.g,
                          truth=start)
        print(f"auto fit at 560 nm: {out['fit']['wall_s']:.0f} s, {f.status}")
    return out


def posterior_widths(truth, presets, data_photons):
    ds = synthesize(truth, [560.0], PAPER_PLATES, photons=data_photons, steps=6000, seed=11,
                    brdf_incidences=(10.0, 20.0, 30.0, 45.0), btdf_incidences=())
    out = {}
    for name in presets:
        settings = SAMPLE_PRESETS[name]
        t0 = time.perf_counter()
        scene = build_scene(ds, 560.0, photons=settings.photons, steps=settings.steps, precision=settings.precision)
        start = dict(truth)
        post, _, _ = sample_wavelength(scene, Prior.around(truth["mu"], truth["kappa"], truth["g"]), start, settings,
                                       check_modes=False)
        wall = time.perf_counter() - t0
        widths = {k: (post.summary[k]["q95"] - post.summary[k]["q05"]) / post.summary[k]["median"] for k in KEYS}
        out[name] = dict(wall_s=wall, status=post.status, steps=post.steps, width90_relative=widths,
                         truth_inside90={k: bool(post.summary[k]["q05"] <= (truth[k] if k != "mean_cosine" else
                                         float(ghg_mean_cosine(np.float64(truth["g"]), np.float64(truth["gamma"]))))
                                         <= post.summary[k]["q95"]) for k in KEYS})
        print(f"posterior {name:9} {wall:6.0f} s  {post.status[:40]:40} 90% widths " +
              "  ".join(f"{k} {100 * v:.1f}%" for k, v in widths.items()))
    return out


PARETO = (("mu", "o"), ("g", "^"), ("mean_cosine", "s"), ("mu_a", "v"), ("l_tr", "D"))


def figure(doc, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(10, 8))
    a = ax[0, 0]
    rows = doc["stderr_vs_photons"]["rows"]
    for h in PAPER_PLATES.values():
        for key, m in (("R", "o"), ("T", "s")):
            r = [x for x in rows if x["thickness"] == h and x["quantity"] == key]
            a.loglog([x["photons"] for x in r], [x["spread"] for x in r], m, label=f"{key}, h = {h:g} mm")
    N = np.array(sorted({x["photons"] for x in rows}), float)
    a.loglog(N, rows[0]["reported"] * np.sqrt(rows[0]["photons"] / N), "k--", label="1/sqrt(N)")
    a.set(xlabel="photons", ylabel="spread over streams", title="standard error against photons")
    a.legend(fontsize=7)
    a = ax[0, 1]
    b = doc["bias_vs_steps"]["rows"]
    for key in ("R", "T"):
        a.semilogx([x["step_cap"] for x in b], [x[f"{key}_bias_in_se"] for x in b], "o-", label=key)
    a.axhline(0, color="k", lw=0.5)
    a.set_xticks([x["step_cap"] for x in b], [str(x["step_cap"]) for x in b])
    a.minorticks_off()
    a.set(xlabel="step cap", ylabel="bias / standard error", title=f"truncation, h = {doc['bias_vs_steps']['thickness']:g} mm")
    a.legend()
    a = ax[1, 0]
    a.hist([x["diff_in_se"] for x in doc["precision"]["diffs"]], bins=30)
    a.set(xlabel="(float32 - float64) / standard error", ylabel="cases",
          title=f"float32 against float64 (float64 {doc['precision']['float64_over_float32']:.2f}x slower)")
    a = ax[1, 1]
    for name, s in doc["presets"]["summary"].items():
        for i, (k, m) in enumerate(PARETO):
            a.loglog(s["wall_s_median"], 100 * max(s[f"{k}_median_abs"], 1e-4), m, color=f"C{i}")
        a.annotate(name, (s["wall_s_median"], 100 * max(s["mean_cosine_median_abs"], 1e-4)), fontsize=8)
    for i, (k, m) in enumerate(PARETO):
        a.plot([], [], m, color=f"C{i}", label=k)
    a.set(xlabel="wall time per wavelength, s", ylabel="median |error|, %", title="presets: error against time")
    a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced grid (under 10 minutes on 2 cores)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "tradeoff.json"))
    ap.add_argument("--figure-only", action="store_true", help="redraw the PNG from an existing JSON")
    args = ap.parse_args(argv)
    png = os.path.splitext(args.out)[0] + ".png"
    if args.figure_only:
        with open(args.out) as f:
            figure(json.load(f), png)
        print(f"wrote {png}")
        return
    t_start = time.perf_counter()
    q = args.quick
    doc = dict(benchmark="tradeoff", vsjax_version=vsjax.__version__, jax_version=jax.__version__, quick=q,
               machine=dict(processor=platform.processor() or platform.machine(), cpus=os.cpu_count()),
               date=time.strftime("%Y-%m-%d"))
    print("== 1. standard error against photons (PMMA plates, normal incidence, float32)")
    doc["stderr_vs_photons"] = stderr_vs_photons((1_000, 10_000, 100_000) if q else (1_000, 10_000, 100_000, 1_000_000),
                                                 16 if q else 24)
    print("== 2. truncation bias against the step cap (float64, same seed)")
    doc["bias_vs_steps"] = bias_vs_steps((25, 50, 100, 200, 400) if q else (25, 50, 100, 200, 400, 800, 1600),
                                         20_000 if q else 100_000)
    print("== 3. float32 against float64 (same seed)")
    doc["precision"] = precision_grid((1.0, 10.0, 40.0) if q else (0.5, 2.0, 10.0, 20.0, 40.0),
                                      (0.0, 0.75, 0.9) if q else (-0.3, 0.0, 0.5, 0.75, 0.9),
                                      (0.0, 1e-3) if q else (0.0, 1e-3, 0.05), (0.0, 45.0) if q else (0.0, 30.0, 60.0),
                                      20_000 if q else 100_000)
    print("== 4. presets: point fits of virtual samples (Gamma fixed at the truth)")
    doc["presets"] = preset_fits(SETS[:3] if q else SETS, ("quick", "standard") if q else ("quick", "standard", "precise"),
                                 200_000 if q else 400_000)
    print("== 5. the auto preset on the bundled PMMA (560 nm)")
    doc["auto"] = auto_on_bundled(8 if q else 16, fit=not q)
    print("== posterior width per sampling preset (set 0)")
    doc["posterior"] = posterior_widths(SETS[0], ("quick",) if q else ("quick", "standard"), 200_000 if q else 400_000)
    doc["wall_s"] = time.perf_counter() - t_start
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1, default=float)
    figure(doc, png)
    print(f"wrote {args.out} and {png} in {doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
