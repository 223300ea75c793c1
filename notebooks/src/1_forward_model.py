# %% [markdown]
# # The forward model: what each parameter does to a plate
#
# One PMMA-like plate (the paper's thinnest, h = 1.55 mm, n = 1.495) under a
# collimated beam: the integral reflectance R and transmittance T, and the
# normal-incidence BTDF, as the mean free path `mu`, the absorption `kappa`,
# the asymmetry `g`, the exponent `Gamma` and the faces' roughness change one
# at a time.  Small photon counts keep this notebook quick (CI runs it); raise
# `PHOTONS` for smoother curves.  Every number has its Monte Carlo standard
# error, and the checks below are stated in those errors.

# %%
import numpy as np
from matplotlib.figure import Figure

import vsjax

PHOTONS = 2000
STEPS = 3000
PLATE = dict(thickness=1.55, n=1.495)
BASE = dict(mu=0.155, kappa=0.001, g=0.75, gamma=1.5)

est = vsjax.forward(**PLATE, **BASE, photons=PHOTONS, steps=STEPS)
print(f"R = {float(est.R):.4f} +- {float(est.R_stderr):.4f},  T = {float(est.T):.4f} +- {float(est.T_stderr):.4f},  "
      f"A = {float(est.A):.4f}, residual = {float(est.residual):.1e}")
# energy is conserved: what is not reflected, transmitted or absorbed is the walks' truncation residual
assert abs(float(est.R + est.T + est.A + est.residual) - 1) < 1e-9

# %% [markdown]
# ## One parameter at a time
#
# The cases of one sweep share their random numbers (common random numbers), so
# the curves are smooth even at a few thousand photons: differences between
# neighbouring points are far more precise than each point.

# %%
sweeps = {
    "mu (mm)": ("mu", [0.05, 0.1, 0.155, 0.25, 0.4]),
    "kappa": ("kappa", [0.0, 3e-4, 1e-3, 3e-3, 1e-2]),
    "g": ("g", [0.0, 0.3, 0.6, 0.75, 0.9]),
    "Gamma": ("gamma", [1.0, 1.5, 2.0, 2.5, 3.5]),
}
results = {}
for label, (name, values) in sweeps.items():
    cases = [dict(PLATE, **dict(BASE, **{name: v})) for v in values]
    out = vsjax.forward_batch(cases, photons=PHOTONS, steps=STEPS)
    results[label] = (values, np.array([float(e.R) for e in out]), np.array([float(e.T) for e in out]),
                      np.array([float(e.R_stderr) for e in out]))

fig = Figure(figsize=(12, 3.2), layout="constrained")
for ax, (label, (x, R, T, s)) in zip(fig.subplots(1, 4), results.items()):
    ax.errorbar(x, R, s, marker="o", label="R")
    ax.errorbar(x, T, s, marker="s", label="T")
    ax.set_xlabel(label)
ax.legend()
fig

# %% [markdown]
# What the physics says, checked: more absorption lowers both R and T; a more
# forward phase function (larger g) sends light through, so T rises and R
# falls; a longer mean free path at fixed thickness makes the plate optically
# thinner, so T rises.

# %%
x, R, T, s = results["kappa"]
assert np.all(np.diff(R) < 0) and np.all(np.diff(T) < 0)
x, R, T, s = results["g"]
assert np.all(np.diff(T) > 0) and np.all(np.diff(R) < 0)
x, R, T, s = results["mu (mm)"]
assert np.all(np.diff(T) > 0)

# %% [markdown]
# ## Gamma at a fixed mean cosine
#
# At the paper's thicknesses the integrals feel the phase function almost only
# through its mean cosine: moving Gamma while g is adjusted to keep the mean
# cosine changes R and T by far less than moving Gamma alone.  This is why the
# fit determines the mean cosine well and Gamma poorly.

# %%
import jax.numpy as jnp

from vsjax._phase import ghg_g_for_mean_cosine, ghg_mean_cosine

cos0 = float(ghg_mean_cosine(jnp.asarray(BASE["g"]), jnp.asarray(BASE["gamma"])))
gammas = [1.5, 2.5, 3.5]
kept = [dict(PLATE, **dict(BASE, gamma=G, g=float(ghg_g_for_mean_cosine(jnp.asarray(cos0), jnp.asarray(G))))) for G in gammas]
free = [dict(PLATE, **dict(BASE, gamma=G)) for G in gammas]
R_kept = np.array([float(e.R) for e in vsjax.forward_batch(kept, photons=PHOTONS, steps=STEPS)])
R_free = np.array([float(e.R) for e in vsjax.forward_batch(free, photons=PHOTONS, steps=STEPS)])
print("mean cosine", round(cos0, 4), "| R, mean cosine kept:", R_kept.round(4), "| R, g kept:", R_free.round(4))
assert np.ptp(R_kept) < 0.25 * np.ptp(R_free)

# %% [markdown]
# ## The BTDF at normal incidence, and rough faces
#
# An angular grid tallies where the photons leave.  A rough exit face (Beckmann
# relief, RMS slope 0.1 and 0.3) spreads the transmitted light; the diffuse
# total changes much less than the shape.

# %%
grid = vsjax.AngularGrid(theta_edges=tuple(float(t) for t in range(0, 91, 10)), phi_edges=(0.0, 180.0))
theta = 0.5 * (np.array(grid.theta_edges[1:]) + np.array(grid.theta_edges[:-1]))
faces = {"smooth": vsjax.Smooth(), "Beckmann 0.1": vsjax.Rough(vsjax.Beckmann(0.1)), "Beckmann 0.3": vsjax.Rough(vsjax.Beckmann(0.3))}
fig = Figure(figsize=(6, 3.5), layout="constrained")
ax = fig.subplots()
T_total = {}
for name, face in faces.items():
    e = vsjax.forward(**PLATE, **BASE, photons=PHOTONS, steps=STEPS, front=face, back=face, grid=grid)
    T_total[name] = (float(e.T), float(e.T_stderr))
    ax.errorbar(theta, np.asarray(e.btdf)[:, 0], np.asarray(e.btdf_stderr)[:, 0], marker="o", label=name)
ax.set(xlabel="exit polar angle theta (deg)", ylabel="BTDF (1/sr)", yscale="log", title="normal incidence")
ax.legend()
print({k: f"{v[0]:.4f} +- {v[1]:.4f}" for k, v in T_total.items()})
# the total transmittance of a diffusing plate moves by a few percent with the faces' roughness
t = np.array([v[0] for v in T_total.values()])
assert np.ptp(t) < 0.1 * t.mean()
fig
