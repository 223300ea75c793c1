"""Virtual samples: what the instrument would measure for given parameters.

Protocol: `synthesize(truth, wavelength_nm, thickness_mm, ...)` runs the forward
model for every plate, wavelength and incidence angle on the goniometer's bins
and returns a dataset (`_dataset.py` schema) with

- BRDF at `brdf_incidences` (default 10, 20, 30, 45, 60 degrees) and BTDF at
  `btdf_incidences` (default 0 as well) on the goniometer's bins, as bin
  averages read at the bin centres, NaN where the instrument does not measure
  (the specular cone, grazing exits, the BRDF at normal incidence); the
  specular reflection and the direct beam of a smooth plate are spread over
  the bin that holds them (if their direction lies on the grid), as a finite
  aperture sees them; at normal incidence the distribution is averaged over
  azimuth (the delta functions then fill the polar cap);
- integral R and T at every incidence, as an integrating sphere reports them
  (everything included);
- the true parameter spectra as `true_mu`, `true_kappa`, `true_g`, `true_gamma`,
  and in the attributes the reliefs (`true_relief`), the noise model (`noise`),
  the instrument (`instrument`: cone, grazing limit, BRDF at normal
  incidence, bin edges) and the MC settings (`metadata["synth_settings"]`).

Each incidence angle is one `forward_batch` call over the plates, with the same
settings as `vsjax.forward` would use for one case, so with the noise off the
values are bitwise those of `vsjax.forward` (same seed, photons, steps,
precision, grid, and `stream=measurement_stream(h, wavelength, incidence)`).
Every measured configuration has its own random stream, named by the
configuration itself (so a slice regenerates the same walks): separate
measurements have independent MC errors, as real ones do.

Noise model (`Noise`, numpy generator seeded by `Noise.seed`): every measured
distribution (one plate, wavelength, incidence and quantity; each integral
value is its own distribution) is multiplied by a scale factor drawn uniformly
in [1 - scale_max, 1 + scale_max] (mean 1, standard deviation scale_max /
sqrt(3)), and every value by (1 + rel * e), e standard normal; with
`smoothing` = k > 1 the e of one distribution are a moving average over k
consecutive theta points of independent normals, divided by sqrt(k) so that
each e keeps unit variance (neighbours at lag j < k are correlated by
(k - j) / k; measurements that were smoothed have correlated errors).  At
normal incidence a distribution is azimuth-averaged, one value per theta, so
one e per theta serves every phi column.  Values are clipped at 0.  The
draws are made in a fixed order (R, then T, each value in (plate, wavelength,
incidence) order; then BRDF, then BTDF, each measured distribution in that
order), so one seed gives one noise realisation.
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from collections.abc import Callable, Mapping

import numpy as np

from ._estimate import forward_batch
from ._instrument import Goniometer
from ._interface import AbstractFace, Rough, Smooth
from ._version import __version__

PAPER_PLATES = {"h1.55": 1.55, "h1.98": 1.98, "h3.15": 3.15}
BRDF_INCIDENCES = (10.0, 20.0, 30.0, 45.0, 60.0)
BTDF_INCIDENCES = (0.0, 10.0, 20.0, 30.0, 45.0, 60.0)


# the virtual rig's measured exits (theta, phi), degrees
VIRTUAL_EXITS = (np.arange(1.25, 90.0, 2.5), np.arange(7.5, 180.0, 15.0))


def default_goniometer() -> Goniometer:
    """The virtual rig: exits every 2.5 degrees in theta and 15 in phi (bins
    centred on the measured points), the paper's incidences, a 2-degree cone."""
    return Goniometer.from_points(*VIRTUAL_EXITS, incidence_deg=BTDF_INCIDENCES)


@dataclasses.dataclass(frozen=True)
class Noise:
    """Measurement noise of a virtual sample (see the module docstring).

    - `rel`: relative standard deviation of each value, >= 0 (the paper: 0.07-0.10).
    - `scale_max`: half-width of the per-distribution scale factor, in [0, 0.5).
    - `smoothing`: moving-average width in theta points (1 = none).
    - `seed`: seed of the noise generator.
    """

    rel: float = 0.0
    scale_max: float = 0.0
    smoothing: int = 1
    seed: int = 0

    def __post_init__(self):
        if not (_is_real(self.rel) and np.isfinite(self.rel) and self.rel >= 0):
            raise ValueError(f"noise rel = {self.rel!r} must be a finite number >= 0")
        if not (_is_real(self.scale_max) and 0 <= self.scale_max < 0.5):
            raise ValueError(f"noise scale_max = {self.scale_max!r} must be a number in [0, 0.5)")
        if not (_is_int(self.smoothing) and self.smoothing >= 1):
            raise ValueError(f"noise smoothing = {self.smoothing!r} must be an integer >= 1")
        if not (_is_int(self.seed) and self.seed >= 0):
            raise ValueError(f"noise seed = {self.seed!r} must be an integer >= 0")

    @property
    def off(self) -> bool:
        return self.rel == 0 and self.scale_max == 0

    def factors(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """Multiplicative factors for one distribution of `shape` (theta first):
        one scale factor for all, times (1 + rel e) per value."""
        scale = rng.uniform(1 - self.scale_max, 1 + self.scale_max) if self.scale_max else 1.0
        k = self.smoothing
        if k > 1 and shape and shape[0] > 1:
            # NOTE: k - 1 extra normals before the first theta point, so that every
            # e is the mean of k independent ones (a circular average would tie
            # the grazing points to the near-normal ones)
            z = rng.standard_normal((shape[0] + k - 1, *shape[1:]))
            e = sum(z[j:j + shape[0]] for j in range(k)) / np.sqrt(k)
        else:
            e = rng.standard_normal(shape)
        return scale * (1 + self.rel * e)


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def face_spec(face: AbstractFace) -> str:
    """The command-line spelling of a face (`smooth`, `beckmann:A`, `ggx:A`, ...)."""
    if isinstance(face, Smooth):
        return "smooth"
    if isinstance(face, Rough):
        kind = type(face.relief).__name__.lower()
        alpha = float(np.asarray(face.relief.alpha))
        if kind not in ("beckmann", "ggx"):  # a table: no file name to give back
            return f"table (RMS slope {alpha:.6g})"
        return f"{kind}:{alpha:.6g}"
    return repr(face)


TRUTH_KEYS = ("mu", "kappa", "g", "gamma")
# allowed ranges of the truth and the host index (as `vsjax.forward` checks them)
_DOMAIN = {
    "mu": (lambda x: x > 0, "> 0 (mm)"),
    "kappa": (lambda x: (x >= 0) & (x <= 1), "in [0, 1]"),
    "g": (lambda x: np.abs(x) < 1, "in (-1, 1)"),
    "gamma": (lambda x: x > 0, "> 0"),
    "n": (lambda x: x >= 1, ">= 1"),
}


def _spectrum(name, label, value, wavelengths) -> np.ndarray:
    """One finite value per wavelength, within the field's range, or ValueError naming `label`."""
    try:
        if callable(value):
            out = np.asarray([float(value(w)) for w in wavelengths])
        else:
            out = np.broadcast_to(np.asarray(value, dtype=float), wavelengths.shape).copy()
    except (TypeError, ValueError) as err:
        raise ValueError(f"{label}: need a number, one number per wavelength ({wavelengths.size}) or a "
                         f"function of the wavelength in nm ({err})") from None
    if out.shape != wavelengths.shape or not np.all(np.isfinite(out)):
        raise ValueError(f"{label}: need one finite value per wavelength ({wavelengths.size})")
    ok, text = _DOMAIN[name]
    bad = ~ok(out)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{label} = {out[i]:g} at {wavelengths[i]:g} nm: must be {text}")
    return out


def _angles(name, value) -> tuple[float, ...]:
    try:
        return tuple(float(a) for a in np.atleast_1d(np.asarray(value, dtype=float)))
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} must be a list of angles in degrees") from None


def measurement_stream(thickness_mm: float, wavelength_nm: float, incidence_deg: float) -> int:
    """The random stream of one measured configuration (an integer in [0, 2**31))."""
    name = f"{float(thickness_mm):.9g}|{float(wavelength_nm):.9g}|{float(incidence_deg):.9g}"
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def synthesize(
    truth: Mapping[str, Callable | float | np.ndarray],
    wavelength_nm,
    thickness_mm: Mapping[str, float] = PAPER_PLATES,
    *,
    n: float | Callable = 1.495,
    front: AbstractFace = Smooth(),
    back: AbstractFace = Smooth(),
    goniometer: Goniometer | None = None,
    brdf_incidences=BRDF_INCIDENCES,
    btdf_incidences=BTDF_INCIDENCES,
    noise: Noise = Noise(),
    photons: int = 50_000,
    steps: int = 4000,
    seed: int = 0,
    precision: str = "float32",
    declared_rel_accuracy: float = 0.07,
    provenance: str = "virtual sample (vsjax synth)",
    progress: Callable[[str], None] | None = None,
    tail_lanes: int | None = None,
):
    """A virtual measurement of a material (see the module docstring).

    **Arguments:** `truth` with keys `mu` (mm), `kappa`, `g`, `gamma`, each a
    number, an array (one per wavelength) or a function of the wavelength in nm;
    `wavelength_nm`; `thickness_mm` {plate: h}; `n` a number or a function of
    the wavelength; the faces; the goniometer (default `default_goniometer()`);
    which incidences have BRDF and BTDF; the noise; MC settings (`tail_lanes`:
    `forward_batch`'s).

    **Returns:** an `xarray.Dataset`.
    """
    from ._dataset import make_dataset

    wl = np.asarray(wavelength_nm, dtype=float).ravel()
    if not isinstance(noise, Noise):
        raise ValueError(f"noise = {noise!r} must be a vsjax Noise")
    missing = set(TRUTH_KEYS) - set(truth)
    if missing:
        raise ValueError(f"truth: missing {sorted(missing)} (need {list(TRUTH_KEYS)})")
    unknown = set(truth) - set(TRUTH_KEYS)
    if unknown:
        raise ValueError(f"truth: unknown keys {sorted(unknown)} (allowed: {list(TRUTH_KEYS)})")
    spectra = {k: _spectrum(k, f"truth {k}", truth[k], wl) for k in TRUTH_KEYS}
    n_wl = _spectrum("n", "n", n, wl)
    brdf_incidences = _angles("brdf_incidences", brdf_incidences)
    btdf_incidences = _angles("btdf_incidences", btdf_incidences)
    gon = default_goniometer() if goniometer is None else goniometer
    incs = sorted(set(float(a) for a in (*brdf_incidences, *btdf_incidences)))
    plates = list(thickness_mm)
    grid = gon.grid()
    omega = gon.projected_solid_angle()
    nt, nphi = gon.shape

    def inside_grid(a):  # the delta direction (theta = a, phi = 0) lies on the grid
        return gon.theta_edges[0] <= a <= gon.theta_edges[-1] and gon.phi_edges[0] == 0.0

    shape = (len(plates), wl.size, len(incs))
    R, T = np.full(shape, np.nan), np.full(shape, np.nan)
    BRDF, BTDF = np.full(shape + (nt, nphi), np.nan), np.full(shape + (nt, nphi), np.nan)
    for j, w in enumerate(wl):
        if progress:
            progress(f"{w:g} nm")
        for k, a in enumerate(incs):
            cases = [
                dict(thickness=float(thickness_mm[p]), n=float(n_wl[j]), incidence=a,
                     **{q: float(spectra[q][j]) for q in spectra})
                for p in plates
            ]
            ests = forward_batch(
                cases, photons=photons, steps=steps, seed=seed, precision=precision, grid=grid,
                front=front, back=back, streams=[measurement_stream(thickness_mm[p], w, a) for p in plates],
                tail_lanes=tail_lanes,
            )
            for i, e in enumerate(ests):
                R[i, j, k], T[i, j, k] = float(e.R), float(e.T)
                brdf, btdf = np.asarray(e.brdf, float), np.asarray(e.btdf, float)
                if a == 0:  # azimuth-averaged, as the design asks at normal incidence
                    brdf = np.broadcast_to(np.sum(brdf * omega, 1, keepdims=True) / omega.sum(1, keepdims=True), brdf.shape)
                    btdf = np.broadcast_to(np.sum(btdf * omega, 1, keepdims=True) / omega.sum(1, keepdims=True), btdf.shape)
                # delta functions into the bin that holds them (the whole polar
                # cap at normal incidence, where they are azimuthally symmetric);
                # a direction outside the grid is not seen at all
                brdf, btdf = brdf.copy(), btdf.copy()
                if inside_grid(a):
                    it, ip = gon.delta_bin(a)
                    cells = (it, slice(None)) if a == 0 else (it, ip)
                    spread = omega[cells].sum()
                    brdf[cells] += float(e.R_specular) / spread
                    btdf[cells] += float(e.T_direct) / spread
                if a in brdf_incidences:
                    BRDF[i, j, k] = np.where(gon.mask("BRDF", a), brdf, np.nan)
                if a in btdf_incidences:
                    BTDF[i, j, k] = np.where(gon.mask("BTDF", a), btdf, np.nan)
    _apply_noise(noise, incs, R, T, BRDF, BTDF)
    settings = dict(
        photons=photons, steps=steps, seed=seed, precision=precision, vsjax_version=__version__,
        front=face_spec(front), back=face_spec(back),
        brdf_incidences=list(brdf_incidences), btdf_incidences=list(btdf_incidences),
    )
    ds = make_dataset(
        {p: float(thickness_mm[p]) for p in plates}, wl,
        incidence_deg=np.asarray(incs), theta_deg=np.asarray(gon.bin_centres()[0]),
        phi_deg=np.asarray(gon.bin_centres()[1]),
        R=R, T=T,
        BRDF=BRDF if brdf_incidences else None, BTDF=BTDF if btdf_incidences else None,
        n=n_wl, declared_rel_accuracy=declared_rel_accuracy, provenance=provenance,
        metadata={"synth_settings": settings},
        instrument=json.dumps(dict(
            specular_cone_deg=gon.specular_cone_deg, theta_max_deg=gon.theta_max_deg,
            brdf_at_normal_incidence=gon.brdf_at_normal_incidence,
            theta_edges=list(gon.theta_edges), phi_edges=list(gon.phi_edges),
        )),
        noise=json.dumps(dataclasses.asdict(noise)),
        true_relief=json.dumps(dict(front=face_spec(front), back=face_spec(back))),
        **{f"true_{k}": v for k, v in spectra.items()},
    )
    return ds


def _apply_noise(noise: Noise, incidences, R, T, BRDF, BTDF):
    """Noise in place on (plate, wavelength, incidence[, theta, phi]) arrays: a
    scale factor per integral value, factors per point of each distribution
    (one per theta ring at normal incidence, where the rings are averages)."""
    if noise.off:
        return
    rng = np.random.default_rng(noise.seed)
    shape = R.shape
    for arr in (R, T):  # integral values: one distribution each
        for idx in np.ndindex(*shape):
            if np.isfinite(arr[idx]):
                arr[idx] = arr[idx] * noise.factors(rng, ())
    for arr in (BRDF, BTDF):
        if arr is None:  # not in the dataset
            continue
        nt, nphi = arr.shape[-2:]
        for idx in np.ndindex(*shape):
            if np.isfinite(arr[idx]).any():
                per = (nt, 1) if incidences[idx[2]] == 0 else (nt, nphi)
                arr[idx] = arr[idx] * noise.factors(rng, per)
    for arr in (R, T, BRDF, BTDF):
        if arr is not None:
            np.maximum(arr, 0, out=arr, where=np.isfinite(arr))


def add_noise(ds, noise: Noise):
    """A copy of a noise-free virtual dataset with `noise` applied exactly as
    `synthesize` applies it (the same draws for the same seed), so one set of
    walks serves many noise seeds."""
    if not isinstance(noise, Noise):
        raise ValueError(f"noise = {noise!r} must be a vsjax Noise")
    if not Noise(**json.loads(ds.attrs.get("noise", "{}"))).off:
        raise ValueError("add_noise: the dataset already has noise (its `noise` attribute)")
    out = ds.copy(deep=True)
    arrays = {q: np.array(out[q].values, float) if q in out else None for q in ("R", "T", "BRDF", "BTDF")}
    _apply_noise(noise, [float(a) for a in out["incidence_deg"].values], *arrays.values())
    for q, a in arrays.items():
        if a is not None:
            out[q].values[...] = a
    out.attrs["noise"] = json.dumps(dataclasses.asdict(noise))
    return out


# The bundled virtual material: a milky PMMA with the paper's qualitative trends
# (scattering falls with wavelength, so mu grows and long wavelengths pass
# better; g varies by under 5 percent; weak absorption, a little more in the
# blue; Gamma about 2.4).  The numbers are invented, not the paper's results.
def pmma_like_truth() -> dict:
    return dict(
        mu=lambda w: 0.125 * (w / 560.0) ** 0.8,
        kappa=lambda w: 1.5e-3 * (560.0 / w) ** 2,
        g=lambda w: 0.70 + 0.02 * (w - 560.0) / 140.0,
        gamma=lambda w: 2.4,
    )
