"""Test configuration: float64 available, strict promotion rules, and one
persistent compilation cache for the test processes and the commands they run
(`VSJAX_CACHE_DIR`), so the xdist workers and subprocesses compile each walk once."""

import os
import pathlib

import jax

from vsjax._cache import enable_compile_cache

os.environ.setdefault("VSJAX_CACHE_DIR", str(pathlib.Path(__file__).resolve().parent.parent / ".cache" / "xla"))
enable_compile_cache()

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")
