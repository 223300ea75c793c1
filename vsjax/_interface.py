"""Faces of the plate: unpolarized Fresnel reflection and refraction.

Protocol: cosines ``nu`` are taken from the face normal on the side the light
arrives from, so ``nu`` is in [0, 1]; ``n_i`` is the index on that side and
``n_t`` the index beyond.  All functions are elementwise over arrays of any shape
and differentiable (finite gradients) over the whole range, grazing incidence
and the critical angle included.

A face is an interchangeable piece of the scene (`Smooth` here; rough reliefs
plug in as further `AbstractFace` subclasses).  The walk branches on the face's
*type* in Python, so a scene compiles only the face physics it uses.
"""

import equinox as eqx
import jax.numpy as jnp
from jax import Array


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
