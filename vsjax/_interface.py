"""Faces of the plate: unpolarized Fresnel reflection and refraction.

Protocol: cosines ``nu`` are taken from the face normal on the side the light
arrives from, so ``nu`` is in [0, 1]; ``n_i`` is the index on that side and
``n_t`` the index beyond.  All functions are elementwise over arrays of any shape
and differentiable (finite gradients) over the whole range, grazing incidence
and the critical angle included.

A face is an interchangeable piece of the scene: `Smooth`, or `Rough` with a
micro-relief (`_relief.py`).  The walk branches on the face's
*type* in Python, so a scene compiles only the face physics it uses.
"""

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from ._relief import AbstractRelief


def cos_snell(nu_i: Array, n_i: Array, n_t: Array) -> Array:
    """Cosine of the refracted direction (Snell's law); 0 beyond the critical angle."""
    ratio2 = (n_i / n_t) ** 2
    # 1 - ratio2 (1 - nu^2) written so that matched indices give nu exactly
    # (no cancellation: sqrt(nu * nu) == nu in IEEE arithmetic)
    cos2 = (1 - ratio2) + ratio2 * nu_i * nu_i
    tir = cos2 <= 0
    # double where: keep sqrt's derivative finite in the branch that is not used
    return jnp.where(tir, 0, jnp.sqrt(jnp.where(tir, 1, cos2)))


def fresnel_r(nu_i: Array, n_i: Array, n_t: Array) -> Array:
    """Unpolarized Fresnel reflectance, (r_s^2 + r_p^2) / 2; 1 beyond the critical angle."""
    nu_t = cos_snell(nu_i, n_i, n_t)
    s_num, s_den = n_i * nu_i - n_t * nu_t, n_i * nu_i + n_t * nu_t
    p_num, p_den = n_t * nu_i - n_i * nu_t, n_t * nu_i + n_i * nu_t
    # both denominators vanish only at grazing incidence on a matched face,
    # where a vanishing amount of light is reflected: the limit is taken as 1
    # for nu_i = 0 (grazing is always total reflection) and guarded against 0/0.
    degenerate = s_den <= 0
    s_den = jnp.where(degenerate, 1, s_den)
    p_den = jnp.where(p_den <= 0, 1, p_den)
    r = 0.5 * ((s_num / s_den) ** 2 + (p_num / p_den) ** 2)
    return jnp.where(degenerate | (nu_t <= 0), 1, r)


class AbstractFace(eqx.Module):
    """A face of the plate: how light reflects and refracts there."""


class Smooth(AbstractFace):
    """An optically smooth (specular) face: Fresnel reflection, Snell refraction."""


Smooth.__init__.__doc__ = "**Arguments:** none; the indices come from the slab."


class Rough(AbstractFace):
    """A rough face: a micro-relief of facets, Fresnel at each facet.

    Light meets a facet drawn from the normals visible from its direction
    (`relief.sample_visible`), reflects or refracts there with the facet's
    unpolarized Fresnel reflectance (total internal reflection included), and
    leaves the relief with probability G1 of its new direction (Smith masking).
    The same relief serves light from air and from inside.

    NOTE: multiple bounces.  A ray that the masking stops, or that points back
    into the relief, meets the relief again: it is given another facet drawn as
    for a ray arriving from the mirrored direction on its side, and so on until it
    leaves (each bounce is one step of the walk).  This conserves energy exactly
    and keeps the single-bounce term equal to the analytic model
    D F G1(i) G1(o) / (4 |cos i| |cos o|) (Walter et al. 2007, separable Smith);
    the multiple-bounce light is an uncorrelated-height approximation (a few
    percent of the total for alpha <= 0.3).  `single_scattering=True` drops the
    rays that would bounce again (as Walter's model and Mitsuba do; the lost
    energy is reported as `lost`), for comparison with the analytic model.
    """

    relief: AbstractRelief
    single_scattering: bool = eqx.field(default=False, static=True)


Rough.__init__.__doc__ = """**Arguments:**

- `relief`: the facet-normal distribution, e.g. `Beckmann(alpha)` or `GGX(alpha)`.
- `single_scattering`: drop rays that would meet the relief a second time.
"""


def facet_scatter(vx, vy, vz, mx, my, mz, n_i, n_t, u_fresnel):
    """Reflect or refract at a facet of normal m (local frame, v = -incoming,
    v_z > 0 on the incident side): returns the outgoing direction (ox, oy, oz)
    and whether it was reflected.  Refraction keeps the sign convention of the
    incident side's frame, so a refracted ray has oz < 0 there."""
    c = jnp.clip(vx * mx + vy * my + vz * mz, 0, 1)
    reflect = u_fresnel < fresnel_r(c, n_i, n_t)
    ct = cos_snell(c, n_i, n_t)
    eta = n_i / n_t
    # reflection o = 2 c m - v; refraction o = -eta v + (eta c - cos_t) m
    a = jnp.where(reflect, -1, -eta)
    b = jnp.where(reflect, 2 * c, eta * c - ct)
    return a * vx + b * mx, a * vy + b * my, a * vz + b * mz, reflect
