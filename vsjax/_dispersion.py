"""Host refractive index n(lambda): constant, Cauchy, Sellmeier and PMMA.

Protocol
--------
Every formula takes the vacuum wavelength in nm (a float or an array of any
shape) and returns n with the same shape (a float for a float).  Inside, the
formulas work with lambda in micrometres, as their coefficients are tabulated:

- constant:  n = N
- Cauchy:    n = A + B / lambda_um^2 + C / lambda_um^4   (B in um^2, C in um^4)
- Sellmeier: n^2 = 1 + sum_i B_i lambda_um^2 / (lambda_um^2 - C_i)
             (the standard form; B_i dimensionless, C_i in um^2, any number of
             terms, usually 3)
- PMMA:      the one-term Sellmeier fit of Sultanova, Kasarova and Nikolov,
             "Dispersion properties of optical polymers", Acta Physica Polonica A
             116, 585 (2009): B = 1.1819, C = 0.011313 um^2, fitted to their
             measurements from 437 to 1052 nm (n = 1.4906 at 587.6 nm).

A dataset stores a formula as a JSON dict in its ``n_dispersion`` attribute,
``{"formula": "constant", "n": 1.495}``, ``{"formula": "cauchy", "A": ..., "B":
..., "C": ...}`` (B and C default to 0), ``{"formula": "sellmeier", "B": [...],
"C": [...]}`` or ``{"formula": "pmma"}``; ``refractive_index(spec, wavelength_nm)``
evaluates such a dict and ``dispersion_problems(spec)`` says what is wrong with one.
"""

import math
from collections.abc import Mapping

import numpy as np

FORMULAS = ("constant", "cauchy", "sellmeier", "pmma")

_KEYS = {"constant": ("n",), "cauchy": ("A", "B", "C"), "sellmeier": ("B", "C"), "pmma": ()}

# Sultanova et al. (2009), PMMA, one Sellmeier term; their fit covers 437-1052 nm
PMMA_SELLMEIER_B = (1.1819,)
PMMA_SELLMEIER_C_UM2 = (0.011313,)
PMMA_RANGE_NM = (437.0, 1052.0)


def _um(wavelength_nm):
    return np.asarray(wavelength_nm, dtype=np.float64) / 1000.0


def _out(n, wavelength_nm):
    # a float in, a float out; arrays keep their shape
    return float(n) if np.ndim(wavelength_nm) == 0 else n


def constant(wavelength_nm, n):
    """n(lambda) = n at every wavelength."""
    return _out(np.full(np.shape(wavelength_nm), float(n)), wavelength_nm)


def cauchy(wavelength_nm, A, B=0.0, C=0.0):
    """Cauchy: n = A + B / lambda_um^2 + C / lambda_um^4 (B in um^2, C in um^4)."""
    lam2 = _um(wavelength_nm) ** 2
    return _out(A + B / lam2 + C / lam2**2, wavelength_nm)


def sellmeier(wavelength_nm, B, C):
    """Sellmeier: n^2 = 1 + sum_i B_i lambda_um^2 / (lambda_um^2 - C_i), C_i in um^2."""
    B, C = np.atleast_1d(np.asarray(B, np.float64)), np.atleast_1d(np.asarray(C, np.float64))
    if B.shape != C.shape or B.ndim != 1:
        raise ValueError(f"Sellmeier B and C need the same number of terms, got {B.size} and {C.size}")
    lam2 = _um(wavelength_nm) ** 2
    n2 = 1.0 + sum(b * lam2 / (lam2 - c) for b, c in zip(B, C))
    return _out(np.sqrt(n2), wavelength_nm)


def pmma(wavelength_nm):
    """PMMA after Sultanova et al. (2009); about 1.4906 at 587.6 nm."""
    return sellmeier(wavelength_nm, PMMA_SELLMEIER_B, PMMA_SELLMEIER_C_UM2)


def dispersion_problems(spec) -> list[str]:
    """What is wrong with a dispersion dict (empty list when it can be evaluated)."""
    if not isinstance(spec, Mapping):
        return [f"must be a dict with a 'formula' key, got {type(spec).__name__}"]
    formula = spec.get("formula")
    if formula not in FORMULAS:
        return [f"unknown formula {formula!r}; expected one of {', '.join(FORMULAS)}"]
    problems = []

    def number(key, required=True):
        value = spec.get(key)
        if value is None and not required:
            return
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            problems.append(f"{formula}: {key} must be a finite number, got {value!r}")

    if formula == "constant":
        number("n")
    elif formula == "cauchy":
        number("A")
        number("B", required=False)
        number("C", required=False)
    elif formula == "sellmeier":
        B, C = spec.get("B"), spec.get("C")
        lists = [isinstance(v, (list, tuple)) and len(v) > 0 for v in (B, C)]
        if not all(lists):
            problems.append("sellmeier: B and C must be non-empty lists of numbers")
        elif len(B) != len(C):
            problems.append(f"sellmeier: B and C need the same number of terms, got {len(B)} and {len(C)}")
        elif not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in [*B, *C]):
            problems.append("sellmeier: B and C must hold finite numbers")
    # "source" is free text (where the coefficients come from)
    unknown = set(spec) - {"formula", "source", *_KEYS[formula]}
    if unknown:
        problems.append(f"{formula}: unknown keys {sorted(unknown)}")
    return problems


def refractive_index(spec, wavelength_nm):
    """Evaluate a dispersion dict (see the module docstring) at wavelength_nm (nm)."""
    problems = dispersion_problems(spec)
    if problems:
        raise ValueError("n_dispersion: " + "; ".join(problems))
    formula = spec["formula"]
    if formula == "constant":
        return constant(wavelength_nm, spec["n"])
    if formula == "cauchy":
        return cauchy(wavelength_nm, spec["A"], spec.get("B", 0.0), spec.get("C", 0.0))
    if formula == "sellmeier":
        return sellmeier(wavelength_nm, spec["B"], spec["C"])
    return pmma(wavelength_nm)
