"""The polynomial cos/sin of vsjax._fastmath against numpy, to a few ulp."""

import jax.numpy as jnp
import numpy as np
import pytest

from vsjax._fastmath import cos_2pi, sin_2pi


@pytest.mark.parametrize("dtype,ulps", [(np.float32, 8), (np.float64, 8)])
def test_cos_sin_2pi(dtype, ulps):
    """Within a few ulp of 1 (the argument reduction's rounding) over [0, 1]."""
    u = np.linspace(0, 1, 200_001).astype(dtype)
    ref_u = u.astype(np.float64)
    eps = np.finfo(dtype).eps
    for fast, exact in ((cos_2pi, np.cos), (sin_2pi, np.sin)):
        got = np.asarray(fast(jnp.asarray(u))).astype(np.float64)
        assert np.max(np.abs(got - exact(2 * np.pi * ref_u))) < ulps * eps
