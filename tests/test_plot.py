"""Dataset figures: the curves drawn are the dataset's values in the plane of incidence."""

import io

import numpy as np
import pytest
from matplotlib.figure import Figure

from vsjax._dataset import make_dataset
from vsjax.plot import plot_distributions, plot_spectra

THETA = np.arange(0.0, 90.0, 10.0)
PHI = np.array([0.0, 90.0, 180.0])
INCIDENCE = np.array([0.0, 20.0, 45.0])


@pytest.fixture(scope="module")
def ds():
    rng = np.random.default_rng(3)
    shape = (2, 2, INCIDENCE.size, THETA.size, PHI.size)
    brdf = rng.random(shape)
    brdf[:, :, 0] = np.nan  # no BRDF at normal incidence
    brdf[:, :, 1, 2, 0] = np.nan  # the specular cone at 20 degrees
    btdf = rng.random(shape)
    R = rng.random((2, 2, INCIDENCE.size)) * 0.5
    R[1, :, 2] = np.nan
    return make_dataset({"A": 1.55, "B": 3.15}, [500.0, 600.0], incidence_deg=INCIDENCE, theta_deg=THETA,
                        phi_deg=PHI, BRDF=brdf, BTDF=btdf, R=R, T=rng.random((2, 2, INCIDENCE.size)) * 0.4)


def curves(ax):
    """The data curves (not the guide line at theta = 0)."""
    return [line for line in ax.get_lines() if not line.get_label().startswith("_")]


def png_bytes(fig):
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def test_distribution_curves_hold_the_data(ds):
    fig = plot_distributions(ds, "B", 600.0, quantity="BRDF")
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    lines = curves(ax)
    assert [line.get_label() for line in lines] == ["20 deg", "45 deg"]  # none at normal incidence
    x, y = lines[0].get_data()
    f = ds["BRDF"].sel(plate="B", wavelength_nm=600.0, incidence_deg=20.0).values
    np.testing.assert_array_equal(x, np.concatenate([-THETA[::-1], THETA]))
    np.testing.assert_array_equal(y, np.concatenate([f[::-1, 2], f[:, 0]]))  # phi=180 left, phi=0 right
    assert np.isnan(y[THETA.size + 2])  # the specular cone stays a gap
    assert "600 nm" in ax.get_title() and "3.15 mm" in ax.get_title()
    assert png_bytes(fig).startswith(b"\x89PNG")


def test_distribution_nearest_wavelength_and_btdf(ds):
    fig = plot_distributions(ds, "A", 590.0, quantity="BTDF")
    ax = fig.axes[0]
    assert "600 nm" in ax.get_title()
    labels = [line.get_label() for line in curves(ax)]
    assert labels == ["0 deg", "20 deg", "45 deg"]


def test_distribution_polar(ds):
    fig = plot_distributions(ds, "A", 500.0, quantity="BRDF", polar=True)
    ax = fig.axes[0]
    assert ax.name == "polar"
    x, y = ax.get_lines()[0].get_data()
    np.testing.assert_allclose(x, np.radians(np.concatenate([-THETA[::-1], THETA])))
    assert png_bytes(fig).startswith(b"\x89PNG")


def test_distribution_errors(ds):
    with pytest.raises(ValueError, match="plate 'C' is not in the dataset"):
        plot_distributions(ds, "C", 500.0)
    with pytest.raises(ValueError, match="quantity must be one of"):
        plot_distributions(ds, "A", 500.0, quantity="R")


def test_spectra(ds):
    fig = plot_spectra(ds)
    ax_R, ax_T = fig.axes
    # R: plate A at 3 incidences, plate B at 2 (45 degrees unmeasured); T: 3 + 3
    assert len(ax_R.get_lines()) == 5
    assert len(ax_T.get_lines()) == 6
    x, y = ax_R.get_lines()[0].get_data()
    np.testing.assert_array_equal(x, [500.0, 600.0])
    np.testing.assert_array_equal(y, ds["R"].sel(plate="A", incidence_deg=0.0).values)
    assert png_bytes(fig).startswith(b"\x89PNG")


def test_spectra_without_integrals():
    brdf = np.full((1, 1, 1, 2, 1), 0.1)
    ds = make_dataset({"A": 2.0}, [550.0], incidence_deg=[10.0], theta_deg=[30.0, 40.0], phi_deg=[0.0], BRDF=brdf)
    fig = plot_spectra(ds)
    assert all(len(ax.get_lines()) == 0 for ax in fig.axes)
    assert "no R data" in fig.axes[0].texts[0].get_text()


# ----------------------------------------------------------------------------- fit results

import xarray as xr

from vsjax._phase import ghg_mean_cosine
from vsjax.plot import plot_fit_distributions, plot_fit_integrals, plot_fit_spectra

FIT_WL = np.array([500.0, 550.0, 600.0, 650.0])
CONFIGS = ["h1.55@10", "h1.55@45", "h3.15@10"]


def fit_result(done=(True, True, False, True), gamma_searched=True, status=None):
    """A result dataset as `vsjax fit` writes it, made by hand; NaN where not done."""
    W, C = FIT_WL.size, len(CONFIGS)
    done = np.asarray(done, bool)
    rng = np.random.default_rng(7)

    def per_wl(values):
        return ("wavelength_nm", np.where(done, values, np.nan))

    R_E = rng.uniform(0.2, 0.4, (W, C))
    T_E = rng.uniform(0.4, 0.6, (W, C))
    gi = np.stack([np.full(W, 2.2), np.full(W, 2.6)], axis=1)
    if not gamma_searched:
        gi[:] = np.nan
    gi[~done] = np.nan
    per = lambda a: (("wavelength_nm", "config"), np.where(done[:, None], a, np.nan))
    status = np.array(status if status is not None else ["converged"] * W, dtype=object)
    status[~done] = ""
    return xr.Dataset(
        dict(
            mu=per_wl(0.12 + 0.0002 * (FIT_WL - 500)), kappa=per_wl(1e-3 * (500 / FIT_WL) ** 2),
            g=per_wl(np.full(W, 0.7)), gamma=per_wl(np.full(W, 2.4)),
            mean_cosine=per_wl(np.full(W, 0.78)), phi=per_wl(np.array([1e-4, 2e-4, 5e-4, 3e-4])),
            R_E=per(R_E), T_E=per(T_E), R_T=per(R_E * 1.01), T_T=per(T_E * 0.99),
            R_stderr=per(np.full((W, C), 0.002)), T_stderr=per(np.full((W, C), 0.003)),
            done=("wavelength_nm", done), status=("wavelength_nm", status.astype(str)),
            gamma_interval=(("wavelength_nm", "bound"), gi),
        ),
        coords=dict(wavelength_nm=FIT_WL, config=CONFIGS, bound=["low", "high"]),
    )


@pytest.fixture(scope="module")
def truth_ds():
    R = np.full((1, FIT_WL.size, 1), 0.3)
    return make_dataset({"h1.55": 1.55}, FIT_WL, incidence_deg=[10.0], R=R,
                        true_mu=0.12 + 0.0002 * (FIT_WL - 500), true_kappa=1e-3 * (500 / FIT_WL) ** 2,
                        true_g=0.7, true_gamma=2.4)


def labels(ax):
    return [line.get_label() for line in curves(ax)]


def legend(ax):
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_fit_spectra_with_truth(truth_ds):
    res = fit_result()
    fig = plot_fit_spectra(res, truth_ds)
    assert isinstance(fig, Figure)
    ax_mu, ax_kappa, ax_g, ax_gamma, ax_phi = fig.axes
    assert len(fig.axes) == 5
    assert labels(ax_mu) == ["fit", "truth"] and "mm" in ax_mu.get_ylabel()
    assert labels(ax_kappa) == ["fit", "truth"] and ax_kappa.get_yscale() == "log"
    assert labels(ax_g) == ["g", "g (truth)", "mean cosine", "mean cosine (truth)"]
    assert labels(ax_gamma) == ["fit", "truth"]
    assert labels(ax_phi) == ["Phi"] and ax_phi.get_yscale() == "log"
    # only the finished wavelengths, with their values
    x, y = ax_mu.get_lines()[0].get_data()
    np.testing.assert_array_equal(x, FIT_WL[[0, 1, 3]])
    np.testing.assert_array_equal(y, res["mu"].values[[0, 1, 3]])
    # the truth dashed, over the dataset's wavelengths; the mean cosine from (g, Gamma)
    truth = curves(ax_g)[3]
    assert truth.get_linestyle() == "--"
    np.testing.assert_allclose(truth.get_ydata(), float(ghg_mean_cosine(0.7, 2.4)), rtol=1e-12)
    # the Gamma interval as a band
    assert len(ax_gamma.collections) == 1
    assert "truth" in fig.get_suptitle()
    assert png_bytes(fig).startswith(b"\x89PNG")


def test_fit_spectra_without_truth_gamma_fixed_and_not_converged():
    res = fit_result(gamma_searched=False, status=["converged", "max_restarts", "", "converged"])
    fig = plot_fit_spectra(res)
    ax_mu, ax_kappa, ax_g, ax_gamma, ax_phi = fig.axes
    assert labels(ax_mu) == ["fit"] and labels(ax_g) == ["g", "mean cosine"]
    assert len(ax_gamma.collections) == 0  # Gamma fixed: no interval
    assert labels(ax_phi) == ["Phi", "not converged"]
    np.testing.assert_array_equal(curves(ax_phi)[1].get_xdata(), [550.0])
    assert "truth" not in fig.get_suptitle()
    png_bytes(fig)


def test_fit_spectra_edge_cases():
    # one finished wavelength: the interval as a bar, not a zero-width band
    fig = plot_fit_spectra(fit_result(done=(False, True, False, False)))
    ax_gamma = fig.axes[3]
    assert len(ax_gamma.collections) == 1 and labels(ax_gamma) == ["fit"]
    png_bytes(fig)
    # nothing finished: empty panels that say so
    fig = plot_fit_spectra(fit_result(done=(False,) * 4))
    assert len(fig.axes) == 5
    assert all("no finished wavelengths" in ax.texts[0].get_text() for ax in fig.axes)
    png_bytes(fig)


def test_fit_integrals():
    res = fit_result()
    fig = plot_fit_integrals(res)
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 4  # two plates x (R, T)
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == ["h1.55: R", "h1.55: T", "h3.15: R", "h3.15: T"]
    ax = fig.axes[0]
    assert legend(ax) == ["10 deg measured", "10 deg model", "45 deg measured", "45 deg model"]
    assert legend(fig.axes[3]) == ["10 deg measured", "10 deg model"]
    assert len(curves(ax)) == 2  # the measured points; the model lines belong to the error bars
    measured = curves(ax)[0]
    assert measured.get_linestyle() == "None"
    np.testing.assert_array_equal(measured.get_xdata(), FIT_WL[[0, 1, 3]])
    np.testing.assert_array_equal(measured.get_ydata(), res["R_E"].values[[0, 1, 3], 0])
    # the model with 2-sigma error bars: one bar per finished wavelength, 2 x 0.002 long
    assert len(ax.containers) == 2
    bars = ax.containers[0].lines[2][0]
    segs = bars.get_segments()
    assert len(segs) == 3
    np.testing.assert_allclose([s[1, 1] - s[0, 1] for s in segs], 4 * 0.002, rtol=1e-12)
    # the same colour for the measured points and the model of one incidence
    model_line = ax.containers[0].lines[0]
    np.testing.assert_array_equal(model_line.get_ydata(), res["R_T"].values[[0, 1, 3], 0])
    assert measured.get_color() == model_line.get_color() != curves(ax)[1].get_color()
    png_bytes(fig)


def test_fit_integrals_missing_pieces():
    res = fit_result(done=(False, True, False, False)).drop_vars(["T_E"])
    res = res.assign_coords(config=["A@10", "B", "A@20"])  # a label without an angle
    fig = plot_fit_integrals(res)
    assert [ax.get_title() for ax in fig.axes] == ["A: R", "A: T", "B: R", "B: T"]
    assert legend(fig.axes[1]) == ["10 deg model", "20 deg model"]  # no T_E
    assert legend(fig.axes[2]) == ["B measured", "B model"]
    png_bytes(fig)


def test_fit_distributions(ds):
    model = ds.copy(deep=True)
    model["BRDF"] = model["BRDF"] * 1.1
    model["BRDF"][:, :, 2] = np.nan  # the model lacks 45 degrees
    fig = plot_fit_distributions(ds, model, "B", 600.0, quantity="BRDF")
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    assert labels(ax) == ["20 deg, measured", "20 deg, model", "45 deg, measured"]
    points, line = curves(ax)[:2]
    assert points.get_linestyle() == "None" and line.get_linestyle() == "-"
    assert points.get_color() == line.get_color()
    f = ds["BRDF"].sel(plate="B", wavelength_nm=600.0, incidence_deg=20.0).values
    np.testing.assert_array_equal(points.get_xdata(), np.concatenate([-THETA[::-1], THETA]))
    np.testing.assert_array_equal(points.get_ydata(), np.concatenate([f[::-1, 2], f[:, 0]]))
    np.testing.assert_allclose(line.get_ydata(), 1.1 * np.concatenate([f[::-1, 2], f[:, 0]]))
    assert "600 nm" in ax.get_title() and "3.15 mm" in ax.get_title()
    png_bytes(fig)


def test_fit_distributions_btdf_log_and_other_grid(ds):
    # a model on a finer theta grid, one wavelength only
    theta = np.arange(0.0, 90.0, 5.0)
    btdf = np.full((2, 1, INCIDENCE.size, theta.size, PHI.size), 0.2)
    model = make_dataset({"A": 1.55, "B": 3.15}, [610.0], incidence_deg=INCIDENCE, theta_deg=theta,
                         phi_deg=PHI, BTDF=btdf)
    fig = plot_fit_distributions(ds, model, "A", 600.0, quantity="BTDF", log=True)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    assert len(labels(ax)) == 6
    assert curves(ax)[1].get_xdata().size == 2 * theta.size
    assert "model 610 nm" in ax.get_title()
    png_bytes(fig)


def test_fit_distributions_errors(ds):
    with pytest.raises(ValueError, match="quantity must be one of"):
        plot_fit_distributions(ds, ds, "A", 500.0, quantity="R")
    with pytest.raises(ValueError, match="plate 'C' is not in the measured dataset"):
        plot_fit_distributions(ds, ds, "C", 500.0)
    with pytest.raises(ValueError, match="plate 'A' is not in the model dataset"):
        plot_fit_distributions(ds, ds.sel(plate=["B"]), "A", 500.0)
    with pytest.raises(ValueError, match="the model dataset has no BTDF"):
        plot_fit_distributions(ds, ds.drop_vars(["BTDF", "BTDF_rel_uncertainty"]), "A", 500.0, quantity="BTDF")
