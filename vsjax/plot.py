"""Figures of measurement datasets (matplotlib): a dataset in, a ``Figure`` out.

- ``plot_distributions(ds, plate, wavelength_nm, quantity="BRDF", polar=False)``:
  the BRDF or BTDF in the plane of incidence, one curve per incidence angle that
  has data.  Cartesian: signed exit angle on x, theta > 0 on the forward side
  (phi = 0), theta < 0 on the back-scatter side (phi = 180); f in 1/sr on y.
  Polar: the same curves on a half disc (0 degrees up, forward side right), the
  radius is f.  Unmeasured points (NaN, e.g. the cone around the specular
  direction) leave gaps.  The wavelength is the nearest one in the dataset; the
  title says which.
- ``plot_spectra(ds)``: integral R and T against wavelength, one curve per plate
  and incidence angle.

The figures are ``matplotlib.figure.Figure`` objects made without pyplot, so no
global state and no display are needed (save them with ``fig.savefig``).
"""

import numpy as np
from matplotlib.figure import Figure

ANGULAR = ("BRDF", "BTDF")


def _side(ds, phi_target):
    """Index of the phi closest to phi_target (0 forward, 180 back), or None if over 7.5 deg off."""
    phi = ds["phi_deg"].values
    k = int(np.argmin(np.abs(phi - phi_target)))
    return k if abs(phi[k] - phi_target) <= 7.5 else None


def _plane_of_incidence(ds, f):
    """Signed theta and f along it for f shaped (theta, phi): back side first, then forward."""
    theta = ds["theta_deg"].values
    fwd, back = _side(ds, 0.0), _side(ds, 180.0)
    xs, ys = [], []
    if back is not None:
        xs.append(-theta[::-1])
        ys.append(f[::-1, back])
    if fwd is not None:
        xs.append(theta)
        ys.append(f[:, fwd])
    if not xs:
        return np.array([]), np.array([])
    return np.concatenate(xs), np.concatenate(ys)


def plot_distributions(ds, plate, wavelength_nm, quantity="BRDF", polar=False) -> Figure:
    """BRDF or BTDF (1/sr) of one plate at one wavelength in the plane of incidence."""
    if quantity not in ANGULAR:
        raise ValueError(f"quantity must be one of {ANGULAR}, got {quantity!r}")
    if quantity not in ds.data_vars:
        raise ValueError(f"the dataset has no {quantity} values")
    plates = [str(p) for p in ds["plate"].values]
    if plate not in plates:
        raise ValueError(f"plate {plate!r} is not in the dataset (plates: {', '.join(plates)})")
    sel = ds[quantity].sel(plate=plate).sel(wavelength_nm=wavelength_nm, method="nearest")
    wl = float(sel["wavelength_nm"])
    fig = Figure(figsize=(7.0, 4.5) if not polar else (7.0, 4.8), layout="constrained")
    ax = fig.add_subplot(projection="polar" if polar else None)
    drawn = 0
    for k, sigma in enumerate(ds["incidence_deg"].values):
        f = sel.values[k]
        if np.all(np.isnan(f)):
            continue
        x, y = _plane_of_incidence(ds, f)
        if not np.any(np.isfinite(y)):
            continue
        label = f"{sigma:g} deg"
        if polar:
            ax.plot(np.radians(x), y, marker=".", markersize=3, label=label)
        else:
            ax.plot(x, y, marker=".", markersize=3, label=label)
        drawn += 1
    thickness = float(ds["thickness_mm"].sel(plate=plate))
    ax.set_title(f"{quantity}, plate {plate} ({thickness:g} mm), {wl:g} nm")
    if polar:
        ax.set_theta_zero_location("N")
        ax.set_theta_direction(-1)  # forward side (positive theta) to the right
        ax.set_thetamin(-90)
        ax.set_thetamax(90)
        ax.set_xlabel(f"{quantity} (1/sr) against exit angle; right: forward side (phi = 0)")
    else:
        ax.set_xlim(-90, 90)
        ax.axvline(0.0, color="0.8", lw=0.8)
        ax.set_xlabel("exit angle theta (deg); < 0: phi = 180 side, > 0: phi = 0 side")
        ax.set_ylabel(f"{quantity} (1/sr)")
    if drawn:
        ax.legend(title="incidence", fontsize="small")
    else:
        ax.text(0.5, 0.5, "no data in the plane of incidence", transform=ax.transAxes, ha="center")
    return fig


def plot_spectra(ds) -> Figure:
    """Integral R and T against wavelength per plate and incidence angle."""
    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    axes = fig.subplots(1, 2, sharex=True)
    wl = ds["wavelength_nm"].values
    for ax, q in zip(axes, ("R", "T")):
        drawn = 0
        if q in ds.data_vars:
            for p, h in zip(ds["plate"].values, ds["thickness_mm"].values):
                for k, sigma in enumerate(ds["incidence_deg"].values):
                    y = ds[q].sel(plate=p).values[:, k]
                    if np.all(np.isnan(y)):
                        continue
                    # markers, so single wavelengths and gaps stay visible
                    ax.plot(wl, y, marker="o", markersize=3, label=f"{p} ({h:g} mm), {sigma:g} deg")
                    drawn += 1
        ax.set_title(f"{q} (integrating sphere)")
        ax.set_xlabel("wavelength (nm)")
        ax.set_ylabel(q)
        if drawn:
            ax.legend(fontsize="x-small")
        else:
            ax.text(0.5, 0.5, f"no {q} data", transform=ax.transAxes, ha="center")
    return fig
