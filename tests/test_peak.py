"""Relief from the specular peak (vsjax._peak).

References: (a) the analytic single-scattering peak D F G1 G1 / (4 cos cos) of
Beckmann and GGX reliefs (the same formula the module fits, evaluated with the
analytic D and G1 of `_relief.py`) over a flat base, the 2-degree cone removed;
(b, c) a virtual plate simulated by `vsjax.forward_batch` (the Monte Carlo walk
with a rough Beckmann front face; multiple bounces on the relief and the volume
base included), its BRDF masked by `vsjax.Goniometer`'s 2-degree cone and given
7 percent multiplicative Gaussian noise, as the paper's instrument declares.

Figures (measured 2026, seeds fixed; see the tests for the exact definitions):
(a) max relative error of D over the constrained slope angles where D >= 1e-2
D(0): 2.8e-2 (Beckmann 0.03, the narrowest: 0.25-degree nodes), below 1.1e-2
otherwise; the extrapolated core within 5e-3; tolerances 5e-2 and 3e-2.
(b) alpha = 0.06, 600k photons at 10 degrees: relative RMS error of D over the
table's angles where D >= 1e-2 D(0) 0.067 (0.05 to 0.11 over 3 Monte Carlo x 2
noise seeds; the tail at the 1-percent level is the worst part), where
D >= 0.1 D(0) 0.056 (0.04 to 0.085); RMS slope within 0.7 percent (at most 3);
tolerances 0.2, 0.12 and 6 percent.  (c) peak residuals at 20 and 30 degrees
0.22 and 0.16 for the recovered relief (at most 0.22 over the seeds), 0.45 and
0.43 when its slopes are scaled by 1.5 (at least 0.42); required: below 0.3,
and at least 1.5 times larger for the wrong relief.
"""

import io
import math

import jax.numpy as jnp
import numpy as np
import pytest

import vsjax
from vsjax import _peak
from vsjax._relief import Tabulated

N_HOST = 1.495
INCIDENCE = np.array([10.0, 20.0, 30.0])


def _psi_deg(theta_deg, phi_deg, incidence_deg):
    s = math.radians(incidence_deg)
    T, P = np.meshgrid(np.radians(theta_deg), np.radians(phi_deg), indexing="ij")
    c = math.sin(s) * np.sin(T) * np.cos(P) + math.cos(s) * np.cos(T)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def _analytic_peak(relief, theta_deg, phi_deg, incidence_deg, n):
    """D F G1(i) G1(o) / (4 cos i cos o) at points, written out independently."""
    s = math.radians(incidence_deg)
    T, P = np.meshgrid(np.radians(theta_deg), np.radians(phi_deg), indexing="ij")
    o = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)])
    i = np.array([-math.sin(s), 0.0, math.cos(s)])[:, None, None]
    h = i + o
    h = h / np.linalg.norm(h, axis=0)
    c = np.sum(i * h, axis=0)
    D = np.asarray(relief.D(jnp.asarray(h[2])))
    F = np.asarray(vsjax.fresnel_r(jnp.asarray(c), 1.0, n))
    G = float(relief.G1(jnp.asarray(math.cos(s)))) * np.asarray(relief.G1(jnp.asarray(np.cos(T))))
    return D * F * G / (4 * math.cos(s) * np.cos(T))


def _point_data(relief, base=0.15, cone=2.0):
    theta = np.arange(0.25, 60.0, 0.5)
    phi = np.arange(0.0, 180.1, 2.5)
    out = []
    for a in INCIDENCE:
        f = base + _analytic_peak(relief, theta, phi, a, N_HOST)
        f[_psi_deg(theta, phi, a) < cone] = np.nan
        out.append(f)
    return theta, phi, np.array(out)


def _true_density(relief, theta_m_deg):
    return np.asarray(relief.D(jnp.asarray(np.cos(np.radians(theta_m_deg)))))


@pytest.mark.parametrize("relief", [vsjax.Beckmann(0.03), vsjax.Beckmann(0.05), vsjax.Beckmann(0.1),
                                    vsjax.GGX(0.03), vsjax.GGX(0.05), vsjax.GGX(0.1)],
                         ids=lambda r: f"{type(r).__name__}-{float(r.alpha):g}")
def test_noise_free_peak_gives_back_the_relief(relief):
    theta, phi, data = _point_data(relief)
    fit = _peak.recover_relief(theta, phi, data, INCIDENCE, N_HOST, step_deg=0.25, smoothing=1e-2, tol=1e-4)
    assert fit.converged
    want = _true_density(relief, fit.theta_m_deg)
    lo, hi = fit.constrained_deg
    assert lo <= 1.25  # the cone hides slopes below about 1 degree, no more
    seen = (fit.theta_m_deg >= lo) & (fit.theta_m_deg <= hi) & (want >= 1e-2 * want[0])
    assert np.max(np.abs(fit.density[seen] / want[seen] - 1)) < 5e-2
    core = fit.theta_m_deg < fit.core_deg
    assert np.max(np.abs(fit.density[core] / want[core] - 1)) < 3e-2
    assert abs(fit.mass - 1) < 2e-2
    if isinstance(relief, vsjax.Beckmann):
        assert abs(fit.alpha_rms / float(relief.alpha) - 1) < 1e-2
    assert all(r < 2e-2 for r in fit.residual.values())
    assert set(fit.residual) == {10.0, 20.0, 30.0}
    # the table is a relief of its own
    tab = fit.relief()
    assert isinstance(tab, Tabulated)
    np.testing.assert_allclose(np.asarray(tab.density), fit.density, rtol=1e-12)


def _rescaled(tab, s):
    """The relief with every slope multiplied by s (P22(r) -> P22(r / s) / s^2)."""
    t = np.radians(tab.theta_m_deg)
    t0 = np.arctan(np.tan(t) / s)
    p22 = np.asarray(tab.D(jnp.asarray(np.cos(t0)))) * np.cos(t0) ** 4 / s**2
    return Tabulated(tab.theta_m_deg, p22 / np.cos(t) ** 4)


def test_virtual_plate_relief_is_recovered_and_checked():
    """(b) and (c) on one simulation: the paper's PMMA-like plate with a
    Beckmann front (alpha 0.06) and a smooth back, 1-degree bins to 45 degrees
    (5-degree phi bins near the plane of incidence), the 2-degree cone masked, 7
    percent noise; the relief recovered at 10 degrees, checked at 20 and 30."""
    alpha = 0.06
    theta_edges = tuple(float(t) for t in range(0, 45)) + tuple(float(t) for t in range(45, 91, 5))
    phi_edges = tuple(float(p) for p in range(0, 60, 5)) + tuple(float(p) for p in range(60, 181, 15))
    gon = vsjax.Goniometer(incidence_deg=tuple(INCIDENCE), theta_edges=theta_edges, phi_edges=phi_edges,
                           specular_cone_deg=2.0)
    cases = [dict(thickness=1.5, n=N_HOST, mu=0.1, kappa=0.003, g=0.7, incidence=a) for a in INCIDENCE]
    estimates = vsjax.forward_batch(
        cases, photons=[600_000, 200_000, 200_000], steps=2000, precision="float32", grid=gon.grid(),
        lanes=8192, seed=0, front=vsjax.Rough(vsjax.Beckmann(alpha)),
    )
    rng = np.random.default_rng(7)
    data = np.array([np.asarray(e.brdf, dtype=float) for e in estimates])
    data *= 1 + 0.07 * rng.standard_normal(data.shape)
    for k, a in enumerate(INCIDENCE):
        data[k][~gon.mask("BRDF", a)] = np.nan
    theta, phi = gon.bin_centres()
    fit = _peak.recover_relief(theta, phi, data, INCIDENCE, N_HOST, theta_edges=theta_edges, phi_edges=phi_edges)
    # (b) the slope density, against the true Beckmann D at the table's angles
    want = _true_density(vsjax.Beckmann(alpha), fit.theta_m_deg)
    for level, tol in ((1e-2, 0.2), (1e-1, 0.12)):
        sel = want >= level * want.max()
        rel = fit.density[sel] / want[sel] - 1
        assert math.sqrt(np.mean(rel**2)) < tol, (level, rel)
    assert abs(fit.alpha_rms / alpha - 1) < 0.06
    assert fit.converged and fit.iterations < 30
    # (c) the checks: small for the recovered relief, clearly larger for a wrong one
    right = fit.residual
    wrong = _peak.check_relief(_rescaled(fit.relief(), 1.5), theta, phi, data, INCIDENCE, N_HOST,
                               check_incidence_deg=(20.0, 30.0), theta_edges=theta_edges, phi_edges=phi_edges)
    for a in (20.0, 30.0):
        assert right[a] < 0.3
        assert wrong[a] > 1.5 * right[a], (a, right[a], wrong[a])
    again = _peak.check_relief(fit.relief(), theta, phi, data, INCIDENCE, N_HOST,
                               theta_edges=theta_edges, phi_edges=phi_edges)
    for a in INCIDENCE:
        assert again[a] == pytest.approx(right[a], rel=1e-9)


def _dataset():
    """Two plates, two wavelengths; the thin plate (B) has the Beckmann 0.05
    relief, the thick one (A) a different one that must not be used."""
    import xarray as xr

    theta, phi, thin_lo = _point_data(vsjax.Beckmann(0.05), base=0.1)
    _, _, thin_hi = _point_data(vsjax.Beckmann(0.05), base=0.2)
    _, _, thick = _point_data(vsjax.Beckmann(0.1), base=0.3)
    thin_hi[:, 5, :] = np.nan  # a row not measured at one wavelength
    brdf = np.stack([np.stack([thick, thick]), np.stack([thin_lo, thin_hi])])
    ds = xr.Dataset(
        {
            "BRDF": (("plate", "wavelength_nm", "incidence_deg", "theta_deg", "phi_deg"), brdf),
            "thickness_mm": (("plate",), np.array([3.15, 1.55])),
            "n": (("wavelength_nm",), np.array([1.49, 1.50])),
        },
        coords={"plate": ["A", "B"], "wavelength_nm": [500.0, 600.0], "incidence_deg": INCIDENCE,
                "theta_deg": theta, "phi_deg": phi},
    )
    return ds, theta, phi, thin_lo, thin_hi


def test_dataset_thinnest_plate_wavelength_average():
    ds, theta, phi, lo, hi = _dataset()
    fit = _peak.recover_relief_from_dataset(ds, step_deg=0.25, smoothing=1e-2)
    mean = 0.5 * (lo + hi)  # NaN where either wavelength is missing
    direct = _peak.recover_relief(theta, phi, mean, INCIDENCE, 1.495, step_deg=0.25, smoothing=1e-2)
    np.testing.assert_allclose(fit.density, direct.density, rtol=1e-9)
    assert fit.n == pytest.approx(1.495)
    want = _true_density(vsjax.Beckmann(0.05), fit.theta_m_deg)
    sel = want >= 1e-2 * want[0]
    assert np.max(np.abs(fit.density[sel] / want[sel] - 1)) < 0.1
    # one wavelength, a chosen plate, the index as an attribute
    one = _peak.recover_relief_from_dataset(ds.drop_vars("n").assign_attrs(n=1.495), plate="B",
                                            wavelength_nm=500.0, step_deg=0.25, smoothing=1e-2)
    solo = _peak.recover_relief(theta, phi, lo, INCIDENCE, 1.495, step_deg=0.25, smoothing=1e-2)
    np.testing.assert_allclose(one.density, solo.density, rtol=1e-9)
    with pytest.raises(ValueError, match="plate"):
        _peak.recover_relief_from_dataset(ds, plate="C")
    with pytest.raises(ValueError, match="host index"):
        _peak.recover_relief_from_dataset(ds.drop_vars("n"))
    with pytest.raises(ValueError, match="wavelength_nm"):
        _peak.recover_relief_from_dataset(ds, wavelength_nm=700.0)


def test_plot_peaks_makes_a_figure_without_pyplot_state():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    theta, phi, data = _point_data(vsjax.GGX(0.05))
    fit = _peak.recover_relief(theta, phi, data, INCIDENCE, N_HOST)
    before = plt.get_fignums()
    fig = _peak.plot_peaks(fit)
    assert isinstance(fig, Figure) and len(fig.axes) == 3
    assert plt.get_fignums() == before
    fig.savefig(io.BytesIO(), format="png")


def test_bad_inputs_are_rejected():
    theta, phi, data = _point_data(vsjax.Beckmann(0.05))
    with pytest.raises(ValueError, match="shape"):
        _peak.recover_relief(theta, phi, data[:, :-1], INCIDENCE, N_HOST)
    with pytest.raises(ValueError, match="fit_incidence_deg"):
        _peak.recover_relief(theta, phi, data, INCIDENCE, N_HOST, fit_incidence_deg=45.0)
    with pytest.raises(ValueError, match="check_incidence_deg"):
        _peak.recover_relief(theta, phi, data, INCIDENCE, N_HOST, check_incidence_deg=(60.0,))
    with pytest.raises(ValueError, match="n ="):
        _peak.recover_relief(theta, phi, data, INCIDENCE, 0.5)
    with pytest.raises(ValueError, match="too few"):
        _peak.recover_relief(theta, phi, np.full_like(data, np.nan), INCIDENCE, N_HOST)
    with pytest.raises(ValueError, match="edges"):
        _peak.recover_relief(theta, phi, data, INCIDENCE, N_HOST, theta_edges=np.arange(10.0))
