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
