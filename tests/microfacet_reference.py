"""Single-scattering microfacet reference for a rough dielectric face.

Written 2026-12-13 as an independent test reference (numpy + scipy only; no
code taken from any renderer).  Cross-checked against Mitsuba 3.9.1's
``roughdielectric`` in ``test_microfacet_reference.py``.

References
----------
[W07] B. Walter, S. R. Marschner, H. Li, K. E. Torrance, "Microfacet models
      for refraction through rough surfaces", EGSR 2007 (eqs. 13-16, 20-21,
      23-27, 33-34).
[H14] E. Heitz, "Understanding the masking-shadowing function in
      microfacet-based BRDFs", JCGT 3(2), 2014 (Smith Lambda, the
      height-correlated G2, the visible-normal normalisation).

Conventions
-----------
* Local frame: the macroscopic normal is +z and points into the medium the
  light comes from (index ``n_i``); the other medium has index ``n_t``.
* ``wi`` (unit vector) points AWAY from the surface towards where the light
  came from (the light travels along ``-wi``), ``wi_z > 0``.  ``wo`` (unit
  vector) points away from the surface along the exit direction:
  ``wo_z > 0`` is reflection, ``wo_z < 0`` transmission into ``n_t``.
  Generalisation used by the point-wise BSDF functions: ``n_i`` is always the
  index of the medium containing ``wi``; if ``wi_z < 0`` both directions are
  mirrored through the surface plane first (exact for isotropic roughness).
* Collimated-beam geometry (``incident_direction``, ``exit_direction``): the
  plane of incidence is xz and the light travels towards +x,
  ``wi = (-sin ti, 0, cos ti)``.  An exit direction at polar angle theta
  (from +z for reflection, from -z for transmission) and azimuth phi is
  ``wo = (sin t cos p, sin t sin p, +-cos t)``: phi = 0 is the forward
  (specular / refracted) side of the plane of incidence, phi = 180 deg the
  backward side.  The problem is symmetric under phi -> -phi and the binned
  functions fold both sides into [0, 180] deg: a bin [p0, p1] stands for
  [p0, p1] U [-p1, -p0] and its projected solid angle counts both halves.
* alpha: Beckmann alpha = RMS slope (sqrt(2) times the 1-D RMS slope); GGX
  alpha as in [W07] eq. 33.  Same parameter as Mitsuba's ``alpha``.

Formulas
--------
theta_m = polar angle of the microfacet normal m, chi+(x) = 1 if x > 0 else 0.

  Beckmann   D(m) = chi+(m_z) exp(-tan^2 theta_m / alpha^2)
                    / (pi alpha^2 cos^4 theta_m)                        [W07 25]
  GGX        D(m) = chi+(m_z) alpha^2
                    / (pi cos^4 theta_m (alpha^2 + tan^2 theta_m)^2)    [W07 33]

both normalised as  integral D(m) cos theta_m d omega_m = 1  [W07 4].

Smith, with a = 1 / (alpha tan theta_v) for a direction v:
  Beckmann   Lambda(v) = (erf(a) - 1) / 2 + exp(-a^2) / (2 a sqrt(pi))  [H14]
  GGX        Lambda(v) = (-1 + sqrt(1 + 1 / a^2)) / 2                    [H14]
  G1(v, m) = chi+((v.m) / (v.n)) / (1 + Lambda(v))          [W07 27/34, H14]
Walter's rational approximation of the Beckmann G1 [W07 27], which Mitsuba
uses (``beckmann_g1="rational"``):
  G1 = chi+(...) (3.535 a + 2.181 a^2) / (1 + 2.276 a + 2.577 a^2) for a < 1.6,
  G1 = chi+(...) otherwise            (relative error < 0.35 percent).
  separable          G2 = G1(wi, m) G1(wo, m)                           [W07 23]
  height-correlated  G2 = chi+ chi+ / (1 + Lambda(wi) + Lambda(wo))     [H14]
(with ``beckmann_g1="rational"`` the height-correlated form uses
Lambda = 1 / G1_rational - 1).

Fresnel: exact unpolarised dielectric reflectance F(c) = (r_s^2 + r_p^2) / 2
for incidence cosine c on the microfacet from the n_i side; F = 1 in total
internal reflection ((n_i / n_t)^2 (1 - c^2) >= 1).

BSDF (no cosine factor; multiply by |wo_z| to get Mitsuba's ``eval()``):
  reflection    h_r = (wi + wo) / |wi + wo|
                f_r = F(wi.h_r) D(h_r) G2(wi, wo, h_r) / (4 |wi_z| |wo_z|)
                                                                 [W07 13, 20]
  transmission  h_t = -(n_i wi + n_t wo) / |n_i wi + n_t wo|, sign flipped if
                needed so that h_t,z > 0 (the +z = incident side) [W07 16]
                f_t = |wi.h_t| |wo.h_t| n_t^2 (1 - F(wi.h_t)) D(h_t) G2
                      / (|wi_z| |wo_z| (n_i (wi.h_t) + n_t (wo.h_t))^2)  [W07 21]
The chi+ factors inside G2 keep only wi.h_t > 0 > wo.h_t, the configurations
where wo is the refraction of wi by the facet h_t.  The factor
n_t^2 |wo.h_t| / (n_i wi.h_t + n_t wo.h_t)^2 is the Jacobian
d omega_h / d omega_o [W07 17]; hence

  integral f_t |wo_z| d omega_o
      = integral (1 - F) G2 D |wi.h| / |wi_z| d omega_h
      = fraction of the incident POWER that is transmitted,

and the same holds for f_r.  This is Walter's eq. 21 as printed: the physical
BTDF for light going from wi to wo, i.e. "power transport", Mitsuba's
``TransportMode.Importance`` (its ``wi`` is where the light/importance
particle comes from).  Mitsuba's ``TransportMode.Radiance`` evaluates the
BTDF for the REVERSED path (light arriving from wo, leaving along wi, wi
being the direction to the sensor), which by the generalised reciprocity
f_t(a->b) / n_b^2 = f_t(b->a) / n_a^2 (E. Veach, PhD thesis 1997, ch. 5)
equals (n_i / n_t)^2 f_t(wi->wo) = f_t / eta^2 with eta = n_t / n_i.  That
factor (n_i / n_t)^2, on transmission only, is the whole difference;
``transport="radiance"`` applies it.  The power-transport f_t satisfies
f_t(wi->wo) / n_t^2 = f_t(wo->wi) / n_i^2 (reversed call: ``wo`` as the
incident direction in the n_t medium, indices swapped), the radiance-mode one
satisfies the mirror form f(wi->wo) / n_i^2 = f(wo->wi) / n_t^2, f_r is
symmetric.  (For a smooth face the power form gives T = 1 - F and an exit
radiance (n_t / n_i)^2 (1 - F) L_i, the n^2 law of radiance.)

Single-scattering albedo: R_ss = integral f_r |wo_z| d omega_o,
T_ss = integral f_t |wo_z| d omega_o; 1 - R_ss - T_ss >= 0 is the energy the
single-scattering model loses (light blocked by masking-shadowing that a
multiple-scattering model would redistribute).  It is >= 0 because G2 <= G1(wi)
and integral G1(v, m) D(m) max(0, v.m) d omega_m = v_z exactly for Smith's
Lambda [H14]; as alpha -> 0, R_ss -> F(theta_i) and T_ss -> 1 - F.

Quadrature (``binned_scattering``, ``hemispherical_totals``): adaptive
composite tensor Gauss-Legendre (6 x 6 nodes per panel by default) in
(theta, phi) of the exit direction (or of the microfacet normal for
``method="half_vector"``).  Every bin is first cut into pieces whose edges
follow the places where the integrand is not smooth: theta = const lines
(the specular / refracted direction; the line h_t,z = 0 where the GGX f_t
jumps; the a = 1.6 switch of the rational Beckmann G1) and circles
wi.v = const around wi (the total-internal-reflection edge, a square-root
singularity of F; for microfacet normals also wi.m = 0), whose phi(theta)
become curved piece edges.  Each piece is mapped onto the unit square by a
smoothstep 3 s^2 - 2 s^3 along both axes, which removes square-root
behaviour at its edges.  The initial panels are graded: at most 2 alpha k
wide next to the lobe centre (k = 2 for reflection, |1 - n_i / n_t| for
transmission, the smallest angular magnification of a facet tilt into the
exit direction, so that no lobe hides between nodes), wider away from it.
A panel is split in four while its error estimate -- max(|children - panel|,
|children - panel with one more node per axis|), or, for a panel that is 0
at every node, the maximum on a 9 x 9 probe grid reaching its edges times
its area -- does not fit the bin's budget max(rtol |I_bin|, atol x measure).
Checked by doubling the order and tightening rtol by 100 (alpha = 0.05
included): with the defaults (rtol 1e-7, atol 1e-13 sr^-1) bin averages are
good to better than 1e-6 relative (typically 1e-8) in every bin above 1e-6
of the peak and to 1e-13 sr^-1 absolute elsewhere; hemispherical totals to
~1e-8 absolute (the exit-space and microfacet-space integrals agree so).
"""

from __future__ import annotations

import math
import warnings
from typing import Callable, NamedTuple

import numpy as np
from scipy import special

BECKMANN = "beckmann"
GGX = "ggx"

__all__ = [
    "BECKMANN", "GGX", "ndf", "smith_lambda", "smith_g1", "smith_g2",
    "fresnel_dielectric", "reflection_half_vector",
    "transmission_half_vector", "bsdf_reflection", "bsdf_transmission",
    "bsdf", "incident_direction", "exit_direction", "SingleScatteringTotals",
    "hemispherical_totals", "BinnedScattering", "binned_scattering",
    "binned_reflection", "binned_transmission", "projected_solid_angle",
]

_SQRT_PI = math.sqrt(math.pi)


# ----------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------
def _distribution(distribution: str) -> str:
    d = str(distribution).lower()
    if d in ("trowbridge-reitz", "tr"):
        d = GGX
    if d not in (BECKMANN, GGX):
        raise ValueError(f"unknown distribution {distribution!r}")
    return d


def _g1_kind(beckmann_g1: str) -> str:
    if beckmann_g1 not in ("exact", "rational"):
        raise ValueError("beckmann_g1 must be 'exact' or 'rational'")
    return beckmann_g1


def _vec(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if v.shape[-1:] != (3,):
        raise ValueError("direction arrays must have a last axis of length 3")
    return v


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]
            + a[..., 2] * b[..., 2])


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.sqrt(_dot(v, v))
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.where(n > 0, n, 1.0)[..., None]


def _tan2(v: np.ndarray) -> np.ndarray:
    """tan^2 of the polar angle of v (inf for v_z = 0), scale invariant."""
    s2 = v[..., 0] ** 2 + v[..., 1] ** 2
    z2 = v[..., 2] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(z2 > 0, s2 / np.where(z2 > 0, z2, 1.0), np.inf)


def _to_incident_side(wi: np.ndarray, wo: np.ndarray):
    """Mirror both directions through z = 0 where wi_z < 0."""
    s = np.where(wi[..., 2] < 0, -1.0, 1.0)
    flip = np.stack([np.ones_like(s), np.ones_like(s), s], axis=-1)
    return wi * flip, wo * flip


def _check_indices(n_i: float, n_t: float) -> None:
    if not (n_i > 0 and n_t > 0):
        raise ValueError("indices of refraction must be positive")
    if n_i == n_t:
        raise ValueError("n_i == n_t: the transmission lobe is a delta "
                         "function (index-matched face)")


# ----------------------------------------------------------------------------
# distributions, masking-shadowing, Fresnel
# ----------------------------------------------------------------------------
def ndf(m, alpha: float, distribution: str) -> np.ndarray:
    """Normal distribution D(m) [sr^-1] for microfacet normals ``m`` (..., 3).

    ``m`` need not be normalised; D = 0 for m_z <= 0.  Normalised so that
    integral D(m) cos(theta_m) d omega_m = 1.
    """
    d = _distribution(distribution)
    m = _vec(m)
    a2 = float(alpha) ** 2
    s2 = m[..., 0] ** 2 + m[..., 1] ** 2
    z2 = m[..., 2] ** 2
    r2 = s2 + z2
    pos = m[..., 2] > 0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore",
                     under="ignore"):
        r2 = np.where(r2 > 0, r2, 1.0)
        c2 = z2 / r2
        if d == BECKMANN:
            c2s = np.where(pos, c2, 1.0)
            tan2 = np.where(pos, s2 / np.where(pos, z2, 1.0), 0.0)
            val = np.exp(-tan2 / a2) / (math.pi * a2 * c2s * c2s)
        else:
            val = a2 / (math.pi * (a2 * c2 + s2 / r2) ** 2)
    return np.where(pos, val, 0.0)


def _lambda_tan2(tan2: np.ndarray, alpha: float, d: str,
                 beckmann_g1: str = "exact") -> np.ndarray:
    tan2 = np.asarray(tan2, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore",
                     under="ignore"):
        if d == GGX:
            x = alpha * alpha * tan2
            lam = np.where(np.isinf(x), np.inf,
                           x / (2.0 * (1.0 + np.sqrt(1.0 + np.where(
                               np.isinf(x), 0.0, x)))))
            return lam
        # a = 1 / (alpha tan theta)
        a = np.where(tan2 > 0, 1.0 / (alpha * np.sqrt(tan2)), np.inf)
        if beckmann_g1 == "rational":
            g1 = _g1_rational_a(a)
            return np.where(g1 > 0, 1.0 / np.where(g1 > 0, g1, 1.0) - 1.0,
                            np.inf)
        lam = 0.5 * (np.exp(-a * a) / (a * _SQRT_PI) - special.erfc(a))
        lam = np.where(a == 0, np.inf, np.where(np.isinf(a), 0.0, lam))
        return np.maximum(lam, 0.0)


def _g1_rational_a(a: np.ndarray) -> np.ndarray:
    """Walter's rational approximation of the Beckmann G1 (no chi+)."""
    with np.errstate(invalid="ignore", over="ignore"):
        af = np.where(np.isfinite(a), a, 0.0)
        r = (3.535 * af + 2.181 * af * af) \
            / (1.0 + 2.276 * af + 2.577 * af * af)
    return np.where(a >= 1.6, 1.0, r)


def smith_lambda(v, alpha: float, distribution: str) -> np.ndarray:
    """Smith Lambda(v) for directions ``v`` (..., 3); depends on |v_z| only.

    Beckmann exact (erf) form, GGX closed form.  inf for v_z = 0.
    """
    d = _distribution(distribution)
    return _lambda_tan2(_tan2(_vec(v)), float(alpha), d)


def smith_g1(v, m, alpha: float, distribution: str,
             beckmann_g1: str = "exact") -> np.ndarray:
    """Smith masking G1(v, m) = chi+((v.m)/(v.n)) / (1 + Lambda(v)).

    ``beckmann_g1="rational"`` uses Walter's rational approximation (as in
    Mitsuba) instead of the exact erf form; ignored for GGX.
    """
    d = _distribution(distribution)
    kind = _g1_kind(beckmann_g1)
    v = _vec(v)
    m = _vec(m)
    tan2 = _tan2(v)
    if d == BECKMANN and kind == "rational":
        with np.errstate(divide="ignore"):
            a = np.where(tan2 > 0, 1.0 / (alpha * np.sqrt(tan2)), np.inf)
        g = _g1_rational_a(a)
    else:
        lam = _lambda_tan2(tan2, float(alpha), d)
        g = 1.0 / (1.0 + lam)
    chi = _dot(v, m) * v[..., 2] > 0
    return np.where(chi, g, 0.0)


def smith_g2(wi, wo, m, alpha: float, distribution: str,
             g2: str = "separable", beckmann_g1: str = "exact") -> np.ndarray:
    """Shadowing-masking G2(wi, wo, m).

    ``g2="separable"``: G1(wi, m) G1(wo, m) (Walter 2007, used by Mitsuba);
    ``g2="height_correlated"``: chi+ chi+ / (1 + Lambda(wi) + Lambda(wo)).
    """
    d = _distribution(distribution)
    kind = _g1_kind(beckmann_g1)
    wi = _vec(wi)
    wo = _vec(wo)
    m = _vec(m)
    if g2 == "separable":
        return (smith_g1(wi, m, alpha, d, kind)
                * smith_g1(wo, m, alpha, d, kind))
    if g2 != "height_correlated":
        raise ValueError("g2 must be 'separable' or 'height_correlated'")
    li = _lambda_tan2(_tan2(wi), float(alpha), d, kind)
    lo = _lambda_tan2(_tan2(wo), float(alpha), d, kind)
    chi = (_dot(wi, m) * wi[..., 2] > 0) & (_dot(wo, m) * wo[..., 2] > 0)
    with np.errstate(invalid="ignore"):
        return np.where(chi, 1.0 / (1.0 + li + lo), 0.0)


def fresnel_dielectric(cos_theta_i, n_i: float, n_t: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance, light in medium n_i hitting n_t.

    ``cos_theta_i`` is the cosine of the incidence angle (its absolute value
    is used).  Exact (r_s^2 + r_p^2) / 2; 1 in total internal reflection.
    """
    c = np.clip(np.abs(np.asarray(cos_theta_i, dtype=float)), 0.0, 1.0)
    eta = n_i / n_t
    sin2_t = eta * eta * (1.0 - c * c)
    tir = sin2_t >= 1.0
    ct = np.sqrt(np.clip(1.0 - sin2_t, 0.0, 1.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        rs = (n_i * c - n_t * ct) / (n_i * c + n_t * ct)
        rp = (n_t * c - n_i * ct) / (n_t * c + n_i * ct)
        f = 0.5 * (rs * rs + rp * rp)
    return np.where(tir | (c == 0), 1.0, f)


# ----------------------------------------------------------------------------
# half vectors and the BSDF
# ----------------------------------------------------------------------------
def reflection_half_vector(wi, wo) -> np.ndarray:
    """h_r = normalised (wi + wo), flipped to the +z side."""
    h = _normalize(_vec(wi) + _vec(wo))
    return h * np.where(h[..., 2] < 0, -1.0, 1.0)[..., None]


def transmission_half_vector(wi, wo, n_i: float, n_t: float) -> np.ndarray:
    """h_t = -normalised(n_i wi + n_t wo), flipped to the +z side (h_z >= 0).

    (For n_i < n_t and a physical refraction the minus sign already gives
    h_z > 0; for n_i > n_t the flip is what orients it.)
    """
    h = -_normalize(n_i * _vec(wi) + n_t * _vec(wo))
    return h * np.where(h[..., 2] < 0, -1.0, 1.0)[..., None]


def bsdf_reflection(wi, wo, n_i: float, n_t: float, alpha: float,
                    distribution: str, *, g2: str = "separable",
                    beckmann_g1: str = "exact") -> np.ndarray:
    """Rough-dielectric BRDF f_r(wi, wo) [sr^-1], no cosine factor.

    ``n_i``: index of the medium containing wi (the light's side); 0 unless
    wi and wo are on the same side.
    """
    wi, wo = _to_incident_side(_vec(wi), _vec(wo))
    d = _distribution(distribution)
    valid = (wi[..., 2] > 0) & (wo[..., 2] > 0)
    h = reflection_half_vector(wi, wo)
    F = fresnel_dielectric(_dot(wi, h), n_i, n_t)
    D = ndf(h, alpha, d)
    G = smith_g2(wi, wo, h, alpha, d, g2, beckmann_g1)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = F * D * G / (4.0 * np.abs(wi[..., 2]) * np.abs(wo[..., 2]))
    return np.where(valid, f, 0.0)


def bsdf_transmission(wi, wo, n_i: float, n_t: float, alpha: float,
                      distribution: str, *, g2: str = "separable",
                      beckmann_g1: str = "exact",
                      transport: str = "power") -> np.ndarray:
    """Rough-dielectric BTDF f_t(wi -> wo) [sr^-1], no cosine factor.

    ``transport="power"`` (default, = Mitsuba TransportMode.Importance,
    Walter eq. 21): integral f_t |wo_z| d omega_o is the transmitted power
    fraction.  ``transport="radiance"`` multiplies by (n_i / n_t)^2
    (= Mitsuba TransportMode.Radiance, the BTDF of the reversed path).
    ``n_i``: index of the medium containing wi.  0 unless wi and wo are on
    opposite sides.
    """
    _check_indices(n_i, n_t)
    if transport not in ("power", "radiance"):
        raise ValueError("transport must be 'power' or 'radiance'")
    wi, wo = _to_incident_side(_vec(wi), _vec(wo))
    d = _distribution(distribution)
    valid = (wi[..., 2] > 0) & (wo[..., 2] < 0)
    h = transmission_half_vector(wi, wo, n_i, n_t)
    ci = _dot(wi, h)
    co = _dot(wo, h)
    F = fresnel_dielectric(ci, n_i, n_t)
    D = ndf(h, alpha, d)
    G = smith_g2(wi, wo, h, alpha, d, g2, beckmann_g1)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (np.abs(ci) * np.abs(co) * n_t * n_t * (1.0 - F) * D * G
             / (np.abs(wi[..., 2]) * np.abs(wo[..., 2])
                * (n_i * ci + n_t * co) ** 2))
    f = np.where(valid & (G > 0), f, 0.0)
    if transport == "radiance":
        f = f * (n_i / n_t) ** 2
    return f


def bsdf(wi, wo, n_i: float, n_t: float, alpha: float, distribution: str,
         *, g2: str = "separable", beckmann_g1: str = "exact",
         transport: str = "power") -> np.ndarray:
    """f_r where wi, wo are on the same side of the face, f_t otherwise."""
    wi = _vec(wi)
    wo = _vec(wo)
    kw = dict(g2=g2, beckmann_g1=beckmann_g1)
    fr = bsdf_reflection(wi, wo, n_i, n_t, alpha, distribution, **kw)
    ft = bsdf_transmission(wi, wo, n_i, n_t, alpha, distribution,
                           transport=transport, **kw)
    return np.where(wi[..., 2] * wo[..., 2] > 0, fr, ft)


# ----------------------------------------------------------------------------
# collimated-beam geometry
# ----------------------------------------------------------------------------
def incident_direction(theta_i_deg) -> np.ndarray:
    """wi = (-sin ti, 0, cos ti): the beam travels towards +x and -z."""
    t = np.radians(np.asarray(theta_i_deg, dtype=float))
    return np.stack([-np.sin(t), np.zeros_like(t), np.cos(t)], axis=-1)


def exit_direction(theta_deg, phi_deg,
                   transmitted: bool = False) -> np.ndarray:
    """wo = (sin t cos p, sin t sin p, +cos t) (reflection) or -cos t
    (transmission, theta measured from -z); phi = 0 is the forward side."""
    t = np.radians(np.asarray(theta_deg, dtype=float))
    p = np.radians(np.asarray(phi_deg, dtype=float))
    t, p = np.broadcast_arrays(t, p)
    z = -np.cos(t) if transmitted else np.cos(t)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), z], axis=-1)


def projected_solid_angle(theta_edges_deg, phi_edges_deg) -> np.ndarray:
    """Projected solid angle [sr] of each (theta, phi) bin, both phi and -phi
    counted: (sin^2 t1 - sin^2 t0) (p1 - p0); sums to pi over a hemisphere."""
    te = np.radians(np.asarray(theta_edges_deg, dtype=float))
    pe = np.radians(np.asarray(phi_edges_deg, dtype=float))
    return np.diff(np.sin(te) ** 2)[:, None] * np.diff(pe)[None, :]


# ----------------------------------------------------------------------------
# quadrature: adaptive tensor Gauss-Legendre on mapped pieces
# ----------------------------------------------------------------------------
def _gl01(order: int):
    x, w = np.polynomial.legendre.leggauss(order)
    return 0.5 * (x + 1.0), 0.5 * w


def _smooth(x):
    return x * x * (3.0 - 2.0 * x)


def _dsmooth(x):
    return 6.0 * x * (1.0 - x)


def _rect_quad(func, s0, s1, t0, t1, pid, order, chunk_points=1 << 18):
    """Tensor Gauss-Legendre over rectangles; func(S, T, pid) with arrays of
    shape (P, order, order) and pid of shape (P, 1, 1)."""
    x, w = _gl01(order)
    W = w[:, None] * w[None, :]
    out = np.empty(s0.shape[0])
    step = max(1, chunk_points // (order * order))
    for a in range(0, s0.shape[0], step):
        sl = slice(a, a + step)
        ds = (s1[sl] - s0[sl])[:, None, None]
        dt = (t1[sl] - t0[sl])[:, None, None]
        S = s0[sl][:, None, None] + ds * x[None, :, None]
        T = t0[sl][:, None, None] + dt * x[None, None, :]
        S, T = np.broadcast_arrays(S, T)
        vals = func(S, T, pid[sl][:, None, None])
        out[sl] = np.einsum("pij,ij->p", vals, W) * (ds * dt)[:, 0, 0]
    return out


def _probe_max(func, s0, s1, t0, t1, pid, n=9, chunk_points=1 << 18):
    """max |func| on an n x n grid reaching (almost) to the panel edges."""
    x = np.linspace(1e-3, 1.0 - 1e-3, n)
    out = np.zeros(s0.shape[0])
    step = max(1, chunk_points // (n * n))
    for a in range(0, s0.shape[0], step):
        sl = slice(a, a + step)
        S = s0[sl][:, None, None] + (s1[sl] - s0[sl])[:, None, None] \
            * x[None, :, None]
        T = t0[sl][:, None, None] + (t1[sl] - t0[sl])[:, None, None] \
            * x[None, None, :]
        S, T = np.broadcast_arrays(S, T)
        out[sl] = np.max(np.abs(func(S, T, pid[sl][:, None, None])),
                         axis=(1, 2))
    return out


def _adaptive_quad(func: Callable, panels: np.ndarray, pid: np.ndarray,
                   piece_owner: np.ndarray, n_owner: int,
                   owner_measure: np.ndarray, *, order: int, rtol: float,
                   atol: float, max_levels: int):
    """Integrate func over rectangles panels[k] = (s0, s1, t0, t1) of piece
    pid[k], summed per owner (bin).  Returns (integral, error, converged).

    Each level the sum over the four children of every active panel (fine)
    is compared with the panel's own value and with the panel integrated
    with one more node per axis: e = max(|fine - coarse|, |fine - alt|).
    Per owner the error budget is max(rtol |integral|, atol measure) minus
    the errors already accepted: if the active errors fit into it all are
    accepted, otherwise the panels with the smallest errors are accepted up
    to half of the remaining budget and the others are split.  For a panel
    that is zero at all these nodes, e = (max |func| on a 9 x 9 probe grid
    reaching to its edges) x (area), which catches slivers of support that
    the nodes miss.  The accepted value is the children's sum.
    """
    panels = np.asarray(panels, dtype=float)
    pid = np.asarray(pid)
    coarse = _rect_quad(func, *panels.T, pid, order)
    total = np.zeros(n_owner)
    err = np.zeros(n_owner)
    converged = True
    for level in range(max_levels + 1):
        if panels.shape[0] == 0:
            break
        owner = piece_owner[pid]
        s0, s1, t0, t1 = panels.T
        sm = 0.5 * (s0 + s1)
        tm = 0.5 * (t0 + t1)
        kids = np.stack([
            np.stack([s0, sm, t0, tm], -1), np.stack([sm, s1, t0, tm], -1),
            np.stack([s0, sm, tm, t1], -1), np.stack([sm, s1, tm, t1], -1),
        ], axis=1)  # (P, 4, 4)
        kpid = np.repeat(pid, 4)
        kv = _rect_quad(func, *kids.reshape(-1, 4).T, kpid,
                        order).reshape(-1, 4)
        fine = kv.sum(axis=1)
        # second, independent check: the parent with one more node per axis
        # (a kink or jump can make parent and children agree by accident)
        alt = _rect_quad(func, s0, s1, t0, t1, pid, order + 1)
        e = np.maximum(np.abs(fine - coarse), np.abs(fine - alt))
        # a panel that is zero at all nodes may still hold a sliver of the
        # integrand's support (near a corner or an edge): probe it and bound
        # the sliver by (max on the probe grid) x (panel area)
        zero = np.flatnonzero((coarse == 0) & (fine == 0) & (alt == 0))
        if zero.size:
            e[zero] = _probe_max(func, s0[zero], s1[zero], t0[zero], t1[zero],
                                 pid[zero]) * (s1 - s0)[zero] * (t1 - t0)[zero]
        estimate = total + np.bincount(owner, weights=fine, minlength=n_owner)
        target = np.maximum(rtol * np.abs(estimate), atol * owner_measure)
        budget = target - err
        esum = np.bincount(owner, weights=e, minlength=n_owner)
        ok = (esum <= budget)[owner]
        idx = np.flatnonzero(~ok)
        if idx.size:
            srt = idx[np.lexsort((e[idx], owner[idx]))]
            cut = np.flatnonzero(np.diff(owner[srt])) + 1
            for grp in np.split(srt, cut):
                acc = np.cumsum(e[grp]) <= 0.5 * budget[owner[grp[0]]]
                ok[grp[acc]] = True
        if level == max_levels:
            converged = bool(np.all(ok))
            ok[:] = True
        total += np.bincount(owner[ok], weights=fine[ok], minlength=n_owner)
        err += np.bincount(owner[ok], weights=e[ok], minlength=n_owner)
        bad = ~ok
        panels = kids[bad].reshape(-1, 4)
        coarse = kv[bad].reshape(-1)
        pid = np.repeat(pid[bad], 4)
    return total, err, converged


def _circle_phi(theta, kappa, sin_ti, cos_ti):
    """Azimuth phi* in [0, pi] where the direction (theta, phi*) lies on the
    circle {v: wi.v = kappa} around wi = (-sin ti, 0, cos ti)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (cos_ti * np.cos(theta) - kappa) / (sin_ti * np.sin(theta))
    return np.arccos(np.clip(np.nan_to_num(x, nan=1.0), -1.0, 1.0))


class _Pieces(NamedTuple):
    u0: np.ndarray      # outer (theta) interval
    u1: np.ndarray
    lo_kind: np.ndarray  # 0: constant phi = lo_val; 1: circle kappa = lo_val
    lo_val: np.ndarray
    hi_kind: np.ndarray
    hi_val: np.ndarray
    owner: np.ndarray
    ns: np.ndarray       # initial panels along s and t
    nt: np.ndarray


def _build_pieces(te, pe, theta_i, circles, theta_breaks, phi_breaks,
                  width_fn):
    """Cut the bins te x pe (radians) into pieces whose edges follow the
    theta breakpoints, the phi breakpoints and the circles wi.v = kappa
    (where the integrand has jumps, kinks or square-root singularities, or
    to grade the panels around a narrow lobe), so that after the smoothstep
    maps every piece's integrand is smooth.  width_fn(a, b, p_lo, p_hi)
    gives the initial panel width [rad] of a piece."""
    st, ct = math.sin(theta_i), math.cos(theta_i)
    circles = [k for k in circles if -1.0 < k < 1.0]
    theta_breaks = list(theta_breaks)
    if st < 1e-12:  # circles around the pole are theta = const lines
        theta_breaks += [math.acos(k) for k in circles]
        circles = []
    rows = []
    npp = pe.size - 1
    for k in range(npp):
        p0, p1 = float(pe[k]), float(pe[k + 1])
        pbr = sorted(p for p in phi_breaks if p0 + 1e-12 < p < p1 - 1e-12)
        col = []
        for kap in circles:   # where a circle crosses a phi = const edge
            for pb in {p0, p1, 0.0, math.pi, *pbr}:
                A, B = ct, st * math.cos(pb)
                R, dl = math.hypot(A, B), math.atan2(B, A)
                if abs(kap) <= R:
                    ac = math.acos(kap / R)
                    for t in (-dl + ac, -dl - ac, -dl + ac + 2 * math.pi,
                              -dl - ac + 2 * math.pi):
                        if 0.0 <= t <= math.pi / 2:
                            col.append(t)
        for j in range(te.size - 1):
            a0, b0 = float(te[j]), float(te[j + 1])
            br = [a0] + sorted(t for t in theta_breaks + col
                               if a0 + 1e-12 < t < b0 - 1e-12) + [b0]
            br = [br[0]] + [t for i, t in enumerate(br[1:], 1)
                            if t - br[i - 1] > 1e-12]
            br[-1] = b0
            for a, b in zip(br[:-1], br[1:]):
                mid = 0.5 * (a + b)
                bounds = [(p0, 0, p0), (p1, 0, p1)] + \
                    [(p, 0, p) for p in pbr]
                for kap in circles:
                    ph = float(_circle_phi(mid, kap, st, ct))
                    if p0 + 1e-12 < ph < p1 - 1e-12:
                        bounds.append((ph, 1, kap))
                bounds.sort()
                th = np.array([a, mid, b])
                for (lm, lk, lv), (hm, hk, hv) in zip(bounds[:-1],
                                                      bounds[1:]):
                    lo = lv if lk == 0 else _circle_phi(th, lv, st, ct)
                    hi = hv if hk == 0 else _circle_phi(th, hv, st, ct)
                    dphi = float(np.max(np.asarray(hi) - np.asarray(lo)))
                    w = width_fn(a, b, lm, hm)
                    ns = max(1, int(math.ceil(1.5 * (b - a) / w)))
                    nt = max(1, int(math.ceil(1.5 * dphi * math.sin(b) / w)))
                    rows.append((a, b, lk, lv, hk, hv, j * npp + k, ns, nt))
    r = np.array(rows, dtype=float)
    return _Pieces(r[:, 0], r[:, 1], r[:, 2].astype(int), r[:, 3],
                   r[:, 4].astype(int), r[:, 5], r[:, 6].astype(int),
                   r[:, 7].astype(int), r[:, 8].astype(int))


def _integrate_bins(g, te, pe, theta_i, circles, theta_breaks, phi_breaks,
                    width_fn, owner_measure, *, order, rtol, atol,
                    max_levels):
    """Integrate g(theta, phi) dtheta dphi over each bin te x pe (radians).
    Returns (integral per bin (flat), error per bin)."""
    P = _build_pieces(te, pe, theta_i, circles, theta_breaks, phi_breaks,
                      width_fn)
    st, ct = math.sin(theta_i), math.cos(theta_i)
    panels, pids = [], []
    for i in range(P.u0.size):
        se = np.linspace(0.0, 1.0, P.ns[i] + 1)
        tt = np.linspace(0.0, 1.0, P.nt[i] + 1)
        S0, T0 = np.meshgrid(se[:-1], tt[:-1], indexing="ij")
        S1, T1 = np.meshgrid(se[1:], tt[1:], indexing="ij")
        panels.append(np.stack([S0.ravel(), S1.ravel(), T0.ravel(),
                                T1.ravel()], -1))
        pids.append(np.full(S0.size, i))
    panels = np.concatenate(panels)
    pids = np.concatenate(pids)

    def bound(u, kind, val):
        return np.where(kind == 0, val, _circle_phi(u, val, st, ct))

    def func(S, T, pid):
        u0, u1 = P.u0[pid], P.u1[pid]
        u = u0 + (u1 - u0) * _smooth(S)
        ju = (u1 - u0) * _dsmooth(S)
        lo = bound(u, P.lo_kind[pid], P.lo_val[pid])
        hi = bound(u, P.hi_kind[pid], P.hi_val[pid])
        v = lo + (hi - lo) * _smooth(T)
        jv = (hi - lo) * _dsmooth(T)
        return g(u, v) * ju * jv

    n_owner = (te.size - 1) * (pe.size - 1)
    tot, err, conv = _adaptive_quad(func, panels, pids, P.owner, n_owner,
                                    owner_measure, order=order, rtol=rtol,
                                    atol=atol, max_levels=max_levels)
    if not conv:
        warnings.warn("microfacet_reference: quadrature did not reach the "
                      "requested tolerance (max_levels)", RuntimeWarning,
                      stacklevel=3)
    return tot, err


def _lobe_width(alpha: float, n_i: float, n_t: float, transmitted: bool):
    """Smallest angular magnification of a facet tilt into the exit
    direction (2 for reflection, |1 - n_i/n_t| for refraction) times alpha."""
    k = abs(1.0 - n_i / n_t) if transmitted else 2.0
    return max(alpha * k, 1e-6)


def _critical_cos(n_i: float, n_t: float):
    """cos of the critical angle on the n_i side, or None (n_i < n_t)."""
    if n_i <= n_t:
        return None
    return math.sqrt(1.0 - (n_t / n_i) ** 2)


# ----------------------------------------------------------------------------
# binned exit distributions
# ----------------------------------------------------------------------------
class BinnedScattering(NamedTuple):
    """Result of :func:`binned_scattering`, arrays of shape (n_theta, n_phi).

    reflected, transmitted: bin-averaged single-scattering BRDF / BTDF
        [sr^-1] = (power fraction leaving through the bin, both phi and -phi)
        / (bin projected solid angle), i.e. the projected-solid-angle average
        of f over the bin (what a goniometer with that aperture reports).
    reflected_fraction, transmitted_fraction: power fraction of the incident
        beam leaving through the bin (sums to R_ss, T_ss over a hemisphere).
    projected_solid_angle: [sr], both phi and -phi counted.
    reflected_error, transmitted_error: quadrature error estimates of the
        bin averages (conservative: sum of |coarse - fine| of the accepted
        panels, while the finer value is the one kept).
    """
    reflected: np.ndarray
    transmitted: np.ndarray
    reflected_fraction: np.ndarray
    transmitted_fraction: np.ndarray
    projected_solid_angle: np.ndarray
    reflected_error: np.ndarray
    transmitted_error: np.ndarray


def _binned_one(theta_i_deg, n_i, n_t, alpha, distribution, theta_edges_deg,
                phi_edges_deg, transmitted, g2, beckmann_g1, order, rtol,
                atol, max_levels, panel_width):
    te = np.radians(np.asarray(theta_edges_deg, dtype=float))
    pe = np.radians(np.asarray(phi_edges_deg, dtype=float))
    if te.ndim != 1 or pe.ndim != 1 or te.size < 2 or pe.size < 2:
        raise ValueError("edges must be 1-D with at least two entries")
    if np.any(np.diff(te) <= 0) or np.any(np.diff(pe) <= 0):
        raise ValueError("edges must be strictly increasing")
    if te[0] < 0 or te[-1] > math.pi / 2 + 1e-12:
        raise ValueError("theta edges must lie in [0, 90] deg")
    if pe[0] < 0 or pe[-1] > math.pi + 1e-12:
        raise ValueError("phi edges must lie in [0, 180] deg")
    te = np.clip(te, 0.0, math.pi / 2)
    pe = np.clip(pe, 0.0, math.pi)
    theta_i = math.radians(float(theta_i_deg))
    if not 0.0 <= theta_i < math.pi / 2:
        raise ValueError("theta_i must lie in [0, 90) deg")
    wi = incident_direction(theta_i_deg)
    d = _distribution(distribution)
    a = float(alpha)
    if panel_width is None:
        panel_width = 2.0 * _lobe_width(a, n_i, n_t, transmitted)
    w0 = min(float(panel_width), math.radians(10.0))
    circles, breaks = [], []
    cc = _critical_cos(n_i, n_t)
    if transmitted:
        s_t = n_i / n_t * math.sin(theta_i)
        theta_c = math.asin(s_t) if s_t < 1.0 else math.pi / 2
        z_h0 = n_i / n_t * math.cos(theta_i)       # h_t,z = 0 line (GGX jump)
        if z_h0 < 1.0:
            breaks.append(math.acos(z_h0))
    else:
        theta_c = theta_i                          # specular direction
        if cc is not None:
            circles.append(2.0 * cc * cc - 1.0)    # TIR edge, wi.wo = cos 2b_c
    # panels graded away from the lobe centre (theta_c, phi = 0)
    breaks.append(theta_c)
    step = w0
    while step < math.pi / 2:
        breaks += [theta_c - step, theta_c + step]
        step *= 2.0
    breaks = [t for t in breaks if 0.0 < t < math.pi / 2]
    sc = max(math.sin(theta_c), w0)
    phi_breaks, step = [], w0 / sc
    while step < math.pi:
        phi_breaks.append(step)
        step *= 2.0

    def width(lo, hi, p_lo, p_hi):
        dth = max(0.0, lo - theta_c, theta_c - hi)
        dist = math.hypot(dth, p_lo * math.sin(hi))
        return min(max(w0, 0.5 * dist), math.radians(10.0))

    half_psa = 0.5 * projected_solid_angle(theta_edges_deg,
                                           phi_edges_deg).ravel()

    def g(t, p):
        s, c = np.sin(t), np.cos(t)
        wo = np.stack([s * np.cos(p), s * np.sin(p), -c if transmitted else c],
                      -1)
        if transmitted:
            f = bsdf_transmission(wi, wo, n_i, n_t, a, d, g2=g2,
                                  beckmann_g1=beckmann_g1)
        else:
            f = bsdf_reflection(wi, wo, n_i, n_t, a, d, g2=g2,
                                beckmann_g1=beckmann_g1)
        return f * c * s

    tot, err = _integrate_bins(g, te, pe, theta_i, circles, breaks,
                               phi_breaks, width, half_psa, order=order,
                               rtol=rtol, atol=atol, max_levels=max_levels)
    shape = (te.size - 1, pe.size - 1)
    return ((tot / half_psa).reshape(shape), (2.0 * tot).reshape(shape),
            (err / half_psa).reshape(shape))


_BINNED_DEFAULTS = dict(g2="separable", beckmann_g1="exact", order=6,
                        rtol=1e-7, atol=1e-13, max_levels=16,
                        panel_width=None)


def _binned_kw(kw):
    unknown = set(kw) - set(_BINNED_DEFAULTS)
    if unknown:
        raise TypeError(f"unexpected keyword(s) {sorted(unknown)}")
    out = dict(_BINNED_DEFAULTS)
    out.update(kw)
    return out


def binned_scattering(theta_i_deg: float, n_i: float, n_t: float,
                      alpha: float, distribution: str, theta_edges_deg,
                      phi_edges_deg, **kw) -> BinnedScattering:
    """Single-scattering reflected and transmitted power per unit projected
    solid angle, averaged over exit bins, for a collimated beam incident at
    ``theta_i_deg`` from the n_i side (``alpha``: roughness,
    ``distribution``: "beckmann" or "ggx").

    ``theta_edges_deg``: polar-angle edges in [0, 90] (from +z for
    reflection, from -z for transmission); ``phi_edges_deg``: azimuth edges
    in [0, 180], phi = 0 forward, each bin also counting its mirror image
    [-p1, -p0].  Returns a :class:`BinnedScattering`.

    Keywords: ``g2`` ("separable" | "height_correlated"), ``beckmann_g1``
    ("exact" | "rational"), ``order`` (Gauss-Legendre points per panel and
    axis, 6), ``rtol`` (per-bin relative tolerance, 1e-7), ``atol``
    (absolute tolerance on bin averages [sr^-1], 1e-13), ``max_levels``
    (panel halvings, 16), ``panel_width`` (initial maximal panel width
    [rad], default 2 alpha k, see the module docstring).
    """
    _check_indices(n_i, n_t)
    kw = _binned_kw(kw)
    r, rf, re = _binned_one(theta_i_deg, n_i, n_t, alpha, distribution,
                            theta_edges_deg, phi_edges_deg, False, **kw)
    t, tf, tr = _binned_one(theta_i_deg, n_i, n_t, alpha, distribution,
                            theta_edges_deg, phi_edges_deg, True, **kw)
    return BinnedScattering(r, t, rf, tf,
                            projected_solid_angle(theta_edges_deg,
                                                  phi_edges_deg), re, tr)


def binned_reflection(theta_i_deg, n_i, n_t, alpha, distribution,
                      theta_edges_deg, phi_edges_deg, **kw) -> np.ndarray:
    """Bin-averaged f_r [sr^-1] only (see :func:`binned_scattering`)."""
    _check_indices(n_i, n_t)
    return _binned_one(theta_i_deg, n_i, n_t, alpha, distribution,
                       theta_edges_deg, phi_edges_deg, False,
                       **_binned_kw(kw))[0]


def binned_transmission(theta_i_deg, n_i, n_t, alpha, distribution,
                        theta_edges_deg, phi_edges_deg, **kw) -> np.ndarray:
    """Bin-averaged power-transport f_t [sr^-1] only."""
    _check_indices(n_i, n_t)
    return _binned_one(theta_i_deg, n_i, n_t, alpha, distribution,
                       theta_edges_deg, phi_edges_deg, True,
                       **_binned_kw(kw))[0]


# ----------------------------------------------------------------------------
# hemispherical totals
# ----------------------------------------------------------------------------
class SingleScatteringTotals(NamedTuple):
    """R_ss, T_ss and the single-scattering energy loss 1 - R_ss - T_ss,
    with quadrature error estimates."""
    reflectance: float
    transmittance: float
    loss: float
    reflectance_error: float
    transmittance_error: float


def _refract(wi, h, n_i, n_t):
    """Refraction of wi by the facet h (wi.h > 0): the exit direction on the
    n_t side (pointing away from the surface) and a TIR flag."""
    c = _dot(wi, h)
    eta = n_i / n_t
    k = 1.0 - eta * eta * (1.0 - c * c)
    tir = k <= 0
    ct = np.sqrt(np.maximum(k, 0.0))
    wo = -eta * wi + (eta * c - ct)[..., None] * h
    return wo, tir


def hemispherical_totals(theta_i_deg: float, n_i: float, n_t: float,
                         alpha: float, distribution: str, *,
                         g2: str = "separable", beckmann_g1: str = "exact",
                         method: str = "exit", order: int = 6,
                         rtol: float | None = None,
                         atol: float | None = None,
                         max_levels: int = 16) -> SingleScatteringTotals:
    """Single-scattering albedo split for a collimated beam at
    ``theta_i_deg`` from the n_i side: R_ss, T_ss, 1 - R_ss - T_ss.

    ``method="exit"`` (default): integral of f |wo_z| over exit
    directions (one hemisphere-sized bin of :func:`binned_scattering`),
    rtol default 1e-8; ``method="half_vector"``: integral over microfacet
    normals m of {F, 1 - F}(wi.m) G2(wi, wo, m) D(m) (wi.m) / wi_z, wo being
    the reflection / refraction of wi by m (no exit-space Jacobian
    involved; an independent check, and cheaper for alpha < 0.01), rtol
    default 1e-7.  ``atol`` is an absolute floor on the tolerance of each
    of R_ss and T_ss (default 1e-11 for "exit", 1e-9 for "half_vector").
    The two methods agree to ~1e-8 absolute.
    """
    _check_indices(n_i, n_t)
    d = _distribution(distribution)
    a = float(alpha)
    if rtol is None:
        rtol = 1e-8 if method == "exit" else 1e-7
    if atol is None:
        atol = 1e-11 if method == "exit" else 1e-9
    if method == "exit":
        res = binned_scattering(theta_i_deg, n_i, n_t, a, d, [0.0, 90.0],
                                [0.0, 180.0], g2=g2, beckmann_g1=beckmann_g1,
                                order=order, rtol=rtol, atol=atol,
                                max_levels=max_levels)
        R = float(res.reflected_fraction[0, 0])
        T = float(res.transmitted_fraction[0, 0])
        return SingleScatteringTotals(
            R, T, 1.0 - R - T, float(res.reflected_error[0, 0] * math.pi),
            float(res.transmitted_error[0, 0] * math.pi))
    if method != "half_vector":
        raise ValueError("method must be 'half_vector' or 'exit'")
    theta_i = math.radians(float(theta_i_deg))
    if not 0.0 <= theta_i < math.pi / 2:
        raise ValueError("theta_i must lie in [0, 90) deg")
    wi = incident_direction(theta_i_deg)
    # graded theta_m breakpoints around the peak of D at m = z
    breaks, t = [], a / 4.0
    while t < math.pi / 2:
        breaks.append(t)
        t *= 2.0
    circles = [0.0]                        # wi.m = 0: facets seen edge-on
    cc = _critical_cos(n_i, n_t)
    if cc is not None:
        circles.append(cc)                 # wi.m = cos(critical): TIR edge
    te = np.array([0.0, math.pi / 2])
    pe = np.array([0.0, math.pi])

    def width(lo, hi, p_lo, p_hi):
        return max(a / 2.0, lo / 2.0)

    def make(which):
        def g(t, p):
            s = np.sin(t)
            m = np.stack([s * np.cos(p), s * np.sin(p), np.cos(t)], -1)
            c = _dot(wi, m)
            F = fresnel_dielectric(c, n_i, n_t)
            if which == "R":
                wo = 2.0 * c[..., None] * m - wi
                w = F
            else:
                wo, tir = _refract(wi, m, n_i, n_t)
                w = np.where(tir, 0.0, 1.0 - F)
            G = smith_g2(wi, wo, m, a, d, g2, beckmann_g1)
            val = w * G * ndf(m, a, d) * c / wi[2] * s
            # factor 2: phi_m in [0, pi] stands for [-pi, pi]
            return np.where(c > 0, 2.0 * val, 0.0)
        return g

    out = []
    for which in ("R", "T"):
        tot, err = _integrate_bins(make(which), te, pe, theta_i, circles,
                                   breaks, [], width, np.ones(1), order=order,
                                   rtol=rtol, atol=atol,
                                   max_levels=max_levels)
        out.append((float(tot[0]), float(err[0])))
    (R, eR), (T, eT) = out
    return SingleScatteringTotals(R, T, 1.0 - R - T, eR, eT)
