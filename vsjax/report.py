"""Figures and an HTML page from what `vsjax sample` (or `vsjax fit`) wrote.

- ``plot_corner(idata)``: pairs of the sampled parameters and the mean cosine
  (2-D histograms below the diagonal, marginals with the 5/50/95 percent
  quantiles on it).
- ``plot_predictive(idata)``: per configuration the measured R_E, T_E with
  their declared 1-sigma uncertainty against the 5-95 percent band and the
  median of the posterior predictive R_T, T_T.
- ``plot_posterior_spectra(posteriors)``: every parameter against wavelength,
  median with 68 and 90 percent bands.
- ``write_report(result, out=None)``: all of them as PNG files and one
  ``report.html`` with the interval tables, the correlation matrix, the
  diagnostics and the verdicts; `result` is a folder from `vsjax sample` or
  `vsjax demo`, or a fit result (.nc: the fit's figures only).  Nothing is
  recomputed: the posterior files hold the chains and the predictive draws.
"""

from __future__ import annotations

import glob
import html
import json
import os
import re

import numpy as np
from matplotlib.figure import Figure

from ._files import save_figure, up_to_date, write_text

LABELS = dict(mu="mu (mm)", kappa="kappa", g="g", gamma="Gamma", mean_cosine="mean cosine")
ORDER = ("mu", "kappa", "g", "gamma", "mean_cosine")


def _free(idata) -> list[str]:
    p = idata.posterior
    return [k for k in ORDER if k in p and np.ptp(p[k].values) > 0]


def plot_corner(idata, bins: int = 30) -> Figure:
    names = _free(idata)
    K = len(names)
    fig = Figure(figsize=(2.1 * K + 0.6, 2.1 * K + 0.6), layout="constrained")
    axes = np.asarray(fig.subplots(K, K, squeeze=False))
    v = {k: idata.posterior[k].values.ravel() for k in names}
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(v[a], bins=bins, color="C0", histtype="stepfilled", alpha=0.6)
                for q in np.quantile(v[a], [0.05, 0.5, 0.95]):
                    ax.axvline(q, color="k", linewidth=0.8, linestyle="-" if q == np.median(v[a]) else "--")
                ax.set_yticks([])
            else:
                ax.hist2d(v[b], v[a], bins=bins, cmap="Blues")
            if i == K - 1:
                ax.set_xlabel(LABELS[b])
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(LABELS[a])
            elif j > 0:
                ax.set_yticklabels([])
    wl = idata.posterior.attrs.get("wavelength_nm")
    fig.suptitle(f"posterior at {float(wl):g} nm" if wl is not None else "posterior")
    return fig


def plot_predictive(idata) -> Figure:
    """Integral R and T per configuration (and, where they were in the
    likelihood, the shape plate's normal-incidence BTDF rings) against the
    model at posterior draws."""
    pp, obs = idata.posterior_predictive, idata.observed_data
    cfg = [str(c) for c in obs["config"].values]
    x = np.arange(len(cfg))
    rings = "BTDF_rings" in pp
    fig = Figure(figsize=(max(6.0, 0.55 * len(cfg) + 2), 9.0 if rings else 6.0), layout="constrained")
    axes = fig.subplots(3 if rings else 2, 1)
    for ax, q in zip(axes, ("R", "T")):
        draws = pp[f"{q}_T"].values.reshape(-1, len(cfg))
        lo, med, hi = np.quantile(draws, [0.05, 0.5, 0.95], axis=0)
        E = obs[f"{q}_E"].values
        err = E * obs[f"rel_uncertainty_{q}"].values
        ax.fill_between(x, lo, hi, step="mid", color="C0", alpha=0.3, label="model at posterior draws, 5-95 %")
        ax.plot(x, med, drawstyle="steps-mid", color="C0", label="median")
        ax.errorbar(x, E, yerr=err, fmt="o", color="k", markersize=4, capsize=2, label="measured (declared 1 sigma)")
        ax.set_ylabel(q)
        ax.set_xticks(x, cfg if q == "T" else [], rotation=60, fontsize="small")
        ax.legend(fontsize="x-small")
    axes[1].set_xlabel("plate @ incidence (degrees)")
    fig.suptitle("measured against the model at posterior draws (no noise added)")
    if rings:
        ax = axes[2]
        theta = pp["theta_deg"].values
        lo, med, hi = np.quantile(pp["BTDF_rings"].values.reshape(-1, theta.size), [0.05, 0.5, 0.95], axis=0)
        E = obs["BTDF_rings_E"].values
        ax.fill_between(theta, lo, hi, color="C1", alpha=0.3, label="model at posterior draws, 5-95 % (scale factor profiled)")
        ax.plot(theta, med, color="C1", label="median")
        ax.errorbar(theta, E, yerr=E * obs["rel_uncertainty_rings"].values, fmt="o", color="k", markersize=4, capsize=2,
                    label="measured ring means (1 sigma)")
        ax.set_yscale("log")
        ax.set_xlabel("exit polar angle (degrees)")
        ax.set_ylabel(f"normal-incidence BTDF, plate {obs.attrs.get('shape_plate', '')} (1/sr)")
        ax.legend(fontsize="x-small")
    return fig


def plot_posterior_spectra(posteriors: dict) -> Figure:
    """`posteriors` {nm: InferenceData}."""
    wl = np.array(sorted(posteriors))
    fig = Figure(figsize=(11.0, 6.0), layout="constrained")
    axes = np.asarray(fig.subplots(2, 3)).ravel()
    for ax, k in zip(axes, ORDER):
        v = [posteriors[w].posterior[k].values.ravel() for w in wl]
        q = np.array([np.quantile(a, [0.05, 0.16, 0.5, 0.84, 0.95]) for a in v])
        ax.fill_between(wl, q[:, 0], q[:, 4], color="C0", alpha=0.2, label="90 %")
        ax.fill_between(wl, q[:, 1], q[:, 3], color="C0", alpha=0.4, label="68 %")
        ax.plot(wl, q[:, 2], "o-", color="C0", markersize=3, label="median")
        ax.set_title(LABELS[k])
        ax.set_xlabel("wavelength (nm)")
        if k == "kappa":
            ax.set_yscale("log")
    axes[0].legend(fontsize="x-small")
    axes[-1].set_axis_off()
    fig.suptitle("posterior medians with 68 and 90 percent intervals")
    return fig


def _table(rows, head) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _fmt(x):
    return "-" if x is None else (f"{x:.4g}" if isinstance(x, float) else str(x))


_STYLE = ("body{font-family:sans-serif;max-width:70em;margin:2em auto}table{border-collapse:collapse;margin:0.5em 0}"
          "td,th{border:1px solid #bbb;padding:2px 8px;text-align:right}img{max-width:100%}.bad{color:#b00}")


def _page(title, parts) -> str:
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_STYLE}</style></head><body><h1>{html.escape(title)}</h1>{''.join(parts)}</body></html>")


def _fit_report(path, out) -> str:
    import xarray as xr

    from .plot import plot_fit_integrals, plot_fit_spectra

    with xr.open_dataset(path, engine="h5netcdf") as f:
        res = f.load()
    save_figure(plot_fit_spectra(res), os.path.join(out, "fit_spectra.png"), 110)
    save_figure(plot_fit_integrals(res), os.path.join(out, "fit_integrals.png"), 110)
    rows = [[f"{w:g}"] + [_fmt(float(res[k].values[i])) for k in ("mu", "kappa", "g", "gamma", "mean_cosine", "phi")]
            + [str(res["status"].values[i])] for i, w in enumerate(res["wavelength_nm"].values) if bool(res["done"].values[i])]
    parts = [f"<p>fit result {html.escape(os.path.abspath(path))}, vsjax {html.escape(str(res.attrs.get('vsjax_version')))}, "
             f"seed {html.escape(str(res.attrs.get('seed')))}</p>",
             _table(rows, ["nm", "mu (mm)", "kappa", "g", "Gamma", "mean cosine", "Phi", "status"]),
             "<img src='fit_spectra.png'><img src='fit_integrals.png'>"]
    page = os.path.join(out, "report.html")
    write_text(page, _page("vsjax point fit", parts))
    return page


def _prior_moves(prior: dict) -> str:
    """A line on the default box's bounds that moved out (`_sampling.sample_wavelength`)."""
    moves = prior.get("prior_moves") or []
    if not moves:
        return ""
    said = "; ".join(", ".join(f"{n} {side}" for n, side in m) for m in moves)
    still = prior.get("prior_pushed") or []
    tail = f" The posterior still reaches {', '.join(f'{n} {side}' for n, side in still)}." if still else ""
    return (f"<p>The chain piled against bounds of the default prior box, which moved out and the posterior was redone "
            f"({html.escape(said)}); the box below is the last.{html.escape(tail)}</p>")


def report_is_current(folder: str) -> bool:
    """Whether `folder`'s report.html and every figure it shows were written
    after the results it reads (fit.nc, posterior_<nm>nm.nc): then
    `write_report(folder)` would draw the same again."""
    page = os.path.join(folder, "report.html")
    if not os.path.exists(page):
        return False
    with open(page) as f:
        figures = re.findall(r"<img src='([^']+)'>", f.read())
    sources = [os.path.join(folder, "fit.nc"), *glob.glob(os.path.join(folder, "posterior_*nm.nc"))]
    return up_to_date([page, *(os.path.join(folder, name) for name in figures)], sources)


def write_report(result: str, out: str | None = None) -> str:
    """Write the figures and report.html (module docstring); returns the page's path."""
    import arviz as az

    if os.path.isfile(result):
        out = out or os.path.dirname(os.path.abspath(result))
        os.makedirs(out, exist_ok=True)
        return _fit_report(result, out)
    if not os.path.isdir(result):
        raise ValueError(f"result = {result}: neither a sample folder nor a fit result file")
    files = sorted(glob.glob(os.path.join(result, "posterior_*nm.nc")))
    if not files:
        raise ValueError(f"result = {result}: no posterior_<nm>nm.nc files (run vsjax sample --out {result})")
    out = out or result
    os.makedirs(out, exist_ok=True)
    posteriors = {}
    for path in files:
        idata = az.from_netcdf(path, engine="h5netcdf")
        posteriors[float(idata.posterior.attrs["wavelength_nm"])] = idata
    first = next(iter(posteriors.values())).posterior.attrs
    parts = [f"<p>{len(posteriors)} wavelengths, vsjax {html.escape(str(first.get('vsjax_version')))}, seed "
             f"{html.escape(str(first.get('seed')))}, settings hash {html.escape(str(first.get('settings_hash')))}. "
             "Likelihood: relative Gaussian errors at the declared accuracy, the per-distribution scale factor and the "
             "emulator's error in quadrature; flat priors in log mu, log kappa, g and Gamma over the box below.</p>"]
    if len(posteriors) > 1:
        save_figure(plot_posterior_spectra(posteriors), os.path.join(out, "posterior_spectra.png"), 110)
        parts.append("<h2>Spectra</h2><img src='posterior_spectra.png'>")
    if os.path.exists(os.path.join(result, "fit.nc")):
        from .plot import plot_fit_spectra
        import xarray as xr

        with xr.open_dataset(os.path.join(result, "fit.nc"), engine="h5netcdf") as f:
            save_figure(plot_fit_spectra(f.load()), os.path.join(out, "fit_spectra.png"), 110)
        parts.append("<h2>Point fit</h2><img src='fit_spectra.png'>")
    for wl, idata in sorted(posteriors.items()):
        entry = json.loads(idata.posterior.attrs["summary"])
        prior = json.loads(idata.posterior.attrs["prior"])
        tag = f"{wl:g}nm"
        save_figure(plot_corner(idata), os.path.join(out, f"corner_{tag}.png"), 100)
        save_figure(plot_predictive(idata), os.path.join(out, f"predictive_{tag}.png"), 100)
        rows = []
        for k in ORDER:
            e = entry[k]
            box = prior.get(k, ["", ""])
            rows.append([LABELS[k], _fmt(e["median"]), f"[{_fmt(e['q16'])}, {_fmt(e['q84'])}]",
                         f"[{_fmt(e['q05'])}, {_fmt(e['q95'])}]", f"[{_fmt(box[0])}, {_fmt(box[1])}]" if k in prior else "-",
                         _fmt(e.get("r_hat")), _fmt(e.get("ess")), _fmt(e.get("tau")), e.get("verdict", "")])
        names = entry["correlation"]["names"]
        corr = [[LABELS[a]] + [f"{c:+.2f}" for c in row] for a, row in zip(names, entry["correlation"]["matrix"])]
        cls = "" if entry["converged"] else " class='bad'"
        mm = entry.get("multimodality") or {}
        emu = entry["emulator"]
        parts += [
            f"<h2>{wl:g} nm</h2><p{cls}>{html.escape(entry['status'])}: {entry['steps']} steps per walker, the first "
            f"{entry['discard']} left out, acceptance {entry['acceptance']:.2f}.</p>",
            f"<p>Multimodality: {html.escape(mm.get('verdict', 'not checked'))}.</p>",
            "<p>Data in the likelihood: integral R and T" + (
                f", and the normal-incidence BTDF shape of plate {html.escape(str(entry['shape_plate']))} (ring means, scale "
                "factor profiled out)" if entry.get("shape_plate") else " only") + ".</p>",
            f"<p>Emulator against walks at {emu['points']} points of its box: RMS {emu['rms']:.3f}, max {emu['max']:.3f} relative; "
            f"at {emu['at_posterior']['points']} posterior draws: RMS {emu['at_posterior']['rms']:.3f}.</p>",
            _prior_moves(entry.get("prior") or {}),
            _table(rows, ["parameter", "median", "68 %", "90 %", "prior", "R-hat", "ESS", "tau", "verdict"]),
            "<h3>Correlations</h3>", _table(corr, [""] + [LABELS[a] for a in names]),
            f"<img src='corner_{tag}.png'><img src='predictive_{tag}.png'>",
        ]
    page = os.path.join(out, "report.html")
    write_text(page, _page("vsjax posterior report", parts))
    return page
