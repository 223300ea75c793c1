# %% [markdown]
# # The paper's procedure on the bundled PMMA
#
# The bundled dataset (`vsjax/data/pmma_virtual.nc`) is a virtual PMMA: three
# plates (1.55, 1.98, 3.15 mm), 28 wavelengths, BRDF/BTDF at the paper's
# angles with its 7 percent accuracy, made from a known truth (so we can see
# how close the procedure gets).  The paper's steps: the faces' relief from the
# specular peak; Gamma from the thinnest plate's normal-incidence BTDF at the
# central wavelength; then (mu, kappa, g) fitted to the integrals of all plates
# and angles, wavelength by wavelength outwards from 560 nm.
#
# Small settings keep this quick (CI runs it): Gamma is then fixed at 2.5, a
# grid value near the middle of the paper's range, and one wavelength is
# fitted.  Set `FULL = True` for the paper's Gamma search and two wavelengths
# (about 7 minutes on 2 cores); `vsjax demo` and `vsjax fit` run the same
# procedure with the presets of the README.

# %%
import json

import numpy as np

import vsjax
from vsjax._fit import FitSettings
from vsjax._sweep import fit_dataset
from vsjax.data import default_dataset_path
from vsjax.plot import plot_fit_integrals, plot_fit_spectra

ds = vsjax.read_dataset(default_dataset_path())
truth = {k: float(ds[f"true_{k}"].sel(wavelength_nm=560.0)) for k in ("mu", "kappa", "g", "gamma")}
print("truth at 560 nm:", truth, "| plates:", dict(zip(ds["plate"].values.tolist(), ds["thickness_mm"].values.tolist())))

# %% [markdown]
# ## 1. The relief from the specular peak

# %%
relief = vsjax.recover_relief_from_dataset(ds)
print(f"RMS slope {relief.alpha_rms:.4f}")
assert abs(relief.alpha_rms - 0.05) < 0.005  # the bundled faces: Beckmann, RMS slope 0.05
face = vsjax.Rough(vsjax.Beckmann(float(relief.alpha_rms)))

# %% [markdown]
# ## 2. Gamma at 560 nm, then the sweep
#
# Inner fits of (mu, kappa, g) on a grid of Gamma, each scored by how well it
# reproduces the thinnest plate's BTDF shape.  At these thicknesses (h/mu of 12
# and more) the data barely feel Gamma at fixed mean cosine, and the search
# says so: it reports whether Gamma is determined and an interval, and only
# the mean cosine is to be trusted.

# %%
FULL = False
settings = FitSettings(photons=1000, photons_start=500, steps=3000, restarts=0, rtol=3e-3)
if FULL:
    res = fit_dataset(ds, gamma_grid=(1.5, 2.5, 3.5), settings=settings, wavelengths=[560.0, 570.0], front=face, back=face,
                      central_starts=1)
    gs = json.loads(res.attrs["gamma_search"])
    print("Gamma", round(gs["gamma"], 3), "interval", np.round(gs["interval"], 3), "determined:", gs["determined"], "|", gs["note"])
else:
    res = fit_dataset(ds, gamma=2.5, settings=settings, wavelengths=[560.0], front=face, back=face, central_starts=1,
                      joint_shape=False)
for i, w in enumerate(res["wavelength_nm"].values):
    print(f"{w:g} nm: " + ", ".join(f"{k} {float(res[k].values[i]):.4g}" for k in ("mu", "kappa", "g", "gamma", "mean_cosine", "phi")))

# %% [markdown]
# The mean cosine is what the integrals pin: it comes back close to the
# truth's even where mu and g separately wander along the valley the paper
# describes (the linearized standard deviation from the data's 7 percent is
# in `sigma_mean_cosine`).

# %%
import jax.numpy as jnp

from vsjax._phase import ghg_mean_cosine

cos_true = float(ghg_mean_cosine(jnp.asarray(truth["g"]), jnp.asarray(truth["gamma"])))
cos560, sd = (float(res[k].sel(wavelength_nm=560.0)) for k in ("mean_cosine", "sigma_mean_cosine"))
print(f"mean cosine {cos560:.4f} +- {sd:.4f}, truth {cos_true:.4f}")
assert abs(cos560 - cos_true) < 3 * sd + 0.02
plot_fit_spectra(res, ds)

# %%
plot_fit_integrals(res)
