"""Tests of vsjax._phase: phase functions of the scattering-angle cosine.

References are computed independently of the code under test: the
normalisation and moments by composite Gauss-Legendre quadrature (float64
numpy) of the *unnormalised* kernel (1 + g^2 - 2 g c)^(-gamma), on panels
graded geometrically towards the forward (or backward) peak, so that
g = 0.999 with gamma = 10 (peak width ~1e-6 in c) is integrated to rounding.
Tolerances are stated in units of the working precision eps (or, for the
chi-square test, from the chi-square distribution with a Bonferroni
correction), with the reason next to each.
"""

import math
import pathlib
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

_ROOT = str(pathlib.Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from vsjax._phase import (  # noqa: E402
    GeneralizedHG,
    HenyeyGreenstein,
    Isotropic,
    ghg_g_for_mean_cosine,
    ghg_mean_cosine,
)

F64, F32 = jnp.float64, jnp.float32
EPS64 = float(np.finfo(np.float64).eps)
EPS32 = float(np.finfo(np.float32).eps)

# The ranges the module must cover: g -> 0 (exactly 0 and 1e-6), |g| up to
# 0.999 of both signs; gamma from 0.05 through 1 and 2 (the removable
# singularities of the textbook formulas), 3/2 (HG) and up to 10.
G_EXTREME = (0.0, 1e-6, -1e-6, 0.3, -0.7, 0.999, -0.999)
GAMMA_EXTREME = (0.05, 1.0, 1.5, 2.0, 10.0)
# Finer grid for the deterministic (quadrature) checks, near-singular too.
G_GRID = (0.0, 1e-6, -1e-4, 0.01, 0.049, 0.05, 0.3, -0.5, 0.9, 0.99, 0.999, -0.999)
GAMMA_GRID = (0.05, 0.3, 0.5, 1.0 - 1e-7, 1.0, 1.0 + 1e-7, 1.5, 2.0 - 1e-7, 2.0, 2.0 + 1e-7, 3.0, 10.0)

# ---------------------------------------------------------------------------
# Independent numpy quadrature of the unnormalised kernel
# ---------------------------------------------------------------------------

_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


def _v_edges(g, n=64):
    """Panel edges in v = 1 - e c (distance from the peak end e = sign g).

    Uniform in v, merged with (for |g| >= 0.01) edges uniform in log s,
    where the kernel s^-gamma varies by a bounded factor per panel; 16-point
    Gauss-Legendre is then exact to rounding on every panel.  Always 2n + 1
    panels (repeated edges give empty panels), so jitted code sees one shape.
    """
    uniform = np.linspace(0.0, 2.0, n + 1)
    a = abs(g)
    if a >= 0.01:
        s0, s1 = (1 - a) ** 2, (1 + a) ** 2
        graded = np.clip((np.geomspace(s0, s1, n + 1) - s0) / (2 * a), 0.0, 2.0)
    else:
        graded = uniform
    return np.sort(np.concatenate([uniform, graded]))


def _panel_nodes(edges):
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
    return mid[:, None] + half[:, None] * _GL_X, half[:, None] * _GL_W


def _kernel_v(v, g, gamma):
    """(1 + g^2 - 2 g c)^-gamma at c = e (1 - v), via the exact identity
    1 + g^2 - 2 g c = (1 - |g|)^2 + 2 |g| v (no cancellation at the peak)."""
    a = abs(g)
    return ((1 - a) ** 2 + 2 * a * v) ** (-gamma)


def _peak_sign(g):
    return -1.0 if g < 0 else 1.0


def _ref_mean_cosine(g, gamma):
    """<c> by quadrature; the c-space form for small |g| avoids 1 - <v>."""
    if g == 0:
        return 0.0
    if abs(g) < 0.05:
        c, w = _panel_nodes(np.linspace(-1.0, 1.0, 33))
        dk = np.expm1(-gamma * np.log1p(g * g - 2 * g * c))  # kernel - 1
        return float(np.sum(w * c * dk) / np.sum(w * (1 + dk)))
    v, w = _panel_nodes(_v_edges(g))
    k = _kernel_v(v, g, gamma)
    return _peak_sign(g) * (1 - float(np.sum(w * v * k) / np.sum(w * k)))


def _ref_bins(g, gamma, n_bins=40):
    """Bin edges in v and their probabilities from the kernel alone.

    Fine panels are merged until each bin holds >= 1/n_bins of the mass
    (the far tail of peaked cases goes into one wide bin)."""
    edges = _v_edges(g, n=256)
    v, w = _panel_nodes(edges)
    mass = np.sum(w * _kernel_v(v, g, gamma), axis=1)
    mass = mass / mass.sum()
    out_edges, out_p, acc = [edges[0]], [], 0.0
    for right, m in zip(edges[1:], mass):
        acc += m
        if acc >= 1.0 / n_bins:
            out_edges.append(right)
            out_p.append(acc)
            acc = 0.0
    if acc > 0:  # remainder joins the last bin
        out_edges[-1] = edges[-1]
        out_p[-1] += acc
    return np.asarray(out_edges), np.asarray(out_p)


def _log_sinhc(x):
    x = abs(x)
    return 0.0 if x == 0 else x + math.log(-math.expm1(-2 * x) / (2 * x))


def _log_pdf_magnitude(g, gamma, c):
    """Sum of |terms| of log p = alpha log(1-g^2) - log 2 - log(atanh g / g)
    - log(sinh(alpha l)/(alpha l)) - gamma log s: the rounding error of log p
    (hence the relative error of p) is a few ulps of this."""
    a = abs(g)
    alpha = gamma - 1
    ell = math.log1p(a) - math.log1p(-a)
    atanhc = 1.0 if a == 0 else ell / (2 * a)
    s = (1 - a) ** 2 + 2 * a * (1 - _peak_sign(g) * np.asarray(c, np.float64))
    return (
        abs(alpha * math.log1p(-a * a))
        + math.log(2)
        + math.log(atanhc)
        + _log_sinhc(alpha * ell)
        + gamma * np.abs(np.log(s))
    )


def _sample_amplification(g):
    """Bound on |dc/dtau| for the GHG sampler, c = g - (1-g^2)(atanh g/g)
    expm1(l tau)/l, plus 1: (1 + |g|)^2 atanh|g|/|g| + 1 (2 at g = 0)."""
    a = abs(g)
    atanhc = 1.0 if a == 0 else math.atanh(a) / a
    return 1 + (1 + a) ** 2 * atanhc


