"""Measurement datasets: the xarray type, CSV and netCDF files, validation.

The dataset
-----------
A dataset is a plain ``xarray.Dataset`` holding plates of one material:

coords
    ``plate`` (str labels, in the order given), ``wavelength_nm``,
    ``incidence_deg``, ``theta_deg`` (within [0, 90]) and ``phi_deg`` (within
    [0, 180]; 0 = forward side, the two sides of the plane of incidence folded);
    all float64 and strictly increasing.  ``theta_deg``/``phi_deg`` exist only
    when there is angular data.
data_vars
    ``thickness_mm`` (plate);
    ``R``, ``T`` (plate, wavelength_nm, incidence_deg): integral reflectance and
    transmittance (integrating sphere, specular reflection and direct beam
    included);
    ``BRDF``, ``BTDF`` (plate, wavelength_nm, incidence_deg, theta_deg, phi_deg)
    in 1/sr;
    ``<Q>_rel_uncertainty`` beside each of them, same dims: per-point relative
    uncertainty, NaN where the declared accuracy applies;
    optional ``n`` (wavelength_nm), the host index;
    optional truth of a virtual sample ``true_mu``, ``true_kappa``, ``true_g``,
    ``true_gamma`` (wavelength_nm).
    NaN means "not measured": the masks are ``~isnan``.  A quantity without any
    values may be absent (no BRDF/BTDF and no theta/phi for integral-only data).
attrs (numbers or strings only, so that netCDF can hold them)
    ``declared_rel_accuracy`` (default 0.07), ``vsjax_version``, ``provenance``,
    ``metadata`` (JSON string of a free-form dict), optional ``n`` (constant host
    index), ``n_dispersion`` (JSON, see ``vsjax._dispersion``), ``instrument``,
    ``noise``, ``true_relief`` (JSON strings).  ``read_dataset`` adds
    ``validation_warnings`` (JSON list); it is regenerated on every read and
    never written to a file.

CSV long format
---------------
One row per value, ``#`` lines are comments, blank lines are skipped (and listed
as ignored)::

    # vsjax-dataset: {"format": 1, "attrs": {...}, ...}
    plate,thickness_mm,wavelength_nm,incidence_deg,quantity,theta_deg,phi_deg,value,rel_uncertainty,n
    A,1.55,550.0,8.0,R,,,0.52,0.01,1.4935
    A,1.55,550.0,10.0,BRDF,20.0,0.0,0.18,,1.4935

- Columns ``plate, thickness_mm, wavelength_nm, incidence_deg, quantity, value``
  are required; ``theta_deg, phi_deg`` are required as soon as there is a BRDF
  or BTDF row; ``rel_uncertainty`` (empty: the declared accuracy applies) and
  ``n`` (host index, the same on every row of a wavelength) are optional.  Other
  columns are ignored and listed as such.  Column order is free.
- ``quantity`` is ``R``, ``T`` (``theta_deg``/``phi_deg`` empty: an R or T row
  with angles is an error, because it usually means a mislabelled BRDF row),
  ``BRDF`` or ``BTDF`` (angles required).
- Header comment (our convention for lossless round trips): one comment line
  ``# vsjax-dataset: JSON``, a JSON object with
  ``"format": 1``,
  ``"attrs"`` (the dataset attrs exactly; a hand-written file may give a dict
  where the schema wants a JSON string, it is encoded),
  ``"coords"`` (every coordinate, so that an unmeasured wavelength or angle
  survives; the file's rows may add values),
  ``"thickness_mm"`` ({plate: mm}, for plates without rows),
  ``"variables"`` (the measured quantities present, so an all-NaN one survives) and
  ``"wavelength_vars"`` ({name: list per wavelength}: ``n`` and the truth
  variables), NaN written as null.
  A CSV without it is valid and gets the defaults (accuracy 0.07, provenance
  "read from FILE").
- Floats are written with ``repr`` (shortest string that reads back to the same
  double), so CSV -> dataset -> netCDF -> dataset -> CSV is bitwise exact.
  Only measured points become rows.

Validation
----------
``validate`` collects every problem instead of stopping at the first.  Errors
refuse the file; each names the file, the row (1-based line number as in a text
editor, comment lines counted) or the variable, and what is wrong.  A problem
that repeats on many rows is listed for the first ``MAX_LISTED`` rows, then
summarised in one line.  Warnings (the file is used): identical duplicate rows
(kept once), R or T at a wavelength for some plates but not all, R + T above 1
by more than R u_R + T u_T (u the relative uncertainty or the declared
accuracy; the linear sum, as sphere errors are mostly systematic and
correlated).  ``ignored`` lists what was read but not used: blank lines, rows
with every field empty, unknown columns or variables, uncertainties without a
value.
"""

import csv
import io
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

from ._dispersion import dispersion_problems, refractive_index
from ._version import __version__

QUANTITIES = ("R", "T", "BRDF", "BTDF")
INTEGRAL = ("R", "T")
ANGULAR = ("BRDF", "BTDF")
TRUTH = ("true_mu", "true_kappa", "true_g", "true_gamma")
JSON_ATTRS = ("metadata", "n_dispersion", "instrument", "noise", "true_relief")
CSV_COLUMNS = ("plate", "thickness_mm", "wavelength_nm", "incidence_deg", "quantity",
               "theta_deg", "phi_deg", "value", "rel_uncertainty")
REQUIRED_COLUMNS = ("plate", "thickness_mm", "wavelength_nm", "incidence_deg", "quantity", "value")
NUMERIC_COLUMNS = ("thickness_mm", "wavelength_nm", "incidence_deg", "theta_deg", "phi_deg",
                   "value", "rel_uncertainty", "n")
HEADER_TAG = "# vsjax-dataset:"
FORMAT_VERSION = 1

DEFAULT_ACCURACY = 0.07
THICKNESS_RANGE_MM = (0.05, 50.0)  # outside: probably micrometres or metres
WAVELENGTH_RANGE_NM = (200.0, 3000.0)  # outside: probably micrometres or a typo
MAX_LISTED = 20  # rows listed per problem; the rest are summarised in one line

UNITS = {"thickness_mm": "mm", "wavelength_nm": "nm", "incidence_deg": "degree", "theta_deg": "degree",
         "phi_deg": "degree", "R": "1", "T": "1", "BRDF": "1/sr", "BTDF": "1/sr", "n": "1",
         "true_mu": "mm", "true_kappa": "1", "true_g": "1", "true_gamma": "1"}
_COORDS = ("plate", "wavelength_nm", "incidence_deg", "theta_deg", "phi_deg")
_DIMS = {
    "thickness_mm": ("plate",),
    **{q: ("plate", "wavelength_nm", "incidence_deg") for q in INTEGRAL},
    **{q: ("plate", "wavelength_nm", "incidence_deg", "theta_deg", "phi_deg") for q in ANGULAR},
    **{f"{q}_rel_uncertainty": (("plate", "wavelength_nm", "incidence_deg") if q in INTEGRAL else
                                ("plate", "wavelength_nm", "incidence_deg", "theta_deg", "phi_deg"))
       for q in QUANTITIES},
    "n": ("wavelength_nm",),
    **{t: ("wavelength_nm",) for t in TRUTH},
}


class DataError(ValueError):
    """A dataset or file was refused; ``.report`` holds the ValidationReport."""

    def __init__(self, report: "ValidationReport"):
        self.report = report
        lines = [f"{report.summary.get('source', '<dataset>')}: refused, {len(report.errors)} error(s):"]
        super().__init__("\n".join(lines + report.errors))


class DataWarning(UserWarning):
    """A dataset is usable but something in it looks wrong."""


@dataclass
class ValidationReport:
    """What ``validate`` found: errors refuse the data, warnings and ignored do not."""

    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors

    def to_dict(self) -> dict:
        return dict(ok=self.ok, errors=list(self.errors), warnings=list(self.warnings),
                    ignored=list(self.ignored), summary=self.summary)

    def format(self) -> str:
        s = self.summary
        verdict = "OK" if self.ok else "REFUSED"
        lines = [f"{s.get('source', '<dataset>')}: {verdict} ({len(self.errors)} errors, "
                 f"{len(self.warnings)} warnings, {len(self.ignored)} ignored)"]
        if "rows_read" in s:
            lines.append(f"  rows read: {s['rows_read']}")
        if s.get("plates"):
            lines.append("  plates: " + ", ".join(f"{p} ({h:g} mm)" for p, h in s["plates"].items()))
        if s.get("wavelengths"):
            w = s["wavelengths"]
            lines.append(f"  wavelengths: {w['count']}, {w['min_nm']:g} to {w['max_nm']:g} nm")
        for q, inc in s.get("incidences_deg", {}).items():
            lines.append(f"  {q} incidences (deg): " + ", ".join(f"{a:g}" for a in inc))
        if "angular_points" in s:
            lines.append(f"  measured points: {s['integral_points']} integral, {s['angular_points']} angular")
        lines += [f"error: {m}" for m in self.errors]
        lines += [f"warning: {m}" for m in self.warnings]
        lines += [f"ignored: {m}" for m in self.ignored]
        return "\n".join(lines)


# ----------------------------------------------------------------------------- helpers

def _g(x) -> str:
    return f"{float(x):.6g}"


def _listed(out: list, prefix, idx, text) -> None:
    """Append "prefix N: text(i)" for the first MAX_LISTED indices, then one summary line.

    ``idx`` holds table indices (or, from ``np.argwhere``, index rows); ``prefix(i)``
    names the place (row or point)."""
    idx = np.asarray(idx)
    for i in idx[:MAX_LISTED]:
        out.append(f"{prefix(i)}: {text(i)}")
    if len(idx) > MAX_LISTED:
        out.append(f"{prefix(idx[MAX_LISTED])} and {len(idx) - MAX_LISTED - 1} later ones: the same problem "
                   f"({text(idx[MAX_LISTED])})")


def _json_safe(value):
    """``json.dumps(default=...)``: numpy scalars to Python numbers, NaN to null."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _attr_value(key, value):
    """Coerce one attribute to a netCDF-safe number or string (dicts and lists to JSON)."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return int(value)  # netCDF has no boolean attributes
    if isinstance(value, (int, float, str)):
        return value
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, default=_json_safe)
    raise ValueError(f"attribute {key!r}: a number, a string or a dict (stored as JSON) is needed, "
                     f"got {type(value).__name__}")


def _float_list(a) -> list:
    return [None if not math.isfinite(x) else x for x in np.asarray(a, np.float64).tolist()]


def _float_array(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def _decorate(ds: xr.Dataset) -> xr.Dataset:
    """Units on the variables that have them (deterministic, so round trips agree)."""
    for name, unit in UNITS.items():
        if name in ds.variables:
            ds[name].attrs["units"] = unit
    return ds


def _default_attrs(provenance="") -> dict:
    return {"declared_rel_accuracy": DEFAULT_ACCURACY, "vsjax_version": __version__,
            "provenance": provenance, "metadata": "{}"}


# ----------------------------------------------------------------------------- make_dataset

def make_dataset(thickness_mm: dict[str, float], wavelength_nm, *, incidence_deg=None, theta_deg=None,
                 phi_deg=None, R=None, T=None, BRDF=None, BTDF=None, rel_uncertainty: dict | None = None,
                 n=None, n_dispersion=None, declared_rel_accuracy=DEFAULT_ACCURACY, provenance="",
                 metadata=None, **attrs) -> xr.Dataset:
    """Build and validate a dataset from arrays in the schema's dims order.

    **Arguments:** ``thickness_mm`` {plate: mm} (plates in dict order);
    ``wavelength_nm``, ``incidence_deg``, ``theta_deg``, ``phi_deg`` increasing
    1-D arrays; ``R``, ``T`` shaped (plate, wavelength, incidence) and ``BRDF``,
    ``BTDF`` (plate, wavelength, incidence, theta, phi), NaN = not measured;
    ``rel_uncertainty`` {quantity: array of the same shape}; ``n`` a number (attr)
    or one value per wavelength (variable); ``n_dispersion`` a dict or JSON
    string; ``metadata`` a dict.  Other keywords: ``true_mu``, ``true_kappa``,
    ``true_g``, ``true_gamma`` become variables (one value per wavelength, or one
    number for all); anything else becomes an attribute (dicts as JSON strings).

    An uncertainty where its quantity is NaN is dropped (set to NaN), so that
    every file form holds the same dataset.  Raises ``ValueError`` for bad
    shapes, ``DataError`` for bad values; warnings go to ``warnings``.
    """
    plates = list(thickness_mm)
    coords = {"plate": np.array(plates, dtype=str), "wavelength_nm": np.atleast_1d(np.asarray(wavelength_nm, np.float64))}
    for name, value in (("incidence_deg", incidence_deg), ("theta_deg", theta_deg), ("phi_deg", phi_deg)):
        if value is not None:
            coords[name] = np.atleast_1d(np.asarray(value, np.float64))
    for name, c in coords.items():
        if c.ndim != 1:
            raise ValueError(f"{name} must be 1-D, got shape {c.shape}")
    data_vars = {"thickness_mm": (("plate",), np.array([thickness_mm[p] for p in plates], np.float64))}
    rel_uncertainty = dict(rel_uncertainty or {})
    unknown = set(rel_uncertainty) - set(QUANTITIES)
    if unknown:
        raise ValueError(f"rel_uncertainty: unknown quantities {sorted(unknown)}; expected {QUANTITIES}")
    for q, value in (("R", R), ("T", T), ("BRDF", BRDF), ("BTDF", BTDF)):
        if value is None:
            if q in rel_uncertainty:
                raise ValueError(f"rel_uncertainty given for {q} but {q} is not")
            continue
        dims = _DIMS[q]
        missing = [d for d in dims if d not in coords]
        if missing:
            raise ValueError(f"{q} needs the coordinates {', '.join(missing)}")
        shape = tuple(coords[d].size for d in dims)
        a = np.asarray(value, np.float64)
        if a.shape != shape:
            raise ValueError(f"{q} must have shape {shape} = ({', '.join(dims)}), got {a.shape}")
        u = rel_uncertainty.get(q)
        u = np.full(shape, np.nan) if u is None else np.array(u, np.float64)
        if u.shape != shape:
            raise ValueError(f"{q} rel_uncertainty must have shape {shape}, got {u.shape}")
        u[np.isnan(a)] = np.nan  # NOTE: an uncertainty without a value is not data
        data_vars[q] = (dims, a)
        data_vars[f"{q}_rel_uncertainty"] = (dims, u)

    n_wl = coords["wavelength_nm"].size
    all_attrs = _default_attrs(provenance)
    all_attrs["declared_rel_accuracy"] = declared_rel_accuracy
    all_attrs["metadata"] = json.dumps(metadata if metadata is not None else {}, default=_json_safe)
    if n is not None:
        if np.ndim(n) == 0:
            all_attrs["n"] = float(n)
        else:
            data_vars["n"] = (("wavelength_nm",), _per_wavelength("n", n, n_wl))
    if n_dispersion is not None:
        all_attrs["n_dispersion"] = n_dispersion if isinstance(n_dispersion, str) else json.dumps(n_dispersion)
    for key, value in attrs.items():
        if key in TRUTH:
            data_vars[key] = (("wavelength_nm",), _per_wavelength(key, value, n_wl))
        elif value is not None:
            all_attrs[key] = _attr_value(key, value)
    ds = _decorate(xr.Dataset(data_vars, coords=coords, attrs=all_attrs))
    report = validate(ds)
    if not report.ok:
        raise DataError(report)
    for message in report.warnings:
        warnings.warn(message, DataWarning, stacklevel=2)
    return ds


def _per_wavelength(name, value, n_wl) -> np.ndarray:
    a = np.asarray(value, np.float64)
    if a.ndim == 0:
        return np.full(n_wl, float(a))
    if a.shape != (n_wl,):
        raise ValueError(f"{name} needs one value per wavelength ({n_wl}), got shape {a.shape}")
    return a.copy()


# ----------------------------------------------------------------------------- dataset checks

def _location(ds, dims, index) -> str:
    parts = []
    for d, i in zip(dims, index):
        v = ds[d].values[i]
        parts.append(f"{d}={v}" if d == "plate" else f"{d}={_g(v)}")
    return ", ".join(parts)


def _check_dataset(ds: xr.Dataset, source: str, rep: ValidationReport, rows_of: dict | None = None) -> None:
    """Structure, ranges and cross-checks of a dataset; messages name the variable."""
    err, ign = rep.errors, rep.ignored

    def var(name):
        return f"{source}: variable {name}"

    # coordinates
    for name in ("plate", "wavelength_nm"):
        if name not in ds.coords:
            err.append(f"{var(name)}: missing (every dataset needs the coordinate {name})")
    if "plate" in ds.coords:
        labels = ds["plate"].values
        if ds["plate"].ndim != 1 or labels.dtype.kind not in "UO" or not all(isinstance(p, str) for p in labels.tolist()):
            err.append(f"{var('plate')}: plate labels must be a 1-D array of strings")
        else:
            if len(set(labels.tolist())) != labels.size:
                err.append(f"{var('plate')}: duplicate plate labels {labels.tolist()}")
            for p in labels.tolist():
                if p == "" or p != p.strip() or p.startswith("#") or "\n" in p or "\r" in p:
                    err.append(f"{var('plate')}: label {p!r} is not allowed (empty, surrounding whitespace, "
                               "a leading '#' or a line break would not survive a CSV file)")
    limits = {"wavelength_nm": (WAVELENGTH_RANGE_NM, "[200, 3000] nm"), "incidence_deg": (None, "[0, 90) degrees"),
              "theta_deg": ((0.0, 90.0), "[0, 90] degrees"), "phi_deg": ((0.0, 180.0), "[0, 180] degrees")}
    coords_ok = {}
    for name, (span, text) in limits.items():
        if name not in ds.coords:
            continue
        c = ds[name]
        if c.ndim != 1 or c.dims != (name,) or c.dtype.kind not in "iuf":
            err.append(f"{var(name)}: must be a 1-D numeric coordinate along {name}")
            continue
        x = c.values.astype(np.float64)
        ok = True
        if not np.all(np.isfinite(x)):
            err.append(f"{var(name)}: has non-finite values")
            ok = False
        elif np.any(np.diff(x) <= 0):
            err.append(f"{var(name)}: must be strictly increasing, got {[_g(v) for v in x[:10]]}")
            ok = False
        if ok:
            lo, hi = (0.0, 90.0) if span is None else span
            out = (x < lo) | (x > hi) | ((x >= 90.0) if name == "incidence_deg" else False)
            for v in x[out][:MAX_LISTED]:
                hint = " (micrometres instead of nm?)" if name == "wavelength_nm" and v < 10 else ""
                err.append(f"{var(name)}: {_g(v)} is outside {text}{hint}")
        coords_ok[name] = ok

    # variables
    present = [q for q in QUANTITIES if q in ds.data_vars]
    for name in ds.data_vars:
        if name not in _DIMS:
            if name == "n" or name in TRUTH:
                continue
            ign.append(f"{var(name)}: not part of the dataset schema; kept but not used by vsjax")
            continue
        dims = _DIMS[name]
        if ds[name].dims != dims:
            err.append(f"{var(name)}: dims must be ({', '.join(dims)}), got ({', '.join(ds[name].dims)})")
        elif ds[name].dtype.kind != "f":
            err.append(f"{var(name)}: must hold floats, got dtype {ds[name].dtype}")
    if "thickness_mm" not in ds.data_vars:
        err.append(f"{var('thickness_mm')}: missing (each plate needs its thickness)")
    elif ds["thickness_mm"].dims == ("plate",) and ds["thickness_mm"].dtype.kind == "f":
        for p, h in zip(ds["plate"].values.tolist(), ds["thickness_mm"].values.tolist()):
            problem = _thickness_problem(h)
            if problem:
                err.append(f"{var('thickness_mm')}: plate {p}: {problem}")
    for q in present:
        missing = [d for d in _DIMS[q] if d not in ds.coords]
        if missing:
            err.append(f"{var(q)}: needs the coordinate(s) {', '.join(missing)}")
    for q in QUANTITIES:
        u = f"{q}_rel_uncertainty"
        if u in ds.data_vars and q not in ds.data_vars:
            err.append(f"{var(u)}: present without {q}")
    if not any(q in ds.data_vars and _usable(ds, q) and np.any(~np.isnan(ds[q].values)) for q in QUANTITIES):
        err.append(f"{source}: no measured values (R, T, BRDF and BTDF are all absent or NaN)")

    for q in present:
        if not _usable(ds, q):
            continue
        dims, a = _DIMS[q], ds[q].values
        bad = np.isinf(a)
        _listed(err, lambda i, q=q: f"{var(q)} at {_location(ds, dims, i)}", np.argwhere(bad),
                lambda i: "value is not finite")
        neg = a < 0
        _listed(err, lambda i, q=q: f"{var(q)} at {_location(ds, dims, i)}", np.argwhere(neg),
                lambda i, a=a: f"negative value {_g(a[tuple(i)])} ({q} cannot be negative)")
        u = f"{q}_rel_uncertainty"
        if u in ds.data_vars and ds[u].dims == dims and ds[u].dtype.kind == "f":
            ua = ds[u].values
            bad = np.isinf(ua) | (ua < 0)
            _listed(err, lambda i, u=u: f"{var(u)} at {_location(ds, dims, i)}", np.argwhere(bad),
                    lambda i, ua=ua: f"{_g(ua[tuple(i)])} is not a non-negative finite relative uncertainty")
            orphan = int(np.count_nonzero(~np.isnan(ua) & np.isnan(a)))
            if orphan:
                ign.append(f"{var(u)}: {orphan} values where {q} is not measured (NaN) are not used")

    _check_attrs(ds, source, rep)
    _check_wavelength_vars(ds, source, rep)
    if rep.errors:
        return
    _cross_checks(ds, source, rep, rows_of)


def _usable(ds, q) -> bool:
    return ds[q].dims == _DIMS[q] and ds[q].dtype.kind == "f" and all(d in ds.coords for d in _DIMS[q])


def _thickness_problem(h) -> str:
    lo, hi = THICKNESS_RANGE_MM
    if not math.isfinite(h):
        return f"thickness {h} is not a finite number"
    if h <= 0:
        return f"thickness {_g(h)} mm must be positive"
    if h > hi:
        return (f"thickness {_g(h)} mm is outside the plausible range {lo:g} to {hi:g} mm "
                f"(micrometres? {_g(h)} um = {_g(h / 1000)} mm)")
    if h < lo:
        return (f"thickness {_g(h)} mm is outside the plausible range {lo:g} to {hi:g} mm "
                f"(metres? {_g(h)} m = {_g(h * 1000)} mm)")
    return ""


def _check_attrs(ds, source, rep) -> None:
    err = rep.errors
    for key, value in ds.attrs.items():
        if not isinstance(value, (str, int, float, np.integer, np.floating)) or isinstance(value, bool):
            err.append(f"{source}: attribute {key}: must be a number or a string, got {type(value).__name__}")
    acc = ds.attrs.get("declared_rel_accuracy", DEFAULT_ACCURACY)
    if not _is_number(acc) or not (0 < acc < 1):
        err.append(f"{source}: attribute declared_rel_accuracy: {acc!r} must be a number in (0, 1)")
    if "n" in ds.attrs:
        n = ds.attrs["n"]
        if not _is_number(n) or not n >= 1:
            err.append(f"{source}: attribute n: host index {n!r} must be a number >= 1")
    for key in JSON_ATTRS:
        if key in ds.attrs:
            value = ds.attrs[key]
            try:
                parsed = json.loads(value) if isinstance(value, str) else None
            except ValueError as e:
                err.append(f"{source}: attribute {key}: not valid JSON ({e})")
                continue
            if not isinstance(parsed, dict):
                err.append(f"{source}: attribute {key}: must be a JSON object (dict)")
            elif key == "n_dispersion":
                problems = dispersion_problems(parsed)
                err += [f"{source}: attribute n_dispersion: {m}" for m in problems]
                if not problems and "wavelength_nm" in ds.coords:
                    with np.errstate(all="ignore"):
                        n = np.atleast_1d(refractive_index(parsed, ds["wavelength_nm"].values.astype(np.float64)))
                    for w, v in zip(ds["wavelength_nm"].values[~(n >= 1)], n[~(n >= 1)]):
                        err.append(f"{source}: attribute n_dispersion: n = {_g(v)} < 1 at {_g(w)} nm")
    if "n" in ds.data_vars and "n" in ds.attrs:
        rep.warnings.append(f"{source}: both a variable n and an attribute n; the variable is used")


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


# domain of the truth variables (NaN allowed)
_TRUTH_DOMAIN = {"true_mu": (lambda x: x > 0, "> 0 mm"), "true_kappa": (lambda x: (x >= 0) & (x <= 1), "in [0, 1]"),
                 "true_g": (lambda x: np.abs(x) < 1, "in (-1, 1)"), "true_gamma": (lambda x: x > 0, "> 0")}


def _check_wavelength_vars(ds, source, rep) -> None:
    for name in ("n", *TRUTH):
        if name not in ds.data_vars:
            continue
        v = ds[name]
        if v.dims != ("wavelength_nm",) or v.dtype.kind != "f":
            rep.errors.append(f"{source}: variable {name}: must be floats along (wavelength_nm)")
            continue
        x, w = v.values, ds["wavelength_nm"].values
        with np.errstate(invalid="ignore"):
            bad = ~np.isnan(x) & ~(x >= 1) if name == "n" else ~np.isnan(x) & ~_TRUTH_DOMAIN[name][0](x)
        text = ">= 1 (host index)" if name == "n" else _TRUTH_DOMAIN[name][1]
        for wi, xi in zip(w[bad][:MAX_LISTED], x[bad][:MAX_LISTED]):
            rep.errors.append(f"{source}: variable {name} at wavelength_nm={_g(wi)}: {_g(xi)} must be {text}")


def _cross_checks(ds, source, rep, rows_of) -> None:
    """Warnings that need several values: R + T > 1, uneven plate coverage."""
    acc = float(ds.attrs.get("declared_rel_accuracy", DEFAULT_ACCURACY))
    if "R" in ds.data_vars and "T" in ds.data_vars:
        R, T = ds["R"].values, ds["T"].values
        uR = np.where(np.isnan(ds["R_rel_uncertainty"].values), acc, ds["R_rel_uncertainty"].values)
        uT = np.where(np.isnan(ds["T_rel_uncertainty"].values), acc, ds["T_rel_uncertainty"].values)
        with np.errstate(invalid="ignore"):
            excess = (R + T) - (1.0 + R * uR + T * uT)
            bad = excess > 0  # NaN compares False: only where both are measured

        def where(i):
            i = tuple(i)
            at = _location(ds, _DIMS["R"], i)
            if rows_of is not None:
                return f"{source}: rows {rows_of['R'][i]} and {rows_of['T'][i]} ({at})"
            return f"{source}: variables R, T at {at}"

        _listed(rep.warnings, where, np.argwhere(bad),
                lambda i: f"R + T = {_g(R[tuple(i)] + T[tuple(i)])} exceeds 1 by more than the stated accuracy "
                          f"(R u_R + T u_T = {_g(R[tuple(i)] * uR[tuple(i)] + T[tuple(i)] * uT[tuple(i)])})")
    plates = ds["plate"].values
    for q in INTEGRAL:
        if q not in ds.data_vars or plates.size < 2:
            continue
        has = np.any(~np.isnan(ds[q].values), axis=2)  # (plate, wavelength)
        uneven = np.flatnonzero(has.any(axis=0) & ~has.all(axis=0))
        _listed(rep.warnings, lambda j, q=q: f"{source}: variable {q} at wavelength_nm={_g(ds['wavelength_nm'].values[j])}",
                uneven, lambda j, q=q: f"{q} measured for plate(s) {', '.join(plates[has[:, j]])} "
                                       f"but not for {', '.join(plates[~has[:, j]])}")


def _summary(ds, source) -> dict:
    s = {"source": source}
    if "plate" in ds.coords and "thickness_mm" in ds.data_vars and ds["thickness_mm"].dims == ("plate",):
        s["plates"] = {str(p): float(h) for p, h in zip(ds["plate"].values, ds["thickness_mm"].values)}
    if "wavelength_nm" in ds.coords and ds["wavelength_nm"].size:
        w = ds["wavelength_nm"].values.astype(np.float64)
        s["wavelengths"] = {"count": int(w.size), "min_nm": float(np.min(w)), "max_nm": float(np.max(w))}
    s["incidences_deg"] = {}
    s["angular_points"] = s["integral_points"] = 0
    for q in QUANTITIES:
        if q in ds.data_vars and _usable(ds, q):
            m = ~np.isnan(ds[q].values)
            axes = tuple(i for i in range(m.ndim) if i != 2)
            s["incidences_deg"][q] = [float(a) for a in ds["incidence_deg"].values[m.any(axis=axes)]]
            s["angular_points" if q in ANGULAR else "integral_points"] += int(np.count_nonzero(m))
    return s


# ----------------------------------------------------------------------------- CSV reading

def _scan_lines(data: bytes):
    """Line starts/ends and the comment/blank masks, vectorised (no Python loop per line)."""
    buf = np.frombuffer(data, np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], nl + 1))
    ends = np.concatenate((nl, [buf.size]))
    if buf.size == 0 or buf[-1] == 10:
        starts, ends = starts[:-1], ends[:-1]  # no line after the final newline
    length = ends - starts
    first = np.zeros(starts.size, np.uint8)
    first[length > 0] = buf[starts[length > 0]]
    comment = first == ord("#")
    blank = length == 0
    for i in np.flatnonzero((first == ord(" ")) | (first == ord("\t"))):  # leading whitespace: rare
        text = data[starts[i]:ends[i]].strip()
        blank[i], comment[i] = not text, text.startswith(b"#")
    return buf, starts, ends, comment, blank


def _field_counts(data, buf, starts, ends, lines) -> np.ndarray:
    """Number of CSV fields on each of ``lines`` (commas + 1, csv module where quoted)."""
    commas = np.flatnonzero(buf == ord(","))
    counts = np.searchsorted(commas, ends[lines]) - np.searchsorted(commas, starts[lines]) + 1
    quotes = np.flatnonzero(buf == ord('"'))
    if quotes.size:
        quoted = np.flatnonzero(np.searchsorted(quotes, ends[lines]) > np.searchsorted(quotes, starts[lines]))
        for k in quoted:
            line = data[starts[lines[k]]:ends[lines[k]]].decode("utf-8")
            counts[k] = len(next(csv.reader([line]), []))
    return counts


def _load_csv(path: Path, rep: ValidationReport):
    """Parse and check a CSV file; the dataset (or None if refused) and the R/T row numbers."""
    src = path.name
    err, ign = rep.errors, rep.ignored
    data = path.read_bytes()
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]  # a UTF-8 byte-order mark (spreadsheet exports)
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as e:
        row = data.count(b"\n", 0, e.start) + 1
        err.append(f"{src}: row {row}: not UTF-8 text ({e.reason})")
        return None, None
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    buf, starts, ends, comment, blank = _scan_lines(data)

    def line(i):
        return data[starts[i]:ends[i]].decode("utf-8")

    content = np.flatnonzero(~comment & ~blank)
    if content.size == 0 and not comment.any():
        err.append(f"{src}: the file is empty")
        return None, None
    if content.size == 0:
        err.append(f"{src}: only comments or blank lines, no header line and no data rows")
        return None, None
    rep.summary["comment_lines"] = int(np.count_nonzero(comment))

    # the header comment
    header = {}
    tagged = [i for i in np.flatnonzero(comment) if line(i).lstrip().startswith(HEADER_TAG)]
    if len(tagged) > 1:
        err.append(f"{src}: rows {', '.join(str(i + 1) for i in tagged)}: more than one '{HEADER_TAG}' line")
    elif tagged:
        try:
            header = json.loads(line(tagged[0]).lstrip()[len(HEADER_TAG):])
            if not isinstance(header, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            err.append(f"{src}: row {tagged[0] + 1}: the '{HEADER_TAG}' comment is not a valid JSON object ({e})")
            header = {}
        unknown = set(header) - {"format", "attrs", "coords", "thickness_mm", "variables", "wavelength_vars"}
        if unknown:
            ign.append(f"{src}: row {tagged[0] + 1}: unknown keys {sorted(unknown)} in the '{HEADER_TAG}' comment")
        if header.get("format", FORMAT_VERSION) != FORMAT_VERSION:
            err.append(f"{src}: row {tagged[0] + 1}: format {header.get('format')!r} is not supported "
                       f"(this vsjax reads format {FORMAT_VERSION})")

    # the column header
    hline = int(content[0])
    names = [c.strip() for c in next(csv.reader([line(hline)]), [])]
    where = f"{src}: row {hline + 1} (column header)"
    dup = sorted({c for c in names if names.count(c) > 1})
    if dup:
        err.append(f"{where}: duplicate columns {dup}")
    if "" in names:
        err.append(f"{where}: an empty column name at position {names.index('') + 1}")
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        looks_like_data = any(_is_float_text(c) for c in names)
        hint = " (the first non-comment line must be the column header)" if looks_like_data else ""
        err.append(f"{where}: missing column(s) {', '.join(missing)}; required are {', '.join(REQUIRED_COLUMNS)} "
                   f"(the full header: {', '.join(CSV_COLUMNS)}, optional n){hint}")
    for c in names:
        if c and c not in CSV_COLUMNS and c != "n":
            ign.append(f"{where}: unknown column {c!r} ignored")
    if dup or missing or "" in names:
        return None, None

    # the data lines: right number of fields, else refused by row
    blank_rows = np.flatnonzero(blank[hline:]) + hline
    if blank_rows.size:
        ign.append(f"{src}: {blank_rows.size} blank line(s) ignored (row(s) "
                   f"{', '.join(str(i + 1) for i in blank_rows[:MAX_LISTED])}{' ...' if blank_rows.size > MAX_LISTED else ''})")
    cand = content[1:]
    counts = _field_counts(data, buf, starts, ends, cand)
    wrong = counts != len(names)
    _listed(err, lambda k: f"{src}: row {cand[k] + 1}", np.flatnonzero(wrong),
            lambda k: f"{counts[k]} fields, the column header has {len(names)}")
    data_lines = cand[~wrong]
    rows = data_lines + 1
    if data_lines.size == 0:
        if not wrong.any():
            err.append(f"{src}: no data rows after the column header (row {hline + 1})")
        return None, None

    used = [c for c in names if c in CSV_COLUMNS or c == "n"]
    keep = np.zeros(starts.size, bool)
    keep[data_lines] = True
    df = pd.read_csv(io.BytesIO(data), header=None, names=names, usecols=used, skiprows=set(np.flatnonzero(~keep).tolist()),
                     dtype={"plate": str, "quantity": str}, keep_default_na=False, na_values=[""],
                     skipinitialspace=True, engine="c")
    if len(df) != rows.size:  # a quoted field spanning lines would shift every row number
        err.append(f"{src}: could not split the file into rows (a quoted field spanning lines?)")
        return None, None
    rep.summary["rows_read"] = int(rows.size)

    empty = df.isna().all(axis=1).to_numpy()
    if empty.any():
        ign.append(f"{src}: {int(empty.sum())} row(s) with every field empty ignored (row(s) "
                   f"{', '.join(str(r) for r in rows[empty][:MAX_LISTED])})")
        df, rows = df[~empty].reset_index(drop=True), rows[~empty]

    table = _check_rows(df, rows, src, rep)
    if rep.errors:
        return None, None
    return _build(table, header, src, rep)


def _is_float_text(s) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _labels(df, name, rows, src, err, allowed=None):
    """Factorised labels (stripped) and codes, -1 where empty or not allowed."""
    codes, uniques = pd.factorize(df[name])
    labels = [str(u).strip() for u in uniques]
    if allowed is not None:
        lut = np.array([allowed.index(u) if u in allowed else -1 for u in labels] + [-1], np.int64)
        out = lut[codes]
        bad = np.flatnonzero((codes >= 0) & (out < 0))
        _listed(err, lambda i: f"{src}: row {rows[i]}", bad,
                lambda i: f"unknown quantity {labels[codes[i]]!r}; expected one of {', '.join(allowed)}"
                          + (" (case matters)" if labels[codes[i]].upper() in allowed else ""))
        codes = out
        labels = list(allowed)
    else:
        # labels that differ only by surrounding spaces are one plate
        uniq = list(dict.fromkeys(labels))
        lut = np.array([uniq.index(u) for u in labels] + [-1], np.int64)
        codes, labels = lut[codes], uniq
        if "" in labels:
            codes = np.where(codes == labels.index(""), -1, codes)
        _listed(err, lambda i: f"{src}: row {rows[i]}", np.flatnonzero(codes < 0), lambda i: f"{name} is empty")
        return codes, labels
    _listed(err, lambda i: f"{src}: row {rows[i]}", np.flatnonzero(df[name].isna().to_numpy()),
            lambda i: f"{name} is empty")
    return codes, labels


_NAN_TEXT = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}


def _numeric(df, name, rows, src, err):
    """A column as float64 (NaN where empty or invalid) and its invalid mask, problems reported."""
    if name not in df:
        return np.full(len(df), np.nan), np.zeros(len(df), bool)
    col = df[name]
    if col.dtype.kind in "iuf":
        x = col.to_numpy(np.float64)
        bad = np.isinf(x)
        text = col.astype(str).to_numpy() if bad.any() else None
    else:  # the C parser left text: find which cells are not numbers
        s = col.astype(object).where(col.notna(), None)
        text = np.array([None if v is None else str(v).strip() for v in s], dtype=object)
        x = pd.to_numeric(pd.Series(text, dtype=object), errors="coerce").to_numpy(np.float64)
        bad = col.notna().to_numpy() & ~np.isfinite(x)
    _listed(err, lambda i: f"{src}: row {rows[i]}", np.flatnonzero(bad),
            lambda i: f"{name} {text[i]!r} is " + ("not finite" if str(text[i]).lower() in _NAN_TEXT
                                                     else "not a number"))
    x = np.where(bad, np.nan, x)
    return x, bad


def _check_rows(df, rows, src, rep) -> dict:
    """Row-level checks; returns the table as arrays (NaN/-1 where invalid)."""
    err, warn = rep.errors, rep.warnings

    def at(i):
        return f"{src}: row {rows[i]}"

    plate, plates = _labels(df, "plate", rows, src, err)
    q, _ = _labels(df, "quantity", rows, src, err, allowed=list(QUANTITIES))
    x = {}
    bad = {}
    for name in NUMERIC_COLUMNS:
        x[name], bad[name] = _numeric(df, name, rows, src, err)
    angular = q >= 2
    integral = (q >= 0) & (q < 2)

    def empty(name, mask):
        return mask & np.isnan(x[name]) & ~bad[name]

    for name in ("thickness_mm", "wavelength_nm", "incidence_deg", "value"):
        _listed(err, at, np.flatnonzero(empty(name, np.ones(len(df), bool))), lambda i, name=name: f"{name} is empty")
    for name in ("theta_deg", "phi_deg"):
        if angular.any() and name not in df:
            err.append(f"{src}: column {name} is missing but BRDF/BTDF rows need it (first: row {rows[np.argmax(angular)]})")
    if "theta_deg" in df and "phi_deg" in df:
        no_angle = angular & (np.isnan(x["theta_deg"]) | np.isnan(x["phi_deg"])) & ~bad["theta_deg"] & ~bad["phi_deg"]
        _listed(err, at, np.flatnonzero(no_angle),
                lambda i: f"{QUANTITIES[q[i]]} row without theta_deg and phi_deg (both are needed)")
    with_angle = integral & (~np.isnan(x["theta_deg"]) | ~np.isnan(x["phi_deg"]) | bad["theta_deg"] | bad["phi_deg"])
    _listed(err, at, np.flatnonzero(with_angle),
            lambda i: f"{QUANTITIES[q[i]]} row with an angle (theta_deg/phi_deg must be empty for integral "
                      "R and T; was it meant as BRDF/BTDF?)")

    # ranges (NaN compares False, so empty or invalid cells are not reported twice)
    w, inc, th, ph = x["wavelength_nm"], x["incidence_deg"], x["theta_deg"], x["phi_deg"]
    lo, hi = WAVELENGTH_RANGE_NM
    _listed(err, at, np.flatnonzero((w < lo) | (w > hi)),
            lambda i: f"wavelength_nm {_g(w[i])} is outside the plausible range {lo:g} to {hi:g} nm"
                      + (" (micrometres instead of nm?)" if w[i] < 10 else ""))
    _listed(err, at, np.flatnonzero((inc < 0) | (inc >= 90)),
            lambda i: f"incidence_deg {_g(inc[i])} is outside [0, 90) degrees")
    _listed(err, at, np.flatnonzero(angular & ((th < 0) | (th > 90))),
            lambda i: f"theta_deg {_g(th[i])} is outside [0, 90] degrees")
    _listed(err, at, np.flatnonzero(angular & ((ph < 0) | (ph > 180))),
            lambda i: f"phi_deg {_g(ph[i])} is outside [0, 180] degrees (the two sides are folded: "
                      "use 360 - phi for phi > 180)")
    v = x["value"]
    _listed(err, at, np.flatnonzero((q >= 0) & (v < 0)),
            lambda i: f"negative {QUANTITIES[q[i]]} value {_g(v[i])} ({QUANTITIES[q[i]]} cannot be negative)")
    u = x["rel_uncertainty"]
    _listed(err, at, np.flatnonzero(u < 0), lambda i: f"rel_uncertainty {_g(u[i])} is negative")
    n = x["n"]
    _listed(err, at, np.flatnonzero(n < 1), lambda i: f"n {_g(n[i])} is below 1 (the host index of a solid is > 1)")

    # thickness: plausible, and one per plate
    h = x["thickness_mm"]
    valid = (plate >= 0) & np.isfinite(h)
    pairs = pd.DataFrame({"p": plate[valid], "h": h[valid], "i": np.flatnonzero(valid)}).drop_duplicates(["p", "h"])
    for p_code, group in pairs.groupby("p", sort=True):
        for hv, i in zip(group["h"], group["i"]):
            problem = _thickness_problem(hv)
            if problem:
                err.append(f"{src}: row {rows[i]}: plate {plates[p_code]}: {problem}")
        if len(group) > 1:
            listed = ", ".join(f"{_g(hv)} mm (row {rows[i]})" for hv, i in zip(group["h"], group["i"]))
            err.append(f"{src}: row {rows[group['i'].iloc[1]]}: plate {plates[p_code]} has different thicknesses: {listed}")

    # n: one per wavelength
    has_n = np.isfinite(n) & np.isfinite(w)
    if has_n.any():
        pairs = pd.DataFrame({"w": w[has_n], "n": n[has_n], "i": np.flatnonzero(has_n)}).drop_duplicates(["w", "n"])
        for wv, group in pairs.groupby("w", sort=True):
            if len(group) > 1:
                listed = ", ".join(f"{_g(nv)} (row {rows[i]})" for nv, i in zip(group["n"], group["i"]))
                err.append(f"{src}: row {rows[group['i'].iloc[1]]}: wavelength {_g(wv)} nm has different n: {listed}")

    # duplicates: the same point twice
    key_ok = (plate >= 0) & (q >= 0) & np.isfinite(w) & np.isfinite(inc) & (integral | (np.isfinite(th) & np.isfinite(ph)))
    keys = pd.DataFrame({"p": plate, "q": q, "w": w, "i": inc, "t": np.where(angular, th, -1.0),
                         "f": np.where(angular, ph, -1.0)})[key_ok]
    dup = keys.duplicated(keep=False).to_numpy()
    first_of = np.ones(len(df), bool)
    if dup.any():
        # vectorised: a whole file pasted twice must not loop in Python per row
        idx = np.flatnonzero(key_ok)[dup]
        gid = keys[dup].groupby(list(keys.columns), sort=False).ngroup().to_numpy()
        order = np.lexsort((idx, gid))
        idx, gid = idx[order], gid[order]
        start = np.r_[True, gid[1:] != gid[:-1]]
        first = idx[np.maximum.accumulate(np.where(start, np.arange(idx.size), 0))]

        def same(a):
            return (a[idx] == a[first]) | (np.isnan(a[idx]) & np.isnan(a[first]))

        agree = pd.Series(same(v) & same(u)).groupby(gid).all().to_numpy()
        first_of[idx[~start]] = False
        bounds = np.r_[np.flatnonzero(start), idx.size]
        group_rows = [rows[idx[a:b]] for a, b in zip(bounds[:-1], bounds[1:])]
        for ok, out, text in ((False, err, "the same point (plate, wavelength, incidence, quantity, angles) with "
                                            "different values or uncertainties"),
                              (True, warn, "identical duplicate rows, kept once")):
            groups = np.flatnonzero(agree == ok)
            for g in groups[:MAX_LISTED]:
                out.append(f"{src}: rows {', '.join(map(str, group_rows[g]))}: {text}")
            if groups.size > MAX_LISTED:
                out.append(f"{src}: {groups.size - MAX_LISTED} more groups of rows like these: {text}")
    return dict(plate=plate, plates=plates, q=q, rows=rows, keep=first_of, **x)


def _build(t, header, src, rep):
    """The dataset from checked rows plus the header comment's coords, attrs and variables."""
    err, ign = rep.errors, rep.ignored
    keep = t["keep"]
    hc = header.get("coords", {}) if isinstance(header.get("coords", {}), dict) else {}
    try:
        plates = [str(p) for p in hc.get("plate", [])]
        plates += [p for p in t["plates"] if p not in plates and p != ""]
        coords = {"plate": np.array(plates, dtype=str)}
        angular = t["q"] >= 2
        for name, sel in (("wavelength_nm", keep), ("incidence_deg", keep),
                          ("theta_deg", keep & angular), ("phi_deg", keep & angular)):
            values = np.union1d(_float_array(hc.get(name, [])), pd.unique(t[name][sel]))
            if values.size:
                coords[name] = values.astype(np.float64)
    except (TypeError, ValueError) as e:
        err.append(f"{src}: the '{HEADER_TAG}' comment has invalid coords ({e})")
        return None, None

    p_lut = np.array([plates.index(p) for p in t["plates"]] + [-1], np.int64)
    p_index = p_lut[t["plate"]]
    idx = {name: np.searchsorted(coords[name], t[name]) for name in coords if name != "plate"}
    size = {name: c.size for name, c in coords.items()}
    data_vars, rows_of = {}, {}

    thickness = dict(header.get("thickness_mm", {}) or {})
    from_rows = pd.DataFrame({"p": p_index, "h": t["thickness_mm"]}).drop_duplicates("p")
    for p, h in zip(from_rows["p"], from_rows["h"]):
        label = plates[p]
        if label in thickness and thickness[label] != h:
            err.append(f"{src}: plate {label}: thickness {_g(h)} mm in the rows but {_g(thickness[label])} mm "
                       f"in the '{HEADER_TAG}' comment")
        thickness[label] = float(h)
    missing = [p for p in plates if not _is_number(thickness.get(p))]
    if missing:
        err.append(f"{src}: plate(s) {', '.join(missing)} have no thickness")
        return None, None
    data_vars["thickness_mm"] = (("plate",), np.array([thickness[p] for p in plates], np.float64))

    listed = header.get("variables", [])
    for code, name in enumerate(QUANTITIES):
        sel = keep & (t["q"] == code)
        if not sel.any() and name not in listed:
            continue
        dims = _DIMS[name]
        if any(d not in size for d in dims):
            err.append(f"{src}: '{HEADER_TAG}' comment lists {name} but there are no {name} rows or angles")
            continue
        shape = tuple(size[d] for d in dims)
        at = (p_index[sel],) + tuple(idx[d][sel] for d in dims[1:])
        value, unc = np.full(shape, np.nan), np.full(shape, np.nan)
        value[at], unc[at] = t["value"][sel], t["rel_uncertainty"][sel]
        data_vars[name], data_vars[f"{name}_rel_uncertainty"] = (dims, value), (dims, unc)
        if name in INTEGRAL:
            rows_of[name] = np.zeros(shape, np.int64)
            rows_of[name][at] = t["rows"][sel]

    # per-wavelength variables: header values, then the n column
    n_wl = size["wavelength_nm"]
    wl_vars = header.get("wavelength_vars", {}) or {}
    header_wl = _float_array(hc.get("wavelength_nm", []))
    for name, values in wl_vars.items():
        a = np.full(n_wl, np.nan)
        values = _float_array(values)
        if values.size != header_wl.size:
            err.append(f"{src}: '{HEADER_TAG}' comment: {name} has {values.size} values for "
                       f"{header_wl.size} wavelengths")
            continue
        a[np.searchsorted(coords["wavelength_nm"], header_wl)] = values
        data_vars[name] = (("wavelength_nm",), a)
    has_n = keep & np.isfinite(t["n"])
    if has_n.any():
        a = data_vars.get("n", (None, np.full(n_wl, np.nan)))[1]
        at = idx["wavelength_nm"][has_n]
        clash = ~np.isnan(a[at]) & (a[at] != t["n"][has_n])
        if clash.any():
            err.append(f"{src}: row {t['rows'][has_n][clash][0]}: n differs from the '{HEADER_TAG}' comment's n")
        a[at] = t["n"][has_n]
        data_vars["n"] = (("wavelength_nm",), a)
        lacking = coords["wavelength_nm"][np.isnan(a)]
        if lacking.size:
            rep.warnings.append(f"{src}: column n: no value at wavelength(s) {', '.join(_g(v) for v in lacking[:MAX_LISTED])} nm")

    attrs = _default_attrs(provenance=f"read from {src}") if "attrs" not in header else _default_attrs()
    for key, value in (header.get("attrs", {}) or {}).items():
        if value is None:
            ign.append(f"{src}: '{HEADER_TAG}' comment: attribute {key} is null, ignored")
            continue
        try:
            attrs[key] = _attr_value(key, value)
        except ValueError as e:
            err.append(f"{src}: '{HEADER_TAG}' comment: {e}")
    attrs.pop("validation_warnings", None)
    if err:
        return None, None
    ds = _decorate(xr.Dataset(data_vars, coords=coords, attrs=attrs))
    return ds, rows_of


# ----------------------------------------------------------------------------- netCDF and the public API

def _load_netcdf(path: Path, rep):
    try:
        ds = xr.load_dataset(path, engine="h5netcdf")
    except Exception as e:  # noqa: BLE001 -- any reader failure means the same thing to the user
        rep.errors.append(f"{path.name}: not a readable netCDF file ({type(e).__name__}: {e})")
        return None
    if "plate" in ds.coords:
        ds = ds.assign_coords(plate=np.asarray(ds["plate"].values, dtype=str))
    ds.attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in ds.attrs.items()}
    ds.attrs.pop("validation_warnings", None)
    return ds


def _load(source, n=None):
    """(dataset or None, report) for a path or a dataset."""
    rep = ValidationReport()
    rows_of = None
    if isinstance(source, xr.Dataset):
        ds, name = source, "<dataset>"
    else:
        path = Path(source)
        name = path.name
        if not path.is_file():
            rep.errors.append(f"{name}: no such file ({path})")
            rep.summary["source"] = name
            return None, rep
        suffix = path.suffix.lower()
        if suffix == ".csv":
            ds, rows_of = _load_csv(path, rep)
        elif suffix in (".nc", ".nc4", ".netcdf"):
            ds = _load_netcdf(path, rep)
        else:
            rep.errors.append(f"{name}: unknown file type {suffix!r}; expected .csv or .nc")
            ds = None
    rep.summary = {"source": name, **rep.summary}
    if ds is not None and n is not None:
        ds = _override_n(ds, n, name, rep)
    if ds is not None:
        _check_dataset(ds, name, rep, rows_of)
        rep.summary.update(_summary(ds, name))
    return (ds if rep.ok else None), rep


def _override_n(ds, n, name, rep):
    if not _is_number(n) or not n >= 1:
        rep.errors.append(f"{name}: n = {n!r} (given by the caller) must be a number >= 1")
        return ds
    replaced = [what for what, present in (("the n column/variable", "n" in ds.data_vars),
                                           ("the n attribute", "n" in ds.attrs),
                                           ("n_dispersion", "n_dispersion" in ds.attrs)) if present]
    if replaced:
        rep.warnings.append(f"{name}: n = {_g(n)} given by the caller replaces {', '.join(replaced)}")
    ds = ds.drop_vars("n", errors="ignore")
    ds.attrs = {k: v for k, v in ds.attrs.items() if k != "n_dispersion"}
    ds.attrs["n"] = float(n)
    return ds


def validate(path_or_ds) -> ValidationReport:
    """Check a CSV file, a netCDF file or a dataset; every problem is collected."""
    return _load(path_or_ds)[1]


def read_dataset(path, *, n=None) -> xr.Dataset:
    """Read a ``.csv`` (long format) or ``.nc`` dataset and validate it.

    ``n`` (a number) sets the host index and replaces any in the file.  Raises
    ``DataError`` listing every error; warnings go to ``warnings`` (DataWarning)
    and to ``ds.attrs["validation_warnings"]`` (a JSON list)."""
    ds, rep = _load(path, n=n)
    if not rep.ok:
        raise DataError(rep)
    for message in rep.warnings:
        warnings.warn(message, DataWarning, stacklevel=2)
    ds.attrs["validation_warnings"] = json.dumps(rep.warnings)
    return ds


def _refuse_invalid(ds):
    rep = validate(ds)
    if not rep.ok:
        raise DataError(rep)


def write_netcdf(ds: xr.Dataset, path) -> None:
    """Write a dataset as netCDF-4 (h5netcdf engine); refuses an invalid dataset."""
    _refuse_invalid(ds)
    out = ds.copy()
    out.attrs = {k: v for k, v in ds.attrs.items() if k != "validation_warnings"}
    # lossless compression: the NaN of unmeasured points and the byte-shuffled
    # mantissas of noisy values pack well
    encoding = {v: {"compression": "gzip", "compression_opts": 4, "shuffle": True}
                for v in out.data_vars if out[v].dtype.kind == "f" and out[v].ndim >= 2}
    out.to_netcdf(path, engine="h5netcdf", encoding=encoding)


def write_csv(ds: xr.Dataset, path) -> None:
    """Write a dataset in the CSV long format with its ``# vsjax-dataset:`` header comment.

    Rows are sorted by plate, wavelength, incidence, quantity (R, T, BRDF, BTDF),
    theta, phi; only measured points are written.  Variables outside the schema
    that are not per-wavelength cannot be written (ValueError: use netCDF)."""
    _refuse_invalid(ds)
    wl_vars = [v for v in ds.data_vars if ds[v].dims == ("wavelength_nm",)]
    other = [v for v in ds.data_vars if v not in _DIMS and v not in wl_vars]
    if other:
        raise ValueError(f"variables {other} cannot be written to CSV; use write_netcdf")
    plates = ds["plate"].values.astype(str)
    quantities = [q for q in QUANTITIES if q in ds.data_vars]
    header = {
        "format": FORMAT_VERSION,
        "attrs": {k: (v.item() if isinstance(v, np.generic) else v)
                  for k, v in sorted(ds.attrs.items()) if k != "validation_warnings"},
        "coords": {c: (plates.tolist() if c == "plate" else _float_list(ds[c].values)) for c in _COORDS if c in ds.coords},
        "thickness_mm": {p: float(h) for p, h in zip(plates, ds["thickness_mm"].values)},
        "variables": quantities,
        "wavelength_vars": {v: _float_list(ds[v].values) for v in wl_vars},
    }
    frames = []
    for q in quantities:
        a = ds[q].values
        at = np.nonzero(~np.isnan(a))
        none = np.full(at[0].size, -1)
        frames.append(pd.DataFrame({
            "p": at[0], "w": at[1], "i": at[2], "q": np.full(at[0].size, QUANTITIES.index(q)),
            "t": at[3] if q in ANGULAR else none, "f": at[4] if q in ANGULAR else none,
            "value": a[at], "u": ds[f"{q}_rel_uncertainty"].values[at]}))
    rows = pd.concat(frames, ignore_index=True).sort_values(["p", "w", "i", "q", "t", "f"], kind="stable")

    # NOTE: formatted by hand, not by DataFrame.to_csv (3x slower here): repr is the
    # shortest string that reads back to the same double, NaN is an empty field, and
    # repeated columns are formatted once per distinct value
    def floats(values):
        return np.array(["" if x != x else repr(x) for x in np.asarray(values, np.float64).tolist()], dtype=object)

    def field(label):
        buf = io.StringIO()
        csv.writer(buf, lineterminator="").writerow([label])  # quotes a label with a comma or quote
        return buf.getvalue()

    def coord(name, index):
        text = np.append(floats(ds[name].values), "") if name in ds.coords else np.array([""], dtype=object)
        return text[index]  # index -1: the empty field of an integral row

    p, w = rows["p"].to_numpy(), rows["w"].to_numpy()
    columns = {
        "plate": np.array([field(x) for x in plates], dtype=object)[p],
        "thickness_mm": floats(ds["thickness_mm"].values)[p],
        "wavelength_nm": floats(ds["wavelength_nm"].values)[w],
        "incidence_deg": floats(ds["incidence_deg"].values)[rows["i"].to_numpy()],
        "quantity": np.array(QUANTITIES, dtype=object)[rows["q"].to_numpy()],
        "theta_deg": coord("theta_deg", rows["t"].to_numpy()),
        "phi_deg": coord("phi_deg", rows["f"].to_numpy()),
        "value": floats(rows["value"].to_numpy()),
        "rel_uncertainty": floats(rows["u"].to_numpy()),
    }
    if "n" in ds.data_vars:
        columns["n"] = floats(ds["n"].values)[w]
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write("# vsjax measurement dataset, CSV long format (one row per value); see vsjax._dataset\n")
        f.write(f"{HEADER_TAG} {json.dumps(header, ensure_ascii=False)}\n")
        f.write(",".join(columns) + "\n")
        for line in map(",".join, zip(*columns.values())):
            f.write(line)
            f.write("\n")


def host_index(ds: xr.Dataset, wavelength_nm):
    """Host refractive index at wavelength_nm (nm): from the ``n`` variable
    (linear interpolation between its wavelengths, no extrapolation), else the
    ``n`` attribute, else ``n_dispersion``.  A float for a float, else an array."""
    wl = np.asarray(wavelength_nm, np.float64)
    if "n" in ds.data_vars:
        w, n = ds["wavelength_nm"].values, ds["n"].values
        ok = np.isfinite(n)
        if not ok.any():
            raise ValueError("host index: the dataset's n variable has no values")
        w, n = w[ok], n[ok]
        outside = (wl < w[0]) | (wl > w[-1])
        if np.any(outside):
            raise ValueError(f"host index: n is known from {_g(w[0])} to {_g(w[-1])} nm only, asked for "
                             f"{', '.join(_g(v) for v in np.atleast_1d(wl)[np.atleast_1d(outside)])} nm")
        out = np.interp(wl, w, n)
    elif "n" in ds.attrs:
        out = np.full(wl.shape, float(ds.attrs["n"]))
    elif "n_dispersion" in ds.attrs:
        out = np.asarray(refractive_index(json.loads(ds.attrs["n_dispersion"]), wl))
    else:
        raise ValueError("host index: the dataset has no n variable, n attribute or n_dispersion; "
                         "give n (e.g. --n 1.495, or read_dataset(path, n=1.495)) or add an n column")
    return float(out) if out.ndim == 0 else out
