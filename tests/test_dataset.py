"""Datasets: malformed files refused with the problem and row named, lossless
round trips CSV -> dataset -> netCDF -> dataset -> CSV, warnings, host index."""

import json
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vsjax._dataset import (
    MAX_LISTED,
    DataError,
    DataWarning,
    ValidationReport,
    host_index,
    make_dataset,
    read_dataset,
    validate,
    write_csv,
    write_netcdf,
)
from vsjax._dispersion import pmma

HEADER = "plate,thickness_mm,wavelength_nm,incidence_deg,quantity,theta_deg,phi_deg,value,rel_uncertainty"
# line 1 is a comment and line 2 the column header, so data rows start at line 3
GOOD = [
    "A,1.55,500,8,R,,,0.5,0.01",  # 3
    "A,1.55,500,8,T,,,0.4,",  # 4
    "A,1.55,500,10,BRDF,20,0,0.15,",  # 5
    "A,1.55,500,10,BTDF,20,180,0.1,0.02",  # 6
    "B,3.15,500,8,R,,,0.55,",  # 7
    "B,3.15,500,8,T,,,0.3,",  # 8
]


def write(tmp_path, lines, name="data.csv", header=HEADER, comment="# a comment line"):
    path = tmp_path / name
    text = "\n".join([comment, header, *lines] if header is not None else lines)
    path.write_text(text + ("\n" if text else ""))
    return path


def replaced(row, line):
    """GOOD with file row `row` (1-based line number) replaced by `line`."""
    lines = list(GOOD)
    lines[row - 3] = line
    return lines


def errors_of(path):
    rep = validate(path)
    assert not rep.ok
    with pytest.raises(DataError) as info:
        read_dataset(path)
    assert isinstance(info.value, ValueError)
    assert info.value.report.errors == rep.errors
    for e in rep.errors:
        assert e in str(info.value)
    return rep.errors


def assert_names(errors, *fragments):
    assert any(all(f in e for f in fragments) for e in errors), (fragments, errors)


# (case id, file lines after the column header, fragments one error must contain)
MALFORMED = [
    ("unknown quantity", replaced(5, "A,1.55,500,10,BSDF,20,0,0.15,"), ["row 5:", "unknown quantity 'BSDF'"]),
    ("lowercase quantity", replaced(5, "A,1.55,500,10,brdf,20,0,0.15,"), ["row 5:", "unknown quantity 'brdf'", "case"]),
    ("non-numeric value", replaced(3, "A,1.55,500,8,R,,,abc,0.01"), ["row 3:", "value 'abc' is not a number"]),
    ("infinite value", replaced(4, "A,1.55,500,8,T,,,inf,"), ["row 4:", "value 'inf' is not finite"]),
    ("nan value", replaced(4, "A,1.55,500,8,T,,,nan,"), ["row 4:", "value 'nan' is not finite"]),
    ("empty value", replaced(4, "A,1.55,500,8,T,,,,"), ["row 4:", "value is empty"]),
    ("negative R", replaced(3, "A,1.55,500,8,R,,,-0.1,0.01"), ["row 3:", "negative R value -0.1"]),
    ("negative BTDF", replaced(6, "A,1.55,500,10,BTDF,20,180,-0.001,"), ["row 6:", "negative BTDF value -0.001"]),
    ("BRDF without angles", replaced(5, "A,1.55,500,10,BRDF,,,0.15,"), ["row 5:", "BRDF row without theta_deg and phi_deg"]),
    ("BTDF without phi", replaced(6, "A,1.55,500,10,BTDF,20,,0.1,"), ["row 6:", "BTDF row without theta_deg and phi_deg"]),
    ("R with angles", replaced(3, "A,1.55,500,8,R,8,0,0.5,0.01"), ["row 3:", "R row with an angle"]),
    ("theta above 90", replaced(5, "A,1.55,500,10,BRDF,95,0,0.15,"), ["row 5:", "theta_deg 95 is outside [0, 90]"]),
    ("negative theta", replaced(5, "A,1.55,500,10,BRDF,-5,0,0.15,"), ["row 5:", "theta_deg -5 is outside [0, 90]"]),
    ("phi above 180", replaced(6, "A,1.55,500,10,BTDF,20,270,0.1,"), ["row 6:", "phi_deg 270 is outside [0, 180]"]),
    ("grazing incidence", replaced(3, "A,1.55,500,90,R,,,0.5,"), ["row 3:", "incidence_deg 90 is outside [0, 90)"]),
    ("negative incidence", replaced(3, "A,1.55,500,-5,R,,,0.5,"), ["row 3:", "incidence_deg -5 is outside [0, 90)"]),
    ("negative uncertainty", replaced(3, "A,1.55,500,8,R,,,0.5,-0.01"), ["row 3:", "rel_uncertainty -0.01 is negative"]),
    ("infinite uncertainty", replaced(3, "A,1.55,500,8,R,,,0.5,inf"), ["row 3:", "rel_uncertainty 'inf' is not finite"]),
    ("thickness in micrometres", [r.replace("1.55", "1550") for r in GOOD],
     ["row 3:", "plate A", "1550 mm is outside the plausible range 0.05 to 50 mm", "micrometres"]),
    ("thickness in metres", [r.replace("3.15", "0.00315") for r in GOOD],
     ["row 7:", "plate B", "0.00315 mm is outside the plausible range 0.05 to 50 mm", "metres"]),
    ("zero thickness", [r.replace("3.15", "0") for r in GOOD], ["row 7:", "plate B", "must be positive"]),
    ("two thicknesses", replaced(4, "A,1.6,500,8,T,,,0.4,"),
     ["row 4:", "plate A has different thicknesses", "1.55 mm (row 3)", "1.6 mm (row 4)"]),
    ("disagreeing duplicates", [*GOOD, "A,1.55,500,8,R,,,0.52,0.01"], ["rows 3, 9:", "different values"]),
    ("duplicate with another uncertainty", [*GOOD, "A,1.55,500,8,R,,,0.5,"], ["rows 3, 9:", "or uncertainties"]),
    ("wavelength in micrometres", replaced(3, "A,1.55,0.5,8,R,,,0.5,"),
     ["row 3:", "wavelength_nm 0.5 is outside the plausible range 200 to 3000 nm", "micrometres"]),
    ("wavelength too long", replaced(3, "A,1.55,5000,8,R,,,0.5,"), ["row 3:", "wavelength_nm 5000 is outside"]),
    ("non-numeric wavelength", replaced(3, "A,1.55,500nm,8,R,,,0.5,"), ["row 3:", "wavelength_nm '500nm' is not a number"]),
    ("non-numeric thickness", replaced(3, "A,1.55 mm,500,8,R,,,0.5,"), ["row 3:", "thickness_mm '1.55 mm' is not a number"]),
    ("empty incidence", replaced(3, "A,1.55,500,,R,,,0.5,"), ["row 3:", "incidence_deg is empty"]),
    ("empty plate", replaced(4, ",1.55,500,8,T,,,0.4,"), ["row 4:", "plate is empty"]),
    ("too few fields", replaced(4, "A,1.55,500,8,T,,0.4,"), ["row 4:", "8 fields, the column header has 9"]),
    ("too many fields", replaced(4, "A,1.55,500,8,T,,,0.4,,1"), ["row 4:", "10 fields, the column header has 9"]),
]


@pytest.mark.parametrize("lines, fragments", [c[1:] for c in MALFORMED], ids=[c[0] for c in MALFORMED])
def test_malformed_rows_refused(tmp_path, lines, fragments):
    path = write(tmp_path, lines)
    errors = errors_of(path)
    assert_names(errors, "data.csv: ", *fragments)


@pytest.mark.parametrize("header, fragments", [
    (HEADER.replace(",value", ""), ["row 2 (column header)", "missing column(s) value"]),
    (HEADER.replace("quantity", "qty"), ["missing column(s) quantity"]),
    (HEADER.replace("wavelength_nm", "plate"), ["duplicate columns ['plate']"]),
])
def test_bad_column_header(tmp_path, header, fragments):
    errors = errors_of(write(tmp_path, GOOD, header=header))
    assert_names(errors, "data.csv: ", *fragments)


def test_no_header_line_hint(tmp_path):
    errors = errors_of(write(tmp_path, GOOD, header=None))
    assert_names(errors, "data.csv: row 1 (column header)", "missing column(s)", "must be the column header")


@pytest.mark.parametrize("text, fragment", [
    ("", "the file is empty"),
    ("# only\n# comments\n\n", "only comments or blank lines"),
    ("# c\n" + HEADER + "\n", "no data rows after the column header (row 2)"),
])
def test_empty_files(tmp_path, text, fragment):
    path = tmp_path / "data.csv"
    path.write_text(text)
    assert_names(errors_of(path), "data.csv: ", fragment)


def test_n_column_problems(tmp_path):
    lines = [r + ",1.49" for r in GOOD]
    lines[0] = GOOD[0] + ",0.9"
    lines[3] = GOOD[3] + ",1.5"
    errors = errors_of(write(tmp_path, lines, header=HEADER + ",n"))
    assert_names(errors, "row 3:", "n 0.9 is below 1")
    assert_names(errors, "wavelength 500 nm has different n", "1.49 (row 4)", "1.5 (row 6)")


def test_brdf_rows_without_angle_columns(tmp_path):
    header = "plate,thickness_mm,wavelength_nm,incidence_deg,quantity,value"
    errors = errors_of(write(tmp_path, ["A,1.55,500,8,R,0.5", "A,1.55,500,10,BRDF,0.15"], header=header))
    assert_names(errors, "column theta_deg is missing", "row 4")


def test_bad_header_comment(tmp_path):
    errors = errors_of(write(tmp_path, GOOD, comment="# vsjax-dataset: {not json"))
    assert_names(errors, "data.csv: row 1:", "not a valid JSON object")


def test_not_utf8_and_unknown_type(tmp_path):
    path = tmp_path / "data.csv"
    path.write_bytes(("# c\n" + HEADER + "\n").encode() + b"A\xff,1.55,500,8,R,,,0.5,\n")
    assert_names(errors_of(path), "data.csv: row 3:", "not UTF-8")
    other = tmp_path / "data.txt"
    other.write_text("x")
    assert_names(validate(other).errors, "data.txt", "unknown file type '.txt'")
    assert_names(validate(tmp_path / "missing.csv").errors, "missing.csv: no such file")


def test_every_problem_collected(tmp_path):
    lines = list(GOOD)
    lines[0] = "A,1.55,500,8,R,,,-0.5,"  # row 3
    lines[2] = "A,1.55,500,10,BRDF,95,0,0.15,"  # row 5
    lines[3] = "A,1.55,500,10,BXDF,20,180,0.1,"  # row 6
    lines[5] = "B,3.15,500,8,T,,,0.3,-1"  # row 8
    errors = errors_of(write(tmp_path, lines))
    for fragment in ("row 3: negative R", "row 5: theta_deg 95", "row 6: unknown quantity", "row 8: rel_uncertainty -1"):
        assert_names(errors, fragment)
    assert len(errors) == 4


def test_repeated_problem_is_summarised(tmp_path):
    lines = [f"A,1.55,500,10,BRDF,{t},0,-0.1," for t in range(50)]
    errors = errors_of(write(tmp_path, lines))
    assert len(errors) == MAX_LISTED + 1
    assert errors[0].startswith("data.csv: row 3: negative BRDF")
    assert f"row {3 + MAX_LISTED} and {50 - MAX_LISTED - 1} later ones: the same problem" in errors[-1]


def test_comment_lines_count_in_row_numbers(tmp_path):
    lines = ["# between rows", *replaced(4, "A,1.55,500,8,T,,,-0.4,")]
    errors = errors_of(write(tmp_path, lines))
    assert_names(errors, "data.csv: row 5: negative T")


def test_netcdf_problems(tmp_path):
    garbage = tmp_path / "bad.nc"
    garbage.write_bytes(b"not a netCDF file")
    assert_names(errors_of(garbage), "bad.nc: not a readable netCDF file")
    ds = read_dataset(write(tmp_path, GOOD))
    bad = ds.copy(deep=True)
    bad["BRDF"][0, 0, 1, 0, 0] = -0.5
    bad["thickness_mm"][1] = 3150.0
    bad.attrs["declared_rel_accuracy"] = -1.0
    bad.to_netcdf(tmp_path / "bad2.nc", engine="h5netcdf")
    errors = errors_of(tmp_path / "bad2.nc")
    assert_names(errors, "bad2.nc: variable BRDF at plate=A, wavelength_nm=500, incidence_deg=10, theta_deg=20, "
                         "phi_deg=0: negative value -0.5")
    assert_names(errors, "bad2.nc: variable thickness_mm: plate B", "micrometres")
    assert_names(errors, "attribute declared_rel_accuracy")
    with pytest.raises(DataError):
        write_netcdf(bad, tmp_path / "refused.nc")


def test_make_dataset_refuses_bad_values_and_shapes():
    with pytest.raises(DataError, match="variable R at plate=A, wavelength_nm=500, incidence_deg=0: negative"):
        make_dataset({"A": 1.0}, [500.0], incidence_deg=[0.0], R=[[[-0.2]]])
    with pytest.raises(ValueError, match=r"R must have shape \(1, 1, 1\)"):
        make_dataset({"A": 1.0}, [500.0], incidence_deg=[0.0], R=[[0.2]])
    with pytest.raises(ValueError, match="BRDF needs the coordinates theta_deg, phi_deg"):
        make_dataset({"A": 1.0}, [500.0], incidence_deg=[10.0], BRDF=np.ones((1, 1, 1, 1, 1)))
    with pytest.raises(DataError, match="strictly increasing"):
        make_dataset({"A": 1.0}, [600.0, 500.0], incidence_deg=[0.0], R=[[[0.2], [0.3]]])
    with pytest.raises(DataError, match="no measured values"):
        make_dataset({"A": 1.0}, [500.0], incidence_deg=[0.0], R=[[[np.nan]]])
    with pytest.raises(DataError, match="label ' A' is not allowed"):
        make_dataset({" A": 1.0}, [500.0], incidence_deg=[0.0], R=[[[0.2]]])
    with pytest.raises(DataError, match="true_kappa at wavelength_nm=500: 1.5 must be in"):
        make_dataset({"A": 1.0}, [500.0], incidence_deg=[0.0], R=[[[0.2]]], true_kappa=1.5)
    with pytest.raises(DataError, match="n_dispersion: unknown formula"):
        make_dataset({"A": 1.0}, [500.0], incidence_deg=[0.0], R=[[[0.2]]], n_dispersion={"formula": "x"})


# ----------------------------------------------------------------------------- warnings and ignored

def read_warned(path, fragment):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = read_dataset(path)
    assert any(issubclass(w.category, DataWarning) and fragment in str(w.message) for w in caught), caught
    kept = json.loads(ds.attrs["validation_warnings"])
    assert any(fragment in w for w in kept), kept
    return ds


def test_identical_duplicates_kept_once(tmp_path):
    ds = read_warned(write(tmp_path, [*GOOD, GOOD[2]]), "rows 5, 9: identical duplicate rows, kept once")
    assert ds["BRDF"].sel(plate="A", incidence_deg=10.0, theta_deg=20.0, phi_deg=0.0).item() == 0.15
    assert validate(tmp_path / "data.csv").summary["rows_read"] == 7


def test_uneven_plate_coverage(tmp_path):
    lines = [*GOOD, "A,1.55,600,8,R,,,0.5,", "A,1.55,600,8,T,,,0.4,"]
    ds = read_warned(write(tmp_path, lines), "R measured for plate(s) A but not for B")
    assert np.isnan(ds["R"].sel(plate="B", wavelength_nm=600.0)).all()


def test_r_plus_t_above_one(tmp_path):
    lines = replaced(8, "B,3.15,500,8,T,,,0.6,")  # R + T = 1.15 > 1 + 0.07 * 1.15
    read_warned(write(tmp_path, lines), "rows 7 and 8 (plate=B, wavelength_nm=500, incidence_deg=8): R + T = 1.15")
    # within the accuracy: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        read_dataset(write(tmp_path, replaced(8, "B,3.15,500,8,T,,,0.48,"), name="ok.csv"))


def test_ignored_is_listed(tmp_path):
    header = HEADER + ",operator"
    lines = [r + ",me" for r in GOOD]
    lines.insert(2, "")
    lines.insert(3, ",,,,,,,,,")
    rep = validate(write(tmp_path, lines, header=header))
    assert rep.ok, rep.errors
    text = "\n".join(rep.ignored)
    assert "unknown column 'operator' ignored" in text
    assert "1 blank line(s) ignored (row(s) 5)" in text
    assert "1 row(s) with every field empty ignored (row(s) 6)" in text


def test_report_format_and_dict(tmp_path):
    rep = validate(write(tmp_path, [*GOOD, GOOD[0]]))
    assert isinstance(rep, ValidationReport) and rep.ok
    s = rep.summary
    assert s["plates"] == {"A": 1.55, "B": 3.15}
    assert s["wavelengths"] == {"count": 1, "min_nm": 500.0, "max_nm": 500.0}
    assert s["incidences_deg"] == {"R": [8.0], "T": [8.0], "BRDF": [10.0], "BTDF": [10.0]}
    assert (s["integral_points"], s["angular_points"], s["rows_read"]) == (4, 2, 7)
    json.dumps(rep.to_dict())
    lines = rep.format().splitlines()
    assert lines[0].startswith("data.csv: OK")
    assert "warning: data.csv: rows 3, 9: identical duplicate rows, kept once" in lines
    bad = validate(write(tmp_path, replaced(3, "A,1.55,500,8,R,,,-1,"), name="bad.csv"))
    assert "error: bad.csv: row 3: negative R value -1 (R cannot be negative)" in bad.format().splitlines()


def test_lenient_layout(tmp_path):
    """Spaces after commas, CRLF line ends, a byte-order mark, quoted labels, any column order."""
    text = "\ufeff# exported\r\n" + "plate, thickness_mm, quantity, wavelength_nm, incidence_deg, value\r\n"
    text += '"A, left", 1.55, R, 500, 8, 0.5\r\nA, 2.0, T, 500, 8, 0.4\r\n'
    text += '"A, left", 1.55, T, 500, 8, 0.4\r\nA, 2.0, R, 500, 8, 0.5\r\n'
    path = tmp_path / "lenient.csv"
    path.write_bytes(text.encode("utf-8"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        ds = read_dataset(path)
    assert ds["plate"].values.tolist() == ["A, left", "A"]
    assert ds["R"].sel(plate="A, left").item() == 0.5
    assert ds.attrs["declared_rel_accuracy"] == 0.07
    assert ds.attrs["provenance"] == "read from lenient.csv"


def test_hand_written_header_comment(tmp_path):
    comment = '# vsjax-dataset: {"attrs": {"declared_rel_accuracy": 0.03, "metadata": {"operator": "J"}, "n": 1.49}}'
    ds = read_dataset(write(tmp_path, GOOD, comment=comment))
    assert ds.attrs["declared_rel_accuracy"] == 0.03
    assert json.loads(ds.attrs["metadata"]) == {"operator": "J"}
    assert host_index(ds, 633.0) == 1.49


# ----------------------------------------------------------------------------- host index

def test_host_index_sources(tmp_path):
    base = dict(incidence_deg=[0.0], R=np.full((1, 3, 1), 0.4))
    wl = [400.0, 500.0, 700.0]
    ds = make_dataset({"A": 1.0}, wl, n=[1.50, 1.49, 1.47], **base)
    assert host_index(ds, 500.0) == 1.49
    assert host_index(ds, 600.0) == pytest.approx(1.48)
    np.testing.assert_array_equal(host_index(ds, np.array([400.0, 700.0])), [1.50, 1.47])
    with pytest.raises(ValueError, match="from 400 to 700 nm only"):
        host_index(ds, 800.0)
    assert host_index(make_dataset({"A": 1.0}, wl, n=1.495, **base), 555.0) == 1.495
    ds = make_dataset({"A": 1.0}, wl, n_dispersion={"formula": "pmma"}, **base)
    assert host_index(ds, 589.3) == pmma(589.3)
    with pytest.raises(ValueError, match="no n variable, n attribute or n_dispersion"):
        host_index(make_dataset({"A": 1.0}, wl, **base), 500.0)


def test_n_column_and_override(tmp_path):
    path = write(tmp_path, [r + ",1.4905" for r in GOOD], header=HEADER + ",n")
    ds = read_dataset(path)
    assert ds["n"].values.tolist() == [1.4905]
    assert host_index(ds, 500.0) == 1.4905
    with pytest.warns(DataWarning, match="n = 1.5 given by the caller replaces the n column"):
        ds = read_dataset(path, n=1.5)
    assert "n" not in ds.data_vars and host_index(ds, 500.0) == 1.5
    with pytest.raises(DataError, match="must be a number >= 1"):
        read_dataset(path, n=0.5)


# ----------------------------------------------------------------------------- round trips

def assert_same(a: xr.Dataset, b: xr.Dataset):
    """Identical datasets, floats compared bit for bit (NaN = NaN, -0.0 != 0.0)."""
    a, b = a.copy(), b.copy()
    for d in (a, b):
        d.attrs.pop("validation_warnings", None)
    xr.testing.assert_identical(a, b)
    for name in a.variables:
        x, y = a[name].values, b[name].values
        assert x.dtype == y.dtype, name
        if x.dtype.kind == "f":
            assert np.array_equal(np.isnan(x), np.isnan(y)), name
            assert np.array_equal(x[~np.isnan(x)].view(np.int64), y[~np.isnan(y)].view(np.int64)), name


def sorted_unique(elements, max_size=3):
    return st.lists(elements, min_size=1, max_size=max_size, unique=True).map(sorted)


@st.composite
def dataset_kwargs(draw, kind):
    labels = draw(st.lists(st.text(alphabet='AB01-_ ,"é', min_size=1, max_size=4).filter(lambda s: s == s.strip()),
                           min_size=1, max_size=3, unique=True))
    thickness = {p: draw(st.floats(0.05, 50.0)) for p in labels}
    wl = draw(sorted_unique(st.floats(200.0, 3000.0)))
    inc = draw(sorted_unique(st.floats(0.0, 89.99)))
    kw = dict(thickness_mm=thickness, wavelength_nm=wl, incidence_deg=inc, rel_uncertainty={})
    quantities = {"integral": ["R", "T"], "angular": ["BRDF", "BTDF"], "mixed": list(("R", "T", "BRDF", "BTDF"))}[kind]
    quantities = draw(st.lists(st.sampled_from(quantities), min_size=1, unique=True))
    if any(q in ("BRDF", "BTDF") for q in quantities):
        kw["theta_deg"] = draw(sorted_unique(st.floats(0.0, 90.0)))
        kw["phi_deg"] = draw(sorted_unique(st.floats(0.0, 180.0)))
    for q in quantities:
        shape = (len(labels), len(wl), len(inc))
        if q in ("BRDF", "BTDF"):
            shape += (len(kw["theta_deg"]), len(kw["phi_deg"]))
        values = draw(hnp.arrays(np.float64, shape, elements=st.floats(0.0, 10.0)))
        measured = draw(hnp.arrays(np.bool_, shape))
        measured.flat[0] = True  # at least one value per quantity
        kw[q] = np.where(measured, values, np.nan)
        if draw(st.booleans()):
            kw["rel_uncertainty"][q] = draw(hnp.arrays(np.float64, shape, elements=st.one_of(
                st.just(np.nan), st.floats(0.0, 0.5))))
    n_kind = draw(st.sampled_from(["none", "constant", "column", "dispersion"]))
    if n_kind == "constant":
        kw["n"] = draw(st.floats(1.0, 3.0))
    elif n_kind == "column":
        kw["n"] = draw(hnp.arrays(np.float64, (len(wl),), elements=st.one_of(st.just(np.nan), st.floats(1.0, 3.0))))
    elif n_kind == "dispersion":
        kw["n_dispersion"] = {"formula": "cauchy", "A": 1.48, "B": draw(st.floats(0.0, 0.01))}
    text = st.text(st.characters(blacklist_categories=("Cs", "Cc")), max_size=12)
    kw["declared_rel_accuracy"] = draw(st.floats(0.001, 0.5))
    kw["provenance"] = draw(text)
    kw["metadata"] = draw(st.dictionaries(text, st.one_of(st.integers(-10**6, 10**6), st.floats(-1e6, 1e6), text),
                                          max_size=3))
    if draw(st.booleans()):
        kw["instrument"] = {"specular_cone_deg": 2.0, "theta_max_deg": 85.0}
        kw["true_mu"] = draw(hnp.arrays(np.float64, (len(wl),), elements=st.floats(0.01, 10.0)))
        kw["true_g"] = draw(st.floats(-0.99, 0.99))
        kw["run"] = draw(st.integers(0, 100))
    return kw


@pytest.mark.parametrize("kind", ["integral", "angular", "mixed"])
def test_round_trip_csv_netcdf_csv(kind):
    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(kw=dataset_kwargs(kind))
    def check(kw):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DataWarning)  # R + T > 1 and uneven coverage are fine here
            ds0 = make_dataset(**kw)
            with tempfile.TemporaryDirectory() as tmp:
                a, nc, b = Path(tmp, "a.csv"), Path(tmp, "a.nc"), Path(tmp, "b.csv")
                write_csv(ds0, a)
                ds1 = read_dataset(a)
                write_netcdf(ds1, nc)
                ds2 = read_dataset(nc)
                write_csv(ds2, b)
                assert a.read_bytes() == b.read_bytes()
                ds3 = read_dataset(b)
        assert_same(ds0, ds1)
        assert_same(ds1, ds2)
        assert_same(ds2, ds3)
        if kind == "integral":
            assert "theta_deg" not in ds1.coords and "BRDF" not in ds1
        if kind == "angular":
            assert "R" not in ds1 and "T" not in ds1

    check()


def test_round_trip_keeps_unmeasured_coordinates(tmp_path):
    """A wavelength and an incidence without any value survive through the header comment."""
    R = np.array([[[0.5, np.nan], [np.nan, np.nan]]])
    ds = make_dataset({"A": 1.0}, [500.0, 600.0], incidence_deg=[0.0, 8.0], R=R, true_mu=[0.1, 0.2])
    write_csv(ds, tmp_path / "a.csv")
    assert len(read_dataset(tmp_path / "a.csv")["wavelength_nm"]) == 2
    assert_same(ds, read_dataset(tmp_path / "a.csv"))
    # without the header comment the coordinates are what the rows give
    text = [line for line in (tmp_path / "a.csv").read_text().splitlines() if not line.startswith("#")]
    (tmp_path / "b.csv").write_text("\n".join(text) + "\n")
    ds_b = read_dataset(tmp_path / "b.csv")
    assert ds_b["wavelength_nm"].values.tolist() == [500.0] and "true_mu" not in ds_b
