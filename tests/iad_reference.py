"""Adding-doubling reference values for a Fresnel slab at oblique incidence.

Recorded 2026-12-13.  Tool: iadpython 0.5.3 (pure-Python adding-doubling,
S. Prahl), used through its building blocks because ``Sample.rt()`` and
``Sample.rt_matrices()`` only handle normal incidence (for ``nu_0 != 1`` the
unfinished stub calls ``zero_layer(self.quad_pts)`` and raises AttributeError).

Problem: slab of optical thickness b, index n, in air on both sides (smooth
unpolarised Fresnel faces), albedo a, Henyey-Greenstein g, collimated beam of
unit power from air at polar angle theta.  R and T are totals (specular and
unscattered light included).

How the scattered part is obtained (``_ad_total``)
--------------------------------------------------
1. ``s = iadpython.Sample(a, b, g, n=n, quad_pts=N)``; ``s.nu_0 = cos(theta)``
   (the EXTERNAL cosine); ``s.update_quadrature()``.  For nu_0 < 1 this builds
   Radau sub-intervals [0, nu_t], [nu_t, 1] (n = 1) or Gauss [0, nu_c] +
   Radau [nu_c, nu_t] + Radau [nu_t, 1] (n != 1), where
   nu_t = cos_snell(1, nu_0, n) is the cosine of the REFRACTED direction, so
   nu_t is a node j.  For theta = 0 it is Radau [0,1] (n = 1) or Gauss
   [0, nu_c] + Radau [nu_c, 1]; node j is then the last node, nu = 1.
2. Slab matrices ``iadpython.simple_layer_matrices(s)`` (delta-M, doubling);
   for n != 1 the Fresnel faces are added with ``iadpython.boundary_layer(s)``
   and ``iadpython.add_same_slides(...)``, i.e. exactly what
   ``rt_matrices()`` does at normal incidence.
3. Matrix entries X[i, j] (exit node i, incident node j) are in iadpython's
   "star" normalisation (identity = diag(1 / (2 nu w))), so the power leaving
   per unit power incident in node j is sum_i 2 nu_i w_i X[i, j] over the nodes
   that can escape (nu_i > nu_c), with weights ``s.twonuw``.  At theta = 0
   this is bit-for-bit what ``Sample.rt()`` returns (UR1, UT1).

Unscattered light is treated exactly: the run is repeated with a = 0 and the
delta-M thickness b' = (1 - a g^N) b, which is precisely the unscattered
(zeroth order in albedo) part of the first run; it is replaced by the exact
slab formulas (``unscattered_rt``) at b'.  This removes the O(d^3) error of
the diamond/IGI starting layer in the direct beam (up to 5e-5 in T at 89 deg
for n = 1), which otherwise swamps small diffuse signals.  ``R_specular`` and
``T_direct`` are the exact unscattered values at the true b.

Quadrature: iadpython's Radau rule loses accuracy above 24 points per
interval (moment errors 1e-12 up to 16, 9e-9 at 24, 5e-5 at 32, 0.09 at 40);
``iad_rt`` refuses larger sub-interval orders.  ``iad_rt_converged`` uses m =
12 and m = 24 points per sub-interval (N = m times 1, 2 or 3 sub-intervals),
returns the m = 24 value and |X(24) - X(12)| as the error estimate.  The
convergence is algebraic; checked with an accurate (Gauss-Jacobi) Radau rule
patched in at m = 48, |X(48) - X(24)| was 3-10 times smaller than the
estimate on the n = 1.495 grid cases tried, so the estimate is conservative.
(At m = 96 the smallest node is so small that iadpython starts from the
first-order IGI layer (d < 1e-4) and results drift at the 1e-5 level, so
going far higher is no cure either.)

Verified (see test_iad_reference.py): theta = 0 equals Sample.rt() to 1e-12
(n = 1 and 1.495); van de Hulst / MCML case (n = 1, a = 0.9, b = 2, g = 0.75)
R = 0.097395, T = 0.660958 vs 0.09739, 0.66096; isotropic single scattering
at oblique incidence, n = 1 (closed form, relative 1e-4); R + T = 1 at a = 1;
a = 0 matrices reproduce the analytic unscattered R, T; theta -> 0
continuity (difference ~ theta^2); integrating R(theta), T(theta) over a
diffuse (Lambertian) incidence reproduces iadpython's own URU, UTU.
"""

import numpy as np
import iadpython as iad

IADPYTHON_VERSION = iad.__version__


def _memoized(hg_legendre):
    """iadpython's HG redistribution matrices (pure Python loops, 80 percent of
    a call's time) depend only on g, the quadrature size and nodes; the test
    cases share them (three albedos per g, the albedo-0 runs one for all), so
    each is computed once.  The values are the function's own, bitwise."""
    memo = {}

    def cached(sample):
        if sample.nu is None:
            sample.update_quadrature()
        key = (float(sample.g), int(sample.quad_pts), np.asarray(sample.nu, float).tobytes())
        if key not in memo:
            memo[key] = hg_legendre(sample)
        return tuple(h.copy() for h in memo[key])

    return cached


# iadpython's start layer calls it as `iadpython.hg_legendre`
iad.hg_legendre = _memoized(iad.hg_legendre)
MAX_POINTS_PER_INTERVAL = 24   # iadpython's Radau rule degrades beyond this
CONVERGENCE_ORDERS = (12, 24)  # points per quadrature sub-interval
SMALL_ANGLE = 1e-3             # degrees; below this, use normal incidence


def fresnel(nu_i, n):
    """Unpolarised Fresnel reflectance, air -> index n, external cosine nu_i."""
    nu_t = np.sqrt(1 - (1 - nu_i**2) / n**2)
    rs = (nu_i - n * nu_t) / (nu_i + n * nu_t)
    rp = (n * nu_i - nu_t) / (n * nu_i + nu_t)
    return 0.5 * (rs**2 + rp**2)


def unscattered_rt(optical_thickness, n, incidence_deg):
    """Exact (R_specular, T_direct): unscattered light leaving front / back."""
    nu0 = np.cos(np.radians(incidence_deg))
    nu_t = np.sqrt(1 - (1 - nu0**2) / n**2)
    r = fresnel(nu0, n)
    e = np.exp(-optical_thickness / nu_t)
    denom = 1 - r**2 * e**2
    return r + (1 - r)**2 * r * e**2 / denom, (1 - r)**2 * e / denom


def n_subintervals(n, incidence_deg):
    """Number of quadrature sub-intervals iadpython uses for this case."""
    normal = incidence_deg < SMALL_ANGLE
    return (1 if n == 1 else 2) if normal else (2 if n == 1 else 3)


def _ad_total(albedo, optical_thickness, g, n, incidence_deg, quad_pts):
    """Raw iadpython totals (R, T) for the collimated node, and b_delta_M."""
    m = quad_pts // n_subintervals(n, incidence_deg)
    if m * n_subintervals(n, incidence_deg) != quad_pts:
        raise ValueError("quad_pts must be a multiple of %d here"
                         % n_subintervals(n, incidence_deg))
    if m > MAX_POINTS_PER_INTERVAL:
        raise ValueError("more than %d points per sub-interval: iadpython's "
                         "Radau quadrature is unreliable" % MAX_POINTS_PER_INTERVAL)
    s = iad.Sample(a=albedo, b=optical_thickness, g=g, n=n, quad_pts=quad_pts)
    s.nu_0 = np.cos(np.radians(incidence_deg))
    s.update_quadrature()
    nu_t = iad.cos_snell(1.0, s.nu_0, n)
    j = np.argmin(np.abs(s.nu - nu_t))
    assert abs(s.nu[j] - nu_t) < 1e-12, "refracted direction is not a node"

    R, T = iad.simple_layer_matrices(s)
    if n != 1:
        R01, R10, T01, T10 = iad.boundary_layer(s, top=True)
        R, T = iad.add_same_slides(s, R01, R10, T01, T10, R, T)
    k = s.nu > s.nu_c()  # directions that can leave the slab
    return s.twonuw[k] @ R[k, j], s.twonuw[k] @ T[k, j], s.b_delta_M()


def iad_rt(albedo, optical_thickness, g, n, incidence_deg, quad_pts):
    """Total and split R, T of the slab from iadpython with quad_pts nodes.

    quad_pts must be m times the number of sub-intervals (1 for n = 1 at
    normal incidence, 3 for n != 1 at oblique incidence, 2 otherwise), m <= 24.
    Incidence below 1e-3 deg is treated as 0 (the [nu_t, 1] sub-interval
    would degenerate; the change is O(theta^2) < 1e-9).
    Returns dict R, T, R_specular, T_direct, R_diffuse, T_diffuse (floats).
    """
    if not 0 <= incidence_deg < 90:
        raise ValueError("incidence must be in [0, 90) degrees")
    if incidence_deg < SMALL_ANGLE:  # avoid a degenerate [nu_t, 1] interval
        incidence_deg = 0.0
    R_ad, T_ad, b_dm = _ad_total(albedo, optical_thickness, g, n,
                                 incidence_deg, quad_pts)
    R_0, T_0, _ = _ad_total(0.0, b_dm, 0.0, n, incidence_deg, quad_pts)
    R_u, T_u = unscattered_rt(b_dm, n, incidence_deg)
    R = R_ad - R_0 + R_u
    T = T_ad - T_0 + T_u
    R_s, T_d = unscattered_rt(optical_thickness, n, incidence_deg)
    out = dict(R=R, T=T, R_specular=R_s, T_direct=T_d,
               R_diffuse=R - R_s, T_diffuse=T - T_d)
    return {k: float(v) for k, v in out.items()}


def iad_rt_converged(albedo, optical_thickness, g, n, incidence_deg):
    """iad_rt at 24 points per sub-interval plus R_err, T_err = |X(24)-X(12)|."""
    k = n_subintervals(n, incidence_deg)
    lo, hi = (iad_rt(albedo, optical_thickness, g, n, incidence_deg, m * k)
              for m in CONVERGENCE_ORDERS)
    hi["R_err"] = abs(hi["R"] - lo["R"])  # error estimate of the m=24 value
    hi["T_err"] = abs(hi["T"] - lo["T"])
    hi["quad_pts"] = CONVERGENCE_ORDERS[1] * k
    return hi


if __name__ == "__main__":
    import time
    t0 = time.perf_counter()
    rows = []
    print(" albedo    b    g  inc        R         T     R_err     T_err")
    for a in (0.9, 0.99, 0.999):
        for b in (1, 4, 10):
            for g in (0, 0.5, 0.8):
                for inc in (0, 30, 60):
                    x = iad_rt_converged(a, b, g, 1.495, inc)
                    rows.append(x)
                    print("%6g %4g %4g %4g  %.6f  %.6f  %.1e  %.1e" % (
                        a, b, g, inc, x["R"], x["T"], x["R_err"], x["T_err"]))
    dt = time.perf_counter() - t0
    print("max R_err %.2e  max T_err %.2e  (%d calls, %.3f s per call)" % (
        max(r["R_err"] for r in rows), max(r["T_err"] for r in rows),
        len(rows), dt / len(rows)))
