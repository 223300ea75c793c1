"""Photons shared out across JAX devices (`Walk(devices=D)`).

Why it is exact: photon i's random numbers depend only on (key, i)
(`_rng.py`), and a walk's tallies are integer counts by ending and number of
interactions.  D devices that each follow a contiguous share of the photon
indices and add their counts reproduce the one-device walk bit for bit, and
so do the angular sums and the step total, which are added as integers too
(`_walk.FIXED_BITS`) and turned into floats only after the devices' sum.
Measured exceptions (2 forced host devices): with both faces smooth in
float32, about one photon in 1e5 ends differently (XLA compiles the devices'
program with other rounding of the smooth step; the same photons in two
chunks on one device end as in one walk); and a fit's profiled kappa and
residuals, computed in the same program as the walks, round differently
(float32: kappa by up to 1e-4 relative), though the tallies are equal.  The
same code runs on forced host devices (tests), several GPUs, or the devices
of several hosts after `jax.distributed.initialize()`.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, PartitionSpec

AXIS = "photons"


def check_devices(count) -> None:
    """A clear error unless `count` is an integer within [1, the JAX devices here]
    (1 is checked without starting JAX's backend: presets are made at import)."""
    whole = isinstance(count, (int, np.integer)) and not isinstance(count, bool)
    if whole and count == 1:
        return
    available = jax.devices()
    if not whole or not 1 <= count <= len(available):
        raise ValueError(
            f"devices = {count!r} must be an integer within [1, {len(available)}] (the {available[0].platform} "
            f"devices JAX sees here; on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N "
            f"set before JAX starts makes N)"
        )


def device_mesh(count: int) -> Mesh:
    """The first `count` JAX devices as a one-axis mesh over photons."""
    check_devices(count)
    return Mesh(np.array(jax.devices()[:count]), (AXIS,))


def walk_on_devices(config, tau, n, nu_in, phase, key, kappa, photons=None, measured=None, first=0):
    """`walk` with its photons shared out across `config.devices` devices."""
    from ._walk import WalkTally, float_sums, walk_exact

    D = config.devices
    mesh = device_mesh(D)
    total = jnp.asarray(config.n_photons if photons is None else photons, jnp.int32)
    chunk = (total + D - 1) // D
    # each device compiles for its share; the lanes a photon runs in do not change its walk
    local = dataclasses.replace(config, devices=1, n_photons=-(-config.n_photons // D))

    def share(index):
        start = index[0] * chunk
        count = jnp.clip(total - start, 0, chunk)
        t = walk_exact(local, tau, n, nu_in, phase, key, kappa, count, measured, first + start)
        add = lambda x: None if x is None else lax.psum(x, AXIS)
        return WalkTally(add(t.counts), add(t.angular), add(t.angular_sq), add(t.photons),
                         t.weight, t.R_specular, t.T_direct, add(t.steps))

    # check_vma off: the walk's loop carries start replicated and become per-device
    # (the photons); the psums make every output the same on all devices
    run = jax.shard_map(share, mesh=mesh, in_specs=PartitionSpec(AXIS), out_specs=PartitionSpec(), check_vma=False)
    return float_sums(run(jnp.arange(D, dtype=jnp.int32)), config.dtype)


def run_on_devices(tasks, count: int) -> None:
    """Run the callables `tasks` in `count` threads, each task with a JAX device
    of its own (`jax.default_device`, which is per thread) taken from the first
    `count` devices and given back when it ends: independent jobs (wavelengths,
    the sweep's two sides) at once.  The first error is raised after the others
    have finished."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    lock = threading.Lock()
    free = list(jax.devices()[:count])

    def on_a_device(task):
        with lock:
            device = free.pop()
        try:
            with jax.default_device(device):
                task()
        finally:
            with lock:
                free.append(device)

    with ThreadPoolExecutor(count) as pool:
        for job in [pool.submit(on_a_device, t) for t in tasks]:
            job.result()
