"""Dataset I/O benchmark: load and validate a full-size angular CSV dataset.

    python benchmarks/dataset.py

Generates in a temporary directory a 36-wavelength, 3-plate angular dataset
(BRDF at incidences 10, 20, 30, 45, 60 degrees; BTDF at 0, 10, 20, 30, 45, 60;
theta 0..88 step 2, phi 0..180 step 15; the 2-degree cone around the specular
direction unmeasured, as on the instrument) with an n column, writes it with
``write_csv`` and times ``read_dataset`` (parse + validate + build), ``validate``
alone and ``write_netcdf``/netCDF read for comparison.  Target: load + validate
under 2 s on the 2-core development machine.  Timings are wall-clock, the best
of three runs.  Prints a table and writes benchmarks/results/dataset.json.
"""

import json
import math
import os
import platform
import tempfile
import time
import warnings

import numpy as np

import vsjax
from vsjax._dataset import DataWarning, make_dataset, read_dataset, validate, write_csv, write_netcdf
from vsjax._dispersion import pmma

TARGET_S = 2.0
WAVELENGTHS_NM = np.linspace(400.0, 750.0, 36)
PLATES_MM = {"P1": 1.55, "P2": 1.98, "P3": 3.15}
BRDF_INCIDENCES = (10.0, 20.0, 30.0, 45.0, 60.0)
BTDF_INCIDENCES = (0.0, 10.0, 20.0, 30.0, 45.0, 60.0)
THETA = np.arange(0.0, 89.0, 2.0)
PHI = np.arange(0.0, 181.0, 15.0)
SPECULAR_CONE_DEG = 2.0


def synthetic_dataset():
    """Smooth, plausible BRDF/BTDF values (a Lambertian part and a forward lobe) with 1% noise."""
    rng = np.random.default_rng(0)
    incidence = np.array(sorted(set(BRDF_INCIDENCES) | set(BTDF_INCIDENCES)))
    shape = (len(PLATES_MM), WAVELENGTHS_NM.size, incidence.size, THETA.size, PHI.size)
    th, ph = np.radians(THETA)[:, None], np.radians(PHI)[None, :]
    out = {}
    for q, incs, level in (("BRDF", BRDF_INCIDENCES, 0.16), ("BTDF", BTDF_INCIDENCES, 0.12)):
        f = np.full(shape, np.nan)
        for k, sigma in enumerate(incidence):
            if sigma not in incs:
                continue
            s = math.radians(sigma)
            # cosine of the angle between the exit direction and the mirror/undeviated one
            c = np.cos(th) * np.cos(s) + np.sin(th) * np.sin(s) * np.cos(ph)
            lobe = level * (1.0 + 0.5 * np.clip(c, 0, None) ** 8)
            if q == "BRDF":
                lobe = np.where(np.degrees(np.arccos(np.clip(c, -1, 1))) < SPECULAR_CONE_DEG, np.nan, lobe)
            f[:, :, k] = lobe * (1.0 + 0.01 * rng.standard_normal(shape[:2] + lobe.shape))
        out[q] = f
    return make_dataset(PLATES_MM, WAVELENGTHS_NM, incidence_deg=incidence, theta_deg=THETA, phi_deg=PHI,
                        BRDF=out["BRDF"], BTDF=out["BTDF"], n=pmma(WAVELENGTHS_NM), provenance="benchmarks/dataset.py",
                        instrument={"specular_cone_deg": SPECULAR_CONE_DEG, "theta_max_deg": 88.0})


def best_of(fn, repeats=3):
    best, out = math.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def main():
    warnings.simplefilter("ignore", DataWarning)
    t0 = time.perf_counter()
    ds = synthetic_dataset()
    make_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        csv_path, nc_path = os.path.join(tmp, "angular.csv"), os.path.join(tmp, "angular.nc")
        _, write_csv_s = best_of(lambda: write_csv(ds, csv_path), repeats=1)
        loaded, read_csv_s = best_of(lambda: read_dataset(csv_path))
        report, validate_csv_s = best_of(lambda: validate(csv_path))
        _, write_nc_s = best_of(lambda: write_netcdf(loaded, nc_path), repeats=1)
        _, read_nc_s = best_of(lambda: read_dataset(nc_path))
        csv_mb, nc_mb = os.path.getsize(csv_path) / 2**20, os.path.getsize(nc_path) / 2**20
    rows = report.summary["rows_read"]
    result = {
        "benchmark": "dataset",
        "vsjax_version": vsjax.__version__,
        "machine": {"processor": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "date": time.strftime("%Y-%m-%d"),
        "dataset": {"plates": len(PLATES_MM), "wavelengths": int(WAVELENGTHS_NM.size),
                    "brdf_incidences_deg": list(BRDF_INCIDENCES), "btdf_incidences_deg": list(BTDF_INCIDENCES),
                    "theta_points": int(THETA.size), "phi_points": int(PHI.size),
                    "angular_points": report.summary["angular_points"]},
        "rows": rows,
        "csv_mb": csv_mb,
        "netcdf_mb": nc_mb,
        "times_s": {"make_dataset": make_s, "write_csv": write_csv_s, "read_csv_load_validate": read_csv_s,
                    "validate_csv": validate_csv_s, "write_netcdf": write_nc_s, "read_netcdf_load_validate": read_nc_s},
        "rows_per_s": rows / read_csv_s,
        "target_s": TARGET_S,
        "meets_target": read_csv_s < TARGET_S,
        "validation": {"errors": len(report.errors), "warnings": len(report.warnings), "ignored": len(report.ignored)},
    }
    print(f"dataset benchmark (vsjax {vsjax.__version__}): {rows} rows, CSV {csv_mb:.1f} MiB, netCDF {nc_mb:.1f} MiB")
    print(f"{'step':<28}{'seconds':>10}")
    for step, s in result["times_s"].items():
        print(f"{step:<28}{s:>10.3f}")
    print(f"load + validate CSV: {rows / read_csv_s:,.0f} rows/s, target < {TARGET_S} s: "
          f"{'met' if result['meets_target'] else 'MISSED'}")
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "dataset.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
