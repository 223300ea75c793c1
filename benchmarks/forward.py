"""Forward-engine benchmark: throughput, compile time, memory, step caps, the
paper's 12 configurations, and the comparison with MCML.  Prints tables and
writes benchmarks/results/forward.json.

    python benchmarks/forward.py            # full (about 5 minutes on 2 cores)
    python benchmarks/forward.py --quick    # reduced grid (about 1 minute)
    python benchmarks/forward.py --variants # only the scene-variant table
    python benchmarks/forward.py --tails    # only the tail-phase table (about 3 minutes)
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/forward.py --devices
                                            # photons shared out across devices

Timings are wall-clock on this machine after compilation (the best of two
runs); compile time is the first call minus a run.  Peak memory is the process's
peak resident set so far (VmHWM), so read it down the table: it stays flat as the
photon count grows because memory is bounded by the lane count.
"""

import argparse
import json
import math
import os
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import vsjax
from vsjax import _estimate
from vsjax._walk import Walk, walk

# the MCML figures from the foundation issue (C, gcc -O3, one core of this machine)
MCML_PHOTONS_PER_S = 1.5e5
MCML_CORE_S_FOR_1E3 = 1.7

PLATE = dict(tau=10.0, n=1.495, kappa=0.001, g=0.75)  # h = 1.55 mm, h/mu = 10
PAPER_PLATES_MM = (1.55, 1.98, 3.15)
PAPER_MU_MM = 0.155
PAPER_ANGLES = (10.0, 20.0, 30.0, 45.0)


def peak_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    return float("nan")


def timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = math.inf
    for _ in range(2):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return out, max(first - best, 0.0), best


def plate_args(precision, tau=PLATE["tau"], nu=1.0, g=PLATE["g"]):
    d = jnp.float32 if precision == "float32" else jnp.float64
    return (jnp.asarray(tau, d), jnp.asarray(PLATE["n"], d), jnp.asarray(nu, d),
            vsjax.HenyeyGreenstein(jnp.asarray(g, d)), jax.random.key(0), jnp.asarray(PLATE["kappa"], d))


def throughput(photon_counts, step_caps):
    rows = []
    for precision in ("float32", "float64"):
        for steps in step_caps:
            for photons in photon_counts:
                config = Walk(n_photons=photons, n_steps=steps, precision=precision)
                tally, compile_s, run_s = timed(eqx.filter_jit(walk), config, *plate_args(precision))
                est = _estimate.integrals(tally, PLATE["kappa"])
                steps_total = float(tally.steps)
                rows.append(dict(
                    precision=precision, photons=photons, step_cap=steps, compile_s=compile_s, run_s=run_s,
                    photon_steps_per_s=steps_total / run_s, photons_per_s=photons / run_s,
                    steps_per_photon=steps_total / photons, R=float(est["R"]), R_stderr=float(est["R_stderr"]),
                    residual=float(est["residual"]), peak_rss_mb=peak_rss_mb(),
                ))
                r = rows[-1]
                print(f"{precision:8} {photons:>9} {steps:>6} {compile_s:8.2f} {run_s:8.3f} "
                      f"{r['photon_steps_per_s']:10.3g} {r['photons_per_s']:10.3g} {r['steps_per_photon']:7.1f} "
                      f"{r['peak_rss_mb']:8.0f}")
    return rows


def mcml_comparison(rows):
    """Core-seconds to reach stderr 1e-3 on R of the plate, from the 1e6 runs."""
    out = []
    for precision in ("float32", "float64"):
        big = max((r for r in rows if r["precision"] == precision), key=lambda r: (r["photons"], -r["step_cap"]))
        sd = big["R_stderr"] * math.sqrt(big["photons"] - 1)
        photons_needed = (sd / 1e-3) ** 2
        wall = photons_needed / big["photons_per_s"]
        cores = os.cpu_count() or 1
        core_s = wall * cores
        out.append(dict(precision=precision, per_photon_sd=sd, photons_needed=photons_needed, wall_s=wall,
                        core_s=core_s, mcml_core_s=MCML_CORE_S_FOR_1E3, speedup_per_core=MCML_CORE_S_FOR_1E3 / core_s,
                        R=big["R"], R_stderr=big["R_stderr"]))
        o = out[-1]
        print(f"{precision:8} sd/photon {sd:.3f}  photons {photons_needed:9.3g}  wall {wall:6.3f} s  "
              f"core-s {core_s:6.3f}  MCML/vsjax per core {o['speedup_per_core']:5.2f}")
    return out


def residual_vs_steps(step_caps, taus, photons):
    rows = []
    for steps in step_caps:
        config = Walk(n_photons=photons, n_steps=steps)
        k = len(taus)
        tally = _estimate._jit_walk_batch(config, jnp.asarray(taus), jnp.full(k, PLATE["n"]), jnp.ones(k),
                      vsjax.HenyeyGreenstein(jnp.full(k, PLATE["g"])), jax.random.split(jax.random.key(0), k), jnp.full(k, PLATE["kappa"]))
        for i, tau in enumerate(taus):
            t = jax.tree_util.tree_map(lambda x: x[i], tally)
            est = _estimate.integrals(t, PLATE["kappa"])
            rows.append(dict(tau=tau, step_cap=steps, residual=float(est["residual"]),
                             steps_per_photon=float(t.steps) / photons))
    print("step cap " + " ".join(f"tau={t:>5g}" for t in taus))
    for steps in step_caps:
        vals = [r["residual"] for r in rows if r["step_cap"] == steps]
        print(f"{steps:>8} " + " ".join(f"{v:9.2e}" for v in vals))
    needed = {}
    for tau in taus:
        ok = [r["step_cap"] for r in rows if r["tau"] == tau and r["residual"] < 1e-3]
        needed[str(tau)] = min(ok) if ok else None
    print("smallest step cap with residual < 1e-3:", needed)
    return rows, needed


def paper_configurations(precision, target=0.003, gamma=1.5):
    """All 12 (plate, angle) R and T at `target` relative standard error."""
    cases = [dict(thickness=h, n=PLATE["n"], mu=PAPER_MU_MM, kappa=PLATE["kappa"], g=PLATE["g"], gamma=gamma,
                  incidence=a) for h in PAPER_PLATES_MM for a in PAPER_ANGLES]
    # a pilot run sets each configuration's photon count (10 % margin)
    pilot = vsjax.forward_batch(cases, photons=20_000, steps=4000, precision=precision)
    photons = []
    for e in pilot:
        need = max((float(getattr(e, f"{k}_stderr")) * math.sqrt(20_000) / (target * float(getattr(e, k)))) ** 2
                   for k in ("R", "T"))
        photons.append(int(math.ceil(1.1 * need / 1000) * 1000))
    fn = lambda: vsjax.forward_batch(cases, photons=photons, steps=4000, precision=precision)
    t0 = time.perf_counter()
    jax.block_until_ready([e.R for e in fn()])
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    est = fn()
    jax.block_until_ready([e.R for e in est])
    run = time.perf_counter() - t0
    worst = max(max(float(e.R_stderr / e.R), float(e.T_stderr / e.T)) for e in est)
    print(f"{precision:8} gamma {gamma}: {sum(photons)} photons in all ({min(photons)}-{max(photons)}), run {run:.2f} s, "
          f"compile {max(first - run, 0):.2f} s, worst relative stderr {worst:.4f}")
    return dict(precision=precision, gamma=gamma, photons_per_configuration=photons, photons_total=sum(photons), run_s=run,
                compile_s=max(first - run, 0), worst_relative_stderr=worst,
                steps_per_photon=float(np.mean([float(e.steps_per_photon) for e in est])))


def scene_variants(photons=200_000):
    """Throughput of each scene structure on the PMMA plate (float32, 30 deg)."""
    plate = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75, incidence=30.0)
    variants = {
        "smooth, HG": dict(),
        "smooth, GHG": dict(gamma=2.4),
        "smooth, HG, angular": dict(grid=vsjax.AngularGrid()),
        "GGX 0.1 faces, HG": dict(front=vsjax.Rough(vsjax.GGX(0.1)), back=vsjax.Rough(vsjax.GGX(0.1))),
        "Beckmann 0.1 faces, HG": dict(front=vsjax.Rough(vsjax.Beckmann(0.1)), back=vsjax.Rough(vsjax.Beckmann(0.1))),
        "GGX 0.1 faces, HG, angular": dict(front=vsjax.Rough(vsjax.GGX(0.1)), back=vsjax.Rough(vsjax.GGX(0.1)),
                                           grid=vsjax.AngularGrid()),
    }
    rows = []
    for name, extra in variants.items():
        run = lambda: vsjax.forward(**plate, photons=photons, steps=4000, precision="float32", **extra)
        t0 = time.perf_counter()
        jax.block_until_ready(run().R)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        e = run()
        jax.block_until_ready(e.R)
        dt = time.perf_counter() - t0
        steps = float(e.steps_per_photon) * photons
        rows.append(dict(scene=name, compile_s=max(first - dt, 0), run_s=dt, photon_steps_per_s=steps / dt,
                         steps_per_photon=float(e.steps_per_photon), R=float(e.R), T=float(e.T)))
        print(f"{name:28} compile {rows[-1]['compile_s']:5.2f} s  run {dt:6.3f} s  "
              f"{rows[-1]['photon_steps_per_s']:9.3g} photon-steps/s  {float(e.steps_per_photon):6.1f} steps/photon")
    return rows


def tail_phases(photon_counts=(5_000, 20_000), settings=(32, 128, 512, 0)):
    """Compile and walk time of the paper's 12 configurations (Beckmann 0.05
    faces, Gamma 2.4, float32, the bundled PMMA's mean free path) for each
    `Walk.tail_lanes`: the tail phases cost compile time once and save walk
    time on every call."""
    face = vsjax.Rough(vsjax.Beckmann(0.05))
    cases = [dict(thickness=h, n=1.495, mu=0.125, kappa=0.0015, g=0.89, gamma=2.4, incidence=a)
             for h in PAPER_PLATES_MM for a in PAPER_ANGLES]
    rows = []
    for photons in photon_counts:
        for tail_lanes in settings:
            run = lambda: _estimate.forward_batch(cases, photons=photons, steps=3000, precision="float32", front=face,
                                                  back=face, tail_lanes=tail_lanes)[0].R
            _, compile_s, run_s = timed(run)
            rows.append(dict(photons=photons, tail_lanes=tail_lanes, compile_s=compile_s, run_s=run_s))
            print(f"{photons:8d} photons  tail_lanes {tail_lanes:4d}  compile {compile_s:5.1f} s  walk {run_s:5.2f} s")
    return rows


def device_scaling(photons=1_000_000):
    """The PMMA plate with its photons shared out across 1..D JAX devices (on a
    CPU: XLA_FLAGS=--xla_force_host_platform_device_count=D)."""
    plate = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75, photons=photons, steps=4000, precision="float32")
    rows = []
    for d in range(1, len(jax.devices()) + 1):
        vsjax.forward(**plate, devices=d, seed=1)  # compile
        t0 = time.perf_counter()
        e = vsjax.forward(**plate, devices=d)
        jax.block_until_ready(e.R)
        dt = time.perf_counter() - t0
        rows.append(dict(devices=d, run_s=dt, photons_per_s=photons / dt, R=float(e.R)))
        print(f"{d} devices ({jax.devices()[0].platform}): {dt:.3f} s, {photons / dt:.3g} photons/s, R = {float(e.R):.7f}")
    return rows


def smoothness(photons=50_000):
    """RMS second difference over 21 nearby parameter values, in standard errors."""
    base = dict(thickness=1.55, n=1.495, mu=0.155, kappa=0.001, g=0.75)
    out = {}
    for name, values in (("mu", np.linspace(0.150, 0.160, 21)), ("g", np.linspace(0.74, 0.76, 21)),
                         ("kappa", np.linspace(0.0009, 0.0011, 21))):
        est = vsjax.forward_batch([{**base, name: float(v)} for v in values], photons=photons, steps=4000)
        for key in ("R", "T"):
            d2 = np.diff([float(getattr(e, key)) for e in est], 2)
            out[f"{name}:{key}"] = float(np.sqrt(np.mean(d2**2)) / float(getattr(est[10], f"{key}_stderr")))
    print("RMS second difference / stderr (independent seeds would give 2.45):",
          {k: round(v, 4) for k, v in out.items()})
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="reduced grid")
    parser.add_argument("--out", default=None, help="JSON file (default: benchmarks/results/forward.json, "
                        "or scene_variants.json with --variants)")
    parser.add_argument("--variants", action="store_true", help="only the scene-variant table")
    parser.add_argument("--devices", action="store_true", help="only the device-scaling table (results/devices.json)")
    parser.add_argument("--tails", action="store_true", help="only the tail-phase table (results/tails.json)")
    args = parser.parse_args()
    results = os.path.join(os.path.dirname(__file__), "results")
    if args.tails:
        out = args.out or os.path.join(results, "tails.json")
        rows = tail_phases()
        with open(out, "w") as f:
            json.dump(dict(benchmark="tail_phases", vsjax_version=vsjax.__version__, jax_version=jax.__version__,
                           cpu_model=_cpu_model(), date=time.strftime("%Y-%m-%d"), rows=rows), f, indent=1)
        print(f"wrote {out}")
        return
    if args.devices:
        out = args.out or os.path.join(results, "devices.json")
        rows = device_scaling()
        with open(out, "w") as f:
            json.dump(dict(benchmark="devices", vsjax_version=vsjax.__version__, jax_version=jax.__version__,
                           cpu_model=_cpu_model(), devices=[str(d) for d in jax.devices()],
                           xla_flags=os.environ.get("XLA_FLAGS", ""), date=time.strftime("%Y-%m-%d"), rows=rows), f, indent=1)
        print(f"wrote {out}")
        return
    if args.variants:
        print("== scene variants (float32, PMMA plate at 30 deg): a scene pays only for what it uses")
        out = args.out or os.path.join(results, "scene_variants.json")
        rows = scene_variants()
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with open(out, "w") as f:
            json.dump(dict(benchmark="scene_variants", vsjax_version=vsjax.__version__, jax_version=jax.__version__,
                           cpu_model=_cpu_model(), date=time.strftime("%Y-%m-%d"), rows=rows), f, indent=1)
        print(f"wrote {out}")
        return
    args.out = args.out or os.path.join(results, "forward.json")
    photon_counts = (10_000, 100_000) if args.quick else (10_000, 100_000, 1_000_000)
    step_caps = (2000,) if args.quick else (500, 2000, 8000)

    print("== throughput: plate h/mu = 10, albedo 0.999, g = 0.75, n = 1.495, normal incidence")
    print(f"{'prec':8} {'photons':>9} {'cap':>6} {'compile':>8} {'run s':>8} {'steps/s':>10} {'photons/s':>10} "
          f"{'st/ph':>7} {'peak MB':>8}")
    rows = throughput(photon_counts, step_caps)
    print("== time to stderr 1e-3 on R of that plate, against MCML 1.2.2 (1.7 core-s)")
    mcml = mcml_comparison(rows)
    print("== residual against step cap (kappa = 1e-3, g = 0.75, n = 1.495)")
    resid, needed = residual_vs_steps((250, 500, 1000, 2000, 4000) if not args.quick else (500, 2000),
                                      [10.0, 20.0, 30.0, 40.0], 20_000 if args.quick else 100_000)
    print("== the paper's 12 configurations (3 plates x 10, 20, 30, 45 deg) at 0.3 % relative stderr")
    paper = [paper_configurations(p) for p in ("float32", "float64")]
    paper.append(paper_configurations("float32", gamma=2.4))
    print("== scene variants (float32, PMMA plate at 30 deg): a scene pays only for what it uses")
    variants = scene_variants(50_000 if args.quick else 200_000)
    print("== smoothness of the same-seed estimate")
    smooth = smoothness(20_000 if args.quick else 50_000)

    result = dict(
        benchmark="forward", vsjax_version=vsjax.__version__, jax_version=jax.__version__,
        machine=dict(processor=platform.processor() or platform.machine(), cpus=os.cpu_count(),
                     cpu_model=_cpu_model()),
        date=time.strftime("%Y-%m-%d"), quick=args.quick, throughput=rows, mcml=mcml,
        residual_vs_steps=resid, steps_for_residual_1e3=needed, paper_configurations=paper, smoothness=smooth,
        scene_variants=variants,
    )
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {args.out}")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


if __name__ == "__main__":
    main()
