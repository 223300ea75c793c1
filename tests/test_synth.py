"""The virtual-sample generator: forward model, instrument mask, noise model, dataset.

- With the noise off, every value is bitwise `vsjax.forward`'s (same seed,
  photons, steps, precision, grid, the configuration's stream), the delta functions spread over the bin that
  holds them and the distributions azimuth-averaged at normal incidence, as the
  generator's docstring states.
- Noise statistics: tolerances are Z = 4 standard errors of the statistic for
  the sample size at hand (the standard error of a mean, of a standard
  deviation, of a correlation coefficient), so a correct generator fails a
  check with probability ~6e-5; the seeds are fixed, so the outcome does not
  change from run to run.
- Small photon counts and a thin plate (h/mu = 3 to 3.75) keep the file fast.
  The module-scoped datasets hold one plate, so they and the reference
  `vsjax.forward` calls share two compiled shapes (azimuth tracked or not);
  the rough-front test (two plates, one batched call) compiles one more.
"""

import dataclasses
import json
import math

import numpy as np
import pytest
import xarray as xr

import vsjax
from vsjax._dataset import read_dataset, validate, write_csv, write_netcdf
from vsjax._synth import (
    Noise, PAPER_PLATES, add_noise, default_goniometer, face_spec, measurement_stream, pmma_like_truth, synthesize,
)

# a noisy virtual sample may have R + T above 1 by more than the declared accuracy
pytestmark = pytest.mark.filterwarnings("ignore:.*exceeds 1 by more than:vsjax._dataset.DataWarning")

Z = 4.0  # standard errors allowed in a statistical check
PHOTONS = 2000
STEPS = 300
PLATES = {"p1": 1.5}  # one plate: the shapes of `vsjax.forward`, compiled once for both
WAVELENGTHS = np.array([500.0, 575.0, 650.0])
# one array, two functions and one number: every form of a truth spectrum
TRUTH = dict(mu=np.array([0.4, 0.45, 0.5]), kappa=lambda w: 0.01 * (500.0 / w) ** 2,
             g=lambda w: 0.70 + 0.02 * (w - 500.0) / 150.0, gamma=2.4)
N_HOST = 1.49
BRDF_INC = (10.0, 45.0)
BTDF_INC = (0.0, 10.0)
INCIDENCES = (0.0, 10.0, 45.0)
GON = default_goniometer()


def synth(noise=Noise(), **kw):
    args = dict(n=N_HOST, brdf_incidences=BRDF_INC, btdf_incidences=BTDF_INC, photons=PHOTONS,
                steps=STEPS, seed=3, noise=noise)
    return synthesize(TRUTH, WAVELENGTHS, PLATES, **{**args, **kw})


@pytest.fixture(scope="module")
def clean():
    return synth()


@pytest.fixture(scope="module")
def reference():
    """`vsjax.forward` per (plate, wavelength, incidence), as the generator's settings give it."""
    mu, gamma = TRUTH["mu"], TRUTH["gamma"]
    out = {}
    for p, h in PLATES.items():
        for j, w in enumerate(WAVELENGTHS):
            for a in INCIDENCES:
                out[p, w, a] = vsjax.forward(
                    h, N_HOST, float(mu[j]), TRUTH["kappa"](w), TRUTH["g"](w), gamma, a,
                    photons=PHOTONS, steps=STEPS, seed=3, precision="float32", grid=GON.grid(),
                    stream=measurement_stream(h, w, a),
                )
    return out


@pytest.fixture(scope="module")
def scaled():
    return synth(Noise(scale_max=0.3, seed=11))


@pytest.fixture(scope="module")
def relative():
    return synth(Noise(rel=0.08, seed=12))


@pytest.fixture(scope="module")
def smoothed():
    return synth(Noise(rel=0.08, smoothing=4, seed=13))


def expected_distributions(e, a):
    """BRDF, BTDF of an Estimate as the instrument reads them: azimuth-averaged at
    normal incidence, the delta functions spread over their bin, the mask applied."""
    omega = GON.projected_solid_angle()
    out = []
    for quantity, f, delta in (("BRDF", e.brdf, e.R_specular), ("BTDF", e.btdf, e.T_direct)):
        f = np.asarray(f, float)
        if a == 0:
            f = np.broadcast_to(np.sum(f * omega, 1, keepdims=True) / omega.sum(1, keepdims=True), f.shape)
        f = f.copy()
        it, ip = GON.delta_bin(a)
        cells = (it, slice(None)) if a == 0 else (it, ip)
        f[cells] += float(delta) / omega[cells].sum()
        out.append(np.where(GON.mask(quantity, a), f, np.nan))
    return out


def same_bits(x, y):
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return np.array_equal(np.isnan(x), np.isnan(y)) and np.array_equal(
        x[~np.isnan(x)].view(np.int64), y[~np.isnan(y)].view(np.int64))


def ratio_points(noisy, clean, quantity):
    """noisy / clean per measured point with clean > 0, as (distribution index, theta, phi) -> ratio.

    At normal incidence one phi column only (the distribution is one value per theta)."""
    x, y = noisy[quantity].values, clean[quantity].values
    if quantity in ("BRDF", "BTDF"):
        normal = clean["incidence_deg"].values == 0
        x, y = x.copy(), y.copy()
        x[:, :, normal, :, 1:] = np.nan
        y[:, :, normal, :, 1:] = np.nan
    ok = np.isfinite(y) & (y > 0)
    return np.where(ok, x / np.where(ok, y, 1.0), np.nan)


# ----------------------------------------------------------------------------- noise off: forward exactly

def test_noise_off_is_forward_bitwise(clean, reference):
    """One test for everything that needs the reference runs, so that only one
    xdist worker compiles them."""
    omega = GON.projected_solid_angle()
    for (p, w, a), e in reference.items():
        at = dict(plate=p, wavelength_nm=w, incidence_deg=a)
        # integrating-sphere values
        sphere = vsjax.sphere_values(e)
        assert clean["R"].sel(at).item() == float(sphere["R"]) == float(e.R)
        assert clean["T"].sel(at).item() == float(sphere["T"]) == float(e.T)
        # bins, where measured
        brdf, btdf = expected_distributions(e, a)
        for quantity, f, incs in (("BRDF", brdf, BRDF_INC), ("BTDF", btdf, BTDF_INC)):
            got = clean[quantity].sel(at).values
            assert same_bits(got, f) if a in incs else np.isnan(got).all(), (quantity, p, w, a)
        # the measured grid integrates to what the instrument model reports
        # (delta functions included where their bin is measured, azimuth average kept)
        gi = GON.integrals(e, a)
        for key, quantity, incs in (("R", "BRDF", BRDF_INC), ("T", "BTDF", BTDF_INC)):
            if a in incs:
                measured = GON.integrate(clean[quantity].sel(at).values, quantity, a)
                np.testing.assert_allclose(measured, float(gi[key]), rtol=1e-5, atol=1e-9)
    # the direct beam: in the bin [10, 12.5] x [0, 15] deg at 10 degrees ...
    e = reference["p1", 500.0, 10.0]
    it, ip = GON.delta_bin(10.0)
    assert (it, ip) == (4, 0) and GON.theta_edges[it] == 10.0
    f = clean["BTDF"].sel(plate="p1", wavelength_nm=500.0, incidence_deg=10.0).values
    assert float(e.T_direct) > 0.01
    assert f[it, ip] == float(e.btdf[it, ip]) + float(e.T_direct) / omega[it, ip]
    # ... and over the polar cap, every phi alike, at normal incidence
    e0 = reference["p1", 500.0, 0.0]
    f0 = clean["BTDF"].sel(plate="p1", wavelength_nm=500.0, incidence_deg=0.0).values
    assert np.all(f0[0] >= float(e0.T_direct) / omega[0].sum())


def test_values_are_physical(clean):
    for q in ("R", "T", "BRDF", "BTDF"):
        x = clean[q].values
        assert np.all(x[np.isfinite(x)] >= 0)
    total = clean["R"] + clean["T"]
    assert np.all((total > 0.5) & (total <= 1 + 1e-6))  # weak absorption


# ----------------------------------------------------------------------------- the instrument mask

def centre_angle_to_specular(a):
    """Angle (deg) between each bin centre and the specular direction (theta = a, phi = 0)."""
    t, p = (np.radians(x) for x in GON.bin_centres())
    s = math.radians(a)
    cosd = np.cos(t)[:, None] * math.cos(s) + np.sin(t)[:, None] * math.sin(s) * np.cos(p)[None, :]
    return np.degrees(np.arccos(np.clip(cosd, -1, 1)))


def half_diagonal_deg():
    """Largest angle (deg) from a bin centre to any point of the bin, bounded above."""
    t_e, p_e = np.asarray(GON.theta_edges), np.asarray(GON.phi_edges)
    dt = np.diff(t_e)[:, None] / 2
    dp = np.diff(p_e)[None, :] / 2 * np.sin(np.radians(t_e[1:]))[:, None]
    return np.hypot(dt, dp)


def test_mask_specular_cone_and_grazing(clean):
    theta, _ = GON.bin_centres()
    grazing = theta > 85.0
    cone = GON.specular_cone_deg
    for a in BRDF_INC:
        f = clean["BRDF"].sel(incidence_deg=a).values  # (plate, wl, theta, phi)
        unmeasured = np.isnan(f)
        assert np.all(unmeasured == unmeasured[:1, :1])  # the same mask everywhere
        m = unmeasured[0, 0]
        assert np.all(m[grazing])
        d = centre_angle_to_specular(a)
        inner = m[~grazing]
        assert np.all(inner[d[~grazing] < cone])  # inside the cone: not measured
        assert np.all(d[~grazing][inner] < cone + half_diagonal_deg()[~grazing][inner])  # only near it
        assert 1 <= inner.sum() <= 4
        np.testing.assert_array_equal(~m, GON.mask("BRDF", a))
    # the BTDF has no cone; grazing exits only
    for a in BTDF_INC:
        m = np.isnan(clean["BTDF"].sel(incidence_deg=a).values)
        assert np.all(m[..., grazing, :]) and not np.any(m[..., ~grazing, :])


def test_mask_normal_incidence(clean):
    assert np.isnan(clean["BRDF"].sel(incidence_deg=0.0).values).all()  # no BRDF at normal incidence
    f = clean["BTDF"].sel(incidence_deg=0.0).values
    measured = np.isfinite(f[..., 0])
    assert measured.sum() == len(PLATES) * WAVELENGTHS.size * 34
    assert np.all((f == f[..., :1]) | np.isnan(f))  # azimuth-independent
    assert np.all(np.isnan(f) == np.isnan(f[..., :1]))


def test_btdf_at_normal_incidence_stays_azimuth_independent_with_noise(smoothed, relative):
    for ds in (smoothed, relative):
        f = ds["BTDF"].sel(incidence_deg=0.0).values
        assert np.all((f == f[..., :1]) | np.isnan(f))


# ----------------------------------------------------------------------------- the noise model, directly

def test_scale_factor_uniform_mean_and_spread():
    noise = Noise(scale_max=0.3)
    rng = np.random.default_rng(1)
    n = 20_000
    f = np.array([noise.factors(rng, (3, 2)) for _ in range(n)])
    assert np.all(f == f[:, :1, :1])  # one factor per distribution (rel = 0)
    s = f[:, 0, 0]
    sigma = 0.3 / math.sqrt(3)
    assert s.min() >= 0.7 and s.max() <= 1.3
    assert abs(s.mean() - 1) < Z * sigma / math.sqrt(n)
    # SE of a standard deviation: sigma sqrt((kurtosis - 1) / (4 n)); 1.8 for a uniform
    assert abs(s.std(ddof=1) - sigma) < Z * sigma * math.sqrt(0.8 / (4 * n))


def test_relative_noise_mean_and_spread():
    rel = 0.1
    f = Noise(rel=rel).factors(np.random.default_rng(2), (50_000, 2))
    e = (f - 1).ravel()
    n = e.size
    assert abs(e.mean()) < Z * rel / math.sqrt(n)
    assert abs(e.std(ddof=1) - rel) < Z * rel / math.sqrt(2 * n)  # SE of a normal's sd
    # no smoothing: theta neighbours independent
    r = np.corrcoef(f[0::2, 0], f[1::2, 0])[0, 1]
    assert abs(r) < Z / math.sqrt(f.shape[0] // 2)


def test_smoothing_keeps_variance_and_correlates_neighbours():
    rel, k, n_theta, cols = 0.1, 5, 40, 5000
    f = Noise(rel=rel, smoothing=k).factors(np.random.default_rng(3), (n_theta, cols))
    e = (f - 1) / rel
    # columns are independent: per theta point, cols independent samples
    for i in (0, 1, 20, n_theta - 1):
        assert abs(e[i].std(ddof=1) - 1) < Z / math.sqrt(2 * cols), i
    for lag in range(1, k + 2):
        rho = max(k - lag, 0) / k
        r = np.corrcoef(e[10], e[10 + lag])[0, 1]
        assert abs(r - rho) < Z * (1 - rho**2) / math.sqrt(cols), lag
    # no wrap-around: the grazing points are not tied to the near-normal ones
    r = np.corrcoef(e[0], e[-1])[0, 1]
    assert abs(r) < Z / math.sqrt(cols)
    # the azimuth columns stay independent
    r = np.corrcoef(e[5, 0::2], e[5, 1::2])[0, 1]
    assert abs(r) < Z / math.sqrt(cols // 2)


def test_noise_seed_reproducible():
    a = Noise(rel=0.1, scale_max=0.2, smoothing=3, seed=5)
    x = a.factors(np.random.default_rng(a.seed), (10, 4))
    y = a.factors(np.random.default_rng(a.seed), (10, 4))
    np.testing.assert_array_equal(x, y)
    assert Noise().off and not Noise(rel=0.01).off and not Noise(scale_max=0.01).off


# ----------------------------------------------------------------------------- the noise model, through synthesize

def test_scale_noise_through_synthesize(scaled, clean):
    """rel = 0: noisy / clean is one constant per distribution, uniform in [0.7, 1.3]."""
    scales = []
    for q in ("R", "T"):
        r = ratio_points(scaled, clean, q).ravel()
        assert np.isfinite(r).all()
        assert np.unique(r).size > 1  # each integral value has its own factor
        scales += r.tolist()
    for q in ("BRDF", "BTDF"):
        r = ratio_points(scaled, clean, q)
        for idx in np.ndindex(r.shape[:3]):
            x = r[idx][np.isfinite(r[idx])]
            if x.size:
                np.testing.assert_allclose(x, x[0], rtol=1e-12)
                scales.append(x[0])
    s = np.array(scales)
    n = s.size
    assert n == 2 * len(PLATES) * WAVELENGTHS.size * len(INCIDENCES) + 2 * len(PLATES) * WAVELENGTHS.size * 2
    sigma = 0.3 / math.sqrt(3)
    assert s.min() >= 0.7 and s.max() <= 1.3
    assert abs(s.mean() - 1) < Z * sigma / math.sqrt(n)
    assert abs(s.std(ddof=1) - sigma) < Z * sigma * math.sqrt(0.8 / (4 * n))


def test_relative_noise_through_synthesize(relative, clean):
    rel = 0.08
    e = np.concatenate([ratio_points(relative, clean, q).ravel() for q in ("R", "T", "BRDF", "BTDF")])
    e = (e[np.isfinite(e)] - 1) / rel
    n = e.size
    assert n > 2000
    assert abs(e.mean()) < Z / math.sqrt(n)
    assert abs(e.std(ddof=1) - 1) < Z / math.sqrt(2 * n)


def test_smoothing_through_synthesize(smoothed, clean):
    """k = 4: unit variance per point; theta neighbours correlated by 3/4, lag 4 by 0.

    For an MA(k - 1) series with autocorrelations rho_j, the sample variance has
    variance (2 / n) sum over all lags of rho_j^2 and, beyond lag k - 1, a
    sample autocorrelation has variance (1 + 2 sum_{j<k} rho_j^2) / n (Bartlett).
    The lag-1 correlation uses pairs k + 1 apart along theta, which share no
    underlying normal: the standard error of independent pairs, (1 - rho^2)/sqrt(n)."""
    rel, k = 0.08, 4
    rows = []
    for q in ("BRDF", "BTDF"):
        e = (ratio_points(smoothed, clean, q) - 1) / rel  # (plate, wl, inc, theta, phi)
        rows.append(np.moveaxis(e, 3, -1).reshape(-1, e.shape[3]))  # one row per (distribution, phi)
    e = np.concatenate(rows)
    e = e[np.isfinite(e).any(axis=1)]
    x = e[np.isfinite(e)]
    rho2 = 1 + 2 * sum(((k - j) / k) ** 2 for j in range(1, k))
    assert abs(x.std(ddof=1) - 1) < Z * math.sqrt(rho2 / (2 * x.size))

    def pairs(lag, step):
        a = e[:, 0:-lag:step]
        b = e[:, lag::step][:, : a.shape[1]]
        ok = np.isfinite(a) & np.isfinite(b)
        return a[ok], b[ok]

    a, b = pairs(1, k + 1)
    rho = (k - 1) / k
    assert abs(np.corrcoef(a, b)[0, 1] - rho) < Z * (1 - rho**2) / math.sqrt(a.size), a.size
    a, b = pairs(k, 1)
    assert abs(np.corrcoef(a, b)[0, 1]) < Z * math.sqrt(rho2 / a.size), a.size


def test_noise_same_mc_seed_same_walks(relative, scaled, clean):
    """The noise never touches which points are measured."""
    for ds in (relative, scaled):
        for q in ("R", "T", "BRDF", "BTDF"):
            assert np.array_equal(np.isnan(ds[q].values), np.isnan(clean[q].values))
    assert json.loads(relative.attrs["noise"]) == dict(rel=0.08, scale_max=0.0, smoothing=1, seed=12)


@pytest.mark.parametrize("fixture", ["relative", "scaled", "smoothed"])
def test_add_noise_is_synthesize_with_noise(fixture, clean, request):
    """Noise added afterwards is bitwise the noise synthesize adds (same draws),
    and a noisy dataset is refused."""
    noisy = request.getfixturevalue(fixture)
    again = add_noise(clean, Noise(**json.loads(noisy.attrs["noise"])))
    for q in ("R", "T", "BRDF", "BTDF"):
        assert same_bits(again[q].values, noisy[q].values), q
    assert again.attrs["noise"] == noisy.attrs["noise"]
    with pytest.raises(ValueError, match="already has noise"):
        add_noise(noisy, Noise(rel=0.01))


# ----------------------------------------------------------------------------- the dataset

def test_dataset_schema_and_attrs(clean):
    assert validate(clean).ok
    np.testing.assert_array_equal(clean["incidence_deg"].values, INCIDENCES)
    np.testing.assert_array_equal(clean["theta_deg"].values, GON.bin_centres()[0])
    np.testing.assert_array_equal(clean["phi_deg"].values, GON.bin_centres()[1])
    np.testing.assert_array_equal(clean["thickness_mm"].values, list(PLATES.values()))
    assert clean["plate"].values.tolist() == list(PLATES)
    np.testing.assert_array_equal(clean["true_mu"].values, TRUTH["mu"])
    np.testing.assert_array_equal(clean["true_kappa"].values, [TRUTH["kappa"](w) for w in WAVELENGTHS])
    np.testing.assert_array_equal(clean["true_g"].values, [TRUTH["g"](w) for w in WAVELENGTHS])
    np.testing.assert_array_equal(clean["true_gamma"].values, np.full(WAVELENGTHS.size, 2.4))
    assert clean["true_mu"].attrs["units"] == "mm"
    np.testing.assert_array_equal(clean["n"].values, np.full(WAVELENGTHS.size, N_HOST))
    assert json.loads(clean.attrs["noise"]) == dataclasses.asdict(Noise())
    inst = json.loads(clean.attrs["instrument"])
    assert inst["specular_cone_deg"] == 2.0 and inst["theta_max_deg"] == 85.0
    assert inst["brdf_at_normal_incidence"] is False
    assert inst["theta_edges"] == list(GON.theta_edges) and inst["phi_edges"] == list(GON.phi_edges)
    assert json.loads(clean.attrs["true_relief"]) == {"front": "smooth", "back": "smooth"}
    s = json.loads(clean.attrs["metadata"])["synth_settings"]
    assert (s["photons"], s["steps"], s["seed"], s["precision"]) == (PHOTONS, STEPS, 3, "float32")
    assert s["vsjax_version"] == vsjax.__version__
    assert s["brdf_incidences"] == list(BRDF_INC) and s["btdf_incidences"] == list(BTDF_INC)
    assert clean.attrs["declared_rel_accuracy"] == 0.07


@pytest.mark.parametrize("suffix", [".csv", ".nc"])
def test_dataset_round_trip(relative, tmp_path, suffix):
    path = tmp_path / f"synth{suffix}"
    (write_csv if suffix == ".csv" else write_netcdf)(relative, path)
    back = read_dataset(path)
    back.attrs.pop("validation_warnings")
    xr.testing.assert_identical(back, relative)
    for q in ("R", "T", "BRDF", "BTDF"):
        assert same_bits(back[q].values, relative[q].values)


def test_dataset_without_brdf(clean):
    ds = synth(brdf_incidences=(), btdf_incidences=BTDF_INC)  # the shapes of `clean`: no new compile
    assert "BRDF" not in ds and "BTDF" in ds and validate(ds).ok
    np.testing.assert_array_equal(ds["incidence_deg"].values, BTDF_INC)
    assert same_bits(ds["BTDF"].values, clean["BTDF"].sel(incidence_deg=list(BTDF_INC)).values)


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("truth, match", [
    ({k: v for k, v in TRUTH.items() if k != "kappa"}, r"truth: missing \['kappa'\]"),
    ({**TRUTH, "kapa": 0.1}, r"truth: unknown keys \['kapa'\]"),
    ({**TRUTH, "mu": np.array([0.4, 0.5, np.nan])}, "truth mu: need one finite value per wavelength"),
    ({**TRUTH, "g": lambda w: math.inf}, "truth g: need one finite value"),
    ({**TRUTH, "mu": np.array([0.4, 0.5])}, "truth mu: need a number, one number per wavelength"),
    ({**TRUTH, "gamma": "big"}, "truth gamma: need a number"),
    ({**TRUTH, "g": 1.2}, r"truth g = 1.2 at 500 nm: must be in \(-1, 1\)"),
    ({**TRUTH, "kappa": lambda w: -0.1 if w > 600 else 0.0}, r"truth kappa = -0.1 at 650 nm: must be in \[0, 1\]"),
])
def test_bad_truth(truth, match):
    with pytest.raises(ValueError, match=match):
        synthesize(truth, WAVELENGTHS, PLATES, photons=10, steps=10)


def test_bad_host_index_and_incidences():
    with pytest.raises(ValueError, match=r"^n = 0.9 at 500 nm: must be >= 1"):
        synthesize(TRUTH, WAVELENGTHS, PLATES, n=0.9, photons=10, steps=10)
    with pytest.raises(ValueError, match="^n: need one finite value"):
        synthesize(TRUTH, WAVELENGTHS, PLATES, n=lambda w: math.nan, photons=10, steps=10)
    with pytest.raises(ValueError, match="brdf_incidences"):
        synthesize(TRUTH, WAVELENGTHS, PLATES, brdf_incidences=("ten",), photons=10, steps=10)
    with pytest.raises(ValueError, match="noise"):
        synthesize(TRUTH, WAVELENGTHS, PLATES, noise={"rel": 0.1}, photons=10, steps=10)


@pytest.mark.parametrize("fields, name", [
    (dict(rel=-0.1), "rel"), (dict(rel=math.nan), "rel"), (dict(rel="0.1"), "rel"), (dict(rel=None), "rel"),
    (dict(scale_max=0.5), "scale_max"), (dict(scale_max=-0.01), "scale_max"), (dict(scale_max=math.nan), "scale_max"),
    (dict(scale_max="x"), "scale_max"),
    (dict(smoothing=0), "smoothing"), (dict(smoothing=2.0), "smoothing"), (dict(smoothing=True), "smoothing"),
    (dict(seed=-1), "seed"), (dict(seed=1.5), "seed"),
])
def test_bad_noise_fields(fields, name):
    with pytest.raises(ValueError, match=f"^noise {name} = "):
        Noise(**fields)


# ----------------------------------------------------------------------------- rough front, helpers

def test_rough_front_specular_peak_outside_the_cone():
    """Beckmann RMS slope 0.1: the mirror reflection spreads over about 10 degrees,
    mostly outside the 2-degree cone (5000 photons: ~30 per bin near the peak).
    Two plates: one batched call, each plate its own values."""
    front = vsjax.Rough(vsjax.Beckmann(0.1))
    a = 45.0
    ds = synthesize({**TRUTH, "mu": 0.4}, WAVELENGTHS[:1], {"thin": 1.0, "thick": 2.0}, n=N_HOST, front=front,
                    brdf_incidences=(a,), btdf_incidences=(), photons=5000, steps=STEPS, seed=3)
    assert validate(ds).ok
    assert json.loads(ds.attrs["true_relief"]) == {"front": "beckmann:0.1", "back": "smooth"}
    assert json.loads(ds.attrs["metadata"])["synth_settings"]["front"] == "beckmann:0.1"
    assert ds["plate"].values.tolist() == ["thin", "thick"]
    np.testing.assert_array_equal(ds["thickness_mm"].values, [1.0, 2.0])
    T, R = ds["T"].values[:, 0, 0], ds["R"].values[:, 0, 0]
    assert T[0] > T[1] and R[0] < R[1]  # the thicker plate passes less and reflects more
    f = ds["BRDF"].sel(plate="thin").values[0, 0]
    d = centre_angle_to_specular(a)
    near, far = (d > 2.0) & (d < 12.0), (d > 30.0) & (d < 60.0)
    assert np.isfinite(f[near]).sum() >= 4 and np.isnan(f[d < GON.specular_cone_deg]).all()
    assert np.nanmean(f[near]) > 4 * np.nanmean(f[far])  # a peak beside the cone, over the diffuse light
    # the brightest measured bin is next to the specular direction, forward side
    it, ip = np.unravel_index(np.nanargmax(f), f.shape)
    assert ip <= 1 and abs(GON.bin_centres()[0][it] - a) < 10.0


def test_face_spec_and_defaults():
    assert face_spec(vsjax.Smooth()) == "smooth"
    assert face_spec(vsjax.Rough(vsjax.Beckmann(0.1))) == "beckmann:0.1"
    assert face_spec(vsjax.Rough(vsjax.GGX(0.25))) == "ggx:0.25"
    assert PAPER_PLATES == {"h1.55": 1.55, "h1.98": 1.98, "h3.15": 3.15}
    gon = default_goniometer()
    assert gon.shape == (36, 12) and gon.specular_cone_deg == 2.0
    truth = pmma_like_truth()
    mu = np.array([truth["mu"](w) for w in (450.0, 560.0, 700.0)])
    assert np.all(np.diff(mu) > 0) and mu[1] == pytest.approx(0.125)
    assert truth["gamma"](500.0) == 2.4
