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

Figures of a fit result (the ``xarray.Dataset`` that ``vsjax fit`` writes:
coords ``wavelength_nm``, ``config`` ("PLATE@INCIDENCE", e.g. "h1.55@10"),
``bound``; ``mu``, ``kappa``, ``g``, ``gamma``, ``mean_cosine``, ``phi``,
``done``, ``status`` per wavelength; ``R_E``, ``T_E``, ``R_T``, ``T_T``,
``R_stderr``, ``T_stderr`` per wavelength and configuration;
``gamma_interval`` (wavelength_nm, bound), NaN where Gamma was fixed).  Only
the wavelengths marked ``done`` are drawn.

- ``plot_fit_spectra(result, ds=None)``: five panels against wavelength: mu
  (mm), kappa (log scale), g and the mean cosine, Gamma (with the band of
  ``gamma_interval`` where it is finite), Phi (log scale; fits whose status is
  not "converged" are crossed).  With a dataset holding the truth of a virtual
  sample (``true_mu``, ...), the truth is drawn as dashed lines.
- ``plot_fit_integrals(result)``: per plate (rows) R and T (columns) against
  wavelength: measured R_E/T_E as points, the model's R_T/T_T as lines with
  2-sigma Monte Carlo error bars, one colour per incidence angle.
- ``plot_fit_distributions(ds, model_ds, plate, wavelength_nm, quantity)``: the
  measured BRDF or BTDF (points) and a model of it (lines, e.g. ``synthesize``
  at the fitted parameters with the noise off) in the plane of incidence, one
  pair per incidence angle, as in ``plot_distributions``.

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


# ----------------------------------------------------------------------------- fit results


def _done(result) -> np.ndarray:
    """Boolean mask of the finished wavelengths (all, if the result has no `done`)."""
    n = result["wavelength_nm"].size
    if "done" not in result.data_vars:
        return np.ones(n, bool)
    return np.asarray(result["done"].values, bool).reshape(n)


def _positive(y):
    """NaN where y <= 0 (a log axis cannot show it)."""
    y = np.asarray(y, float)
    return np.where(y > 0, y, np.nan)


def _no_data(ax, text):
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _truth(ds):
    """{name: (wavelengths, values)} of the truth variables of a virtual sample in `ds`."""
    if ds is None:
        return {}
    out = {}
    wl = np.asarray(ds["wavelength_nm"].values, float)
    for name in ("mu", "kappa", "g", "gamma"):
        key = f"true_{name}"
        if key in ds.data_vars:
            out[name] = (wl, np.asarray(ds[key].values, float))
    if "g" in out and "gamma" in out:
        from ._phase import ghg_mean_cosine

        g, gamma = out["g"][1], out["gamma"][1]
        ok = np.isfinite(g) & np.isfinite(gamma)
        mc = np.full(g.shape, np.nan)
        if ok.any():
            mc[ok] = np.asarray(ghg_mean_cosine(g[ok], gamma[ok]), float)
        out["mean_cosine"] = (wl, mc)
    return out


def plot_fit_spectra(result, ds=None) -> Figure:
    """Fitted parameters against wavelength (finished wavelengths only), with the
    truth of a virtual sample as dashed lines when `ds` holds it."""
    done = _done(result)
    wl = np.asarray(result["wavelength_nm"].values, float)[done]
    truth = _truth(ds)

    def values(name):
        return np.asarray(result[name].values, float)[done] if name in result.data_vars else np.full(wl.size, np.nan)

    fig = Figure(figsize=(12.0, 6.5), layout="constrained")
    grid = fig.subplots(2, 3, sharex=True)
    axes = grid.ravel()
    fig.delaxes(axes[5])
    axes[2].xaxis.set_tick_params(labelbottom=True)  # nothing below it any more
    ax_mu, ax_kappa, ax_g, ax_gamma, ax_phi = axes[:5]
    style = dict(marker="o", markersize=3)
    true_style = dict(linestyle="--", color="0.3", linewidth=1.0)

    panels = ((ax_mu, "mu", "mu (mm)", False), (ax_kappa, "kappa", "kappa", True))
    for ax, name, label, log in panels:
        y = values(name)
        ax.plot(wl, _positive(y) if log else y, label="fit", **style)
        if name in truth:
            tw, ty = truth[name]
            ax.plot(tw, _positive(ty) if log else ty, label="truth", **true_style)
        ax.set_ylabel(label)
        ax.set_title(label)

    for name, label, colour in (("g", "g", "C0"), ("mean_cosine", "mean cosine", "C1")):
        ax_g.plot(wl, values(name), label=label, color=colour, **style)
        if name in truth:
            ax_g.plot(*truth[name], label=f"{label} (truth)", **{**true_style, "color": colour})
    ax_g.set_ylabel("g, mean cosine")
    ax_g.set_title("g and mean cosine")

    ax_gamma.plot(wl, values("gamma"), label="fit", **style)
    if "gamma_interval" in result.data_vars:
        gi = result["gamma_interval"].transpose("wavelength_nm", "bound")
        low = np.asarray(gi.sel(bound="low").values, float)[done]
        high = np.asarray(gi.sel(bound="high").values, float)[done]
        ok = np.isfinite(low) & np.isfinite(high)
        if ok.sum() >= 2:
            ax_gamma.fill_between(wl, low, high, where=ok, alpha=0.25, color="C0", label="Gamma interval")
        elif ok.any():  # one wavelength: a band would have no width
            ax_gamma.vlines(wl[ok], low[ok], high[ok], color="C0", alpha=0.5, linewidth=4, label="Gamma interval")
    if "gamma" in truth:
        ax_gamma.plot(*truth["gamma"], label="truth", **true_style)
    ax_gamma.set_ylabel("Gamma")
    ax_gamma.set_title("Gamma")

    phi = _positive(values("phi"))
    ax_phi.plot(wl, phi, label="Phi", **style)
    if "status" in result.data_vars:
        status = np.asarray(result["status"].values).astype(str)[done]
        bad = status != "converged"
        if bad.any():
            ax_phi.plot(wl[bad], phi[bad], linestyle="none", marker="x", markersize=8, color="C3",
                        label="not converged")
    ax_phi.set_ylabel("Phi")
    ax_phi.set_title("objective Phi")

    for ax in (ax_kappa, ax_phi):
        if np.any(np.isfinite(ax.get_lines()[0].get_ydata())):
            ax.set_yscale("log")
    for ax in (ax_mu, ax_kappa, ax_g, ax_gamma, ax_phi):
        ax.set_xlabel("wavelength (nm)")
        if wl.size:
            ax.legend(fontsize="x-small")
        else:
            _no_data(ax, "no finished wavelengths")
    fig.suptitle("fitted parameters" + (" (dashed: truth)" if truth else ""))
    return fig


def _split_config(label: str):
    """("h1.55", 10.0) from "h1.55@10"; (label, nan) if there is no angle."""
    plate, sep, angle = str(label).rpartition("@")
    if sep:
        try:
            return plate, float(angle)
        except ValueError:
            pass
    return str(label), float("nan")


def plot_fit_integrals(result) -> Figure:
    """Measured (points) against model (lines, 2-sigma MC error bars) integral R
    and T per plate (rows) and incidence angle (colours)."""
    done = _done(result)
    wl = np.asarray(result["wavelength_nm"].values, float)[done]
    configs = [str(c) for c in result["config"].values]
    parsed = [_split_config(c) for c in configs]
    plates = list(dict.fromkeys(p for p, _ in parsed))
    angles = sorted({a for _, a in parsed if np.isfinite(a)})
    colour = {a: f"C{i % 10}" for i, a in enumerate(angles)}
    fig = Figure(figsize=(10.0, 2.0 + 2.6 * max(len(plates), 1)), layout="constrained")
    axes = np.asarray(fig.subplots(max(len(plates), 1), 2, sharex=True, squeeze=False))

    def column(name, c):
        if name not in result.data_vars:
            return np.full(wl.size, np.nan)
        return np.asarray(result[name].transpose("wavelength_nm", "config").values, float)[done, c]

    for row, plate in enumerate(plates):
        for col, q in enumerate(("R", "T")):
            ax = axes[row, col]
            handles = []  # legend in drawing order: measured, model per incidence
            for c, (p, a) in enumerate(parsed):
                if p != plate:
                    continue
                measured, model, err = column(f"{q}_E", c), column(f"{q}_T", c), column(f"{q}_stderr", c)
                colour_c = colour.get(a, "0.3")
                angle = f"{a:g} deg" if np.isfinite(a) else configs[c]
                if np.any(np.isfinite(measured)):
                    handles += ax.plot(wl, measured, linestyle="none", marker="o", markersize=4, color=colour_c,
                                       label=f"{angle} measured")
                if np.any(np.isfinite(model)):
                    handles.append(ax.errorbar(wl, model, yerr=2 * np.where(np.isfinite(err), err, 0.0),
                                               color=colour_c, linewidth=1.2, capsize=2, label=f"{angle} model"))
            ax.set_title(f"{plate}: {q}")
            ax.set_ylabel(f"{q}_E (points), {q}_T (lines)")
            ax.set_xlabel("wavelength (nm)")
            if handles:
                ax.legend(handles=handles, fontsize="x-small", ncol=2)
            else:
                _no_data(ax, f"no {q} values")
    if not plates:
        for ax in axes.ravel():
            _no_data(ax, "no configurations")
    fig.suptitle("integral R and T: measured against model (error bars: 2 MC standard errors)")
    return fig


def _distribution(ds, quantity, plate, wavelength_nm, what):
    if quantity not in ds.data_vars:
        raise ValueError(f"the {what} dataset has no {quantity} values")
    plates = [str(p) for p in ds["plate"].values]
    if plate not in plates:
        raise ValueError(f"plate {plate!r} is not in the {what} dataset (plates: {', '.join(plates)})")
    return ds[quantity].sel(plate=plate).sel(wavelength_nm=wavelength_nm, method="nearest")


def plot_fit_distributions(ds, model_ds, plate, wavelength_nm, quantity="BRDF", log=False) -> Figure:
    """Measured (points) and model (lines) BRDF or BTDF (1/sr) of one plate at one
    wavelength in the plane of incidence (theta > 0: phi = 0 side, theta < 0:
    phi = 180 side), one pair per incidence angle of the measurement.  The
    wavelength is the nearest one in each dataset; `log` draws f on a log axis."""
    if quantity not in ANGULAR:
        raise ValueError(f"quantity must be one of {ANGULAR}, got {quantity!r}")
    data = _distribution(ds, quantity, plate, wavelength_nm, "measured")
    model = _distribution(model_ds, quantity, plate, wavelength_nm, "model")
    wl, wl_model = float(data["wavelength_nm"]), float(model["wavelength_nm"])
    model_inc = np.asarray(model_ds["incidence_deg"].values, float)
    fig = Figure(figsize=(7.5, 4.8), layout="constrained")
    ax = fig.add_subplot()
    drawn = 0
    for k, sigma in enumerate(np.asarray(ds["incidence_deg"].values, float)):
        x, y = _plane_of_incidence(ds, data.values[k])
        if not np.any(np.isfinite(y)):
            continue
        colour = f"C{drawn % 10}"
        ax.plot(x, _positive(y) if log else y, linestyle="none", marker="o", markersize=3, color=colour,
                label=f"{sigma:g} deg, measured")
        km = np.flatnonzero(np.isclose(model_inc, sigma, rtol=0, atol=1e-9))
        if km.size:
            xm, ym = _plane_of_incidence(model_ds, model.values[km[0]])
            if np.any(np.isfinite(ym)):
                ax.plot(xm, _positive(ym) if log else ym, color=colour, linewidth=1.2,
                        label=f"{sigma:g} deg, model")
        drawn += 1
    thickness = float(ds["thickness_mm"].sel(plate=plate))
    at = f"{wl:g} nm" if wl == wl_model else f"{wl:g} nm (model {wl_model:g} nm)"
    ax.set_title(f"{quantity}, plate {plate} ({thickness:g} mm), {at}: measured (points), model (lines)")
    ax.set_xlim(-90, 90)
    ax.axvline(0.0, color="0.8", lw=0.8)
    ax.set_xlabel("exit angle theta (deg); < 0: phi = 180 side, > 0: phi = 0 side")
    ax.set_ylabel(f"{quantity} (1/sr)")
    if log and drawn:
        ax.set_yscale("log")
    if drawn:
        ax.legend(title="incidence", fontsize="x-small", ncol=2)
    else:
        _no_data(ax, "no data in the plane of incidence")
    return fig
