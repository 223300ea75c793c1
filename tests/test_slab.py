"""The scene classes (vsjax._slab): validation and the design's conversions."""

import jax.numpy as jnp
import numpy as np
import pytest

import vsjax


def test_conversions():
    """mu_s = (1 - kappa)/mu, mu_a = kappa/mu, albedo = 1 - kappa (design.md)."""
    m = vsjax.Medium(0.1, 0.1, vsjax.HenyeyGreenstein(0.75))
    np.testing.assert_allclose([float(m.mu_s), float(m.mu_a), float(m.albedo)], [9.0, 1.0, 0.9])


@pytest.mark.parametrize(
    "make,field",
    [
        (lambda: vsjax.Slab(-1.0, 1.5), "thickness"),
        (lambda: vsjax.Slab(1.0, 0.9), "n"),
        (lambda: vsjax.Slab(1.0, 1.5, front="smooth"), "front"),
        (lambda: vsjax.Medium(0.0, 0.1, vsjax.Isotropic()), "mu"),
        (lambda: vsjax.Medium(0.1, 1.1, vsjax.Isotropic()), "kappa"),
        (lambda: vsjax.Medium(0.1, 0.1, vsjax.HenyeyGreenstein(1.0)), "g"),
        (lambda: vsjax.Medium(0.1, 0.1, vsjax.GeneralizedHG(0.5, -1.0)), "gamma"),
    ],
)
def test_bad_scene_values_name_the_field(make, field):
    with pytest.raises(ValueError, match=rf"^{field}"):
        make()


def test_arrays_are_accepted():
    s = vsjax.Slab(jnp.asarray(1.55), jnp.asarray(1.495), front=vsjax.Rough(vsjax.GGX(0.1)))
    assert float(s.h) == 1.55 and isinstance(s.back, vsjax.Smooth)
