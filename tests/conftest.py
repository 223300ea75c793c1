"""Test configuration: float64 available, strict promotion rules."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

from vsjax._cache import make_room_for_programs  # noqa: E402 (after the configuration)


@pytest.fixture(autouse=True)
def _room_for_programs():
    """A test worker compiles hundreds of programs; drop them before the
    process nears the kernel's memory-map limit (past it XLA crashes)."""
    yield
    make_room_for_programs(share=0.4, warn=False)
