# %% [markdown]
# # Speed against accuracy, from the benchmark results
#
# Read from `benchmarks/results/*.json` (written by the scripts in
# `benchmarks/`, measured on a 2-core CPU; rerun them on your machine): how the
# Monte Carlo standard error falls with the photon count, what the step cap
# costs in truncation, what each scene variant costs, and what a point fit
# costs against how close it lands.

# %%
import json
import pathlib

import numpy as np
from matplotlib.figure import Figure

RESULTS = pathlib.Path("..") / "benchmarks" / "results"
if not RESULTS.exists():  # run from the repository root
    RESULTS = pathlib.Path("benchmarks") / "results"
forward = json.loads((RESULTS / "forward.json").read_text())
fit = json.loads((RESULTS / "fit.json").read_text())
variants = json.loads((RESULTS / "scene_variants.json").read_text())
print(forward["machine"], forward["date"])

# %% [markdown]
# ## Standard error against photons
#
# The standard error of R should fall as 1/sqrt(N): the slope of log(stderr)
# against log(N) is -1/2 within a few percent.

# %%
rows = [r for r in forward["throughput"] if r["precision"] == "float32"]
N = np.array([r["photons"] for r in rows], float)
s = np.array([r["R_stderr"] for r in rows])
slope = np.polyfit(np.log(N), np.log(s), 1)[0]
print(f"slope {slope:.3f}; photons per second {max(r['photons_per_s'] for r in rows):.3g}")
assert abs(slope + 0.5) < 0.5 * 0.2  # the 1/sqrt(N) law within 20 percent

fig = Figure(figsize=(10, 3.5), layout="constrained")
a, b = fig.subplots(1, 2)
a.loglog(N, s, "o-", label="measured")
a.loglog(N, s[0] * np.sqrt(N[0] / N), "k--", label="1/sqrt(N)")
a.set(xlabel="photons", ylabel="standard error of R")
a.legend()
res = forward["residual_vs_steps"]
for tau in sorted({r["tau"] for r in res}):
    sel = [r for r in res if r["tau"] == tau]
    b.semilogy([r["step_cap"] for r in sel], [max(r["residual"], 1e-8) for r in sel], "o-", label=f"h/mu = {tau:g}")
b.set(xlabel="step cap per photon", ylabel="truncation residual")
b.legend(fontsize="small")
fig

# %% [markdown]
# ## What each scene variant costs
#
# A scene compiles only the physics it needs: smooth faces and the
# Henyey-Greenstein phase function are cheapest; rough faces, the generalized
# phase function and angular tallies each add to the cost per photon step.

# %%
for r in variants["rows"]:
    print(f"{r['scene']:>28}: compile {r['compile_s']:5.1f} s, {r['photon_steps_per_s'] / 1e6:6.1f} M photon-steps/s")
cheapest = max(variants["rows"], key=lambda r: r["photon_steps_per_s"])
assert cheapest["scene"].startswith("smooth")

# %% [markdown]
# ## Point fits: cost against error
#
# The fit benchmark's methods on the same data: wall time and evaluations
# against the error of the fitted mean free path.

# %%
for r in fit["rows"]:
    print(f"{r['case']:>28} {r['method']:>13}: {r['wall_s']:6.1f} s, {r['evaluations']:4d} evaluations, "
          f"mu error {100 * r['mu_error']:+6.2f} %, status {r['status']}")
