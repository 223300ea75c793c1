"""Walks continued in chunks (`Walk(keep_capped=True)`, `walk(..., resume=)`)
and `steps="auto"`, which uses them to stop at the first step cap where the
truncation no longer matters.

Reference: one uninterrupted walk with the final cap.  Photon i's random numbers
depend only on (key, i, step), so a photon continued from the state it was
capped in walks exactly as in the longer walk: the integer counts must agree
exactly (float64), the float sums to rounding.
"""

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vsjax
from vsjax._estimate import RESIDUAL_SHARE, STEP_CHUNK, integrals, settled
from vsjax._walk import INSIDE, AngularGrid, Walk, walk

ROUGH = dict(front=vsjax.Rough(vsjax.Beckmann(0.1)), back=vsjax.Rough(vsjax.Beckmann(0.2)))


# smooth faces in CI would repeat the rough case (their capped state is a
# subset of it): left to VSJAX_SLOW=1, the 15-minute CI budget
@pytest.mark.parametrize("faces", [pytest.param("smooth", marks=pytest.mark.skipif(
    os.environ.get("VSJAX_SLOW") != "1", reason="15 s, the rough case covers it: run with VSJAX_SLOW=1")), "rough"])
def test_walks_in_chunks_count_as_one_longer_walk(faces):
    """Caps 400, 800, ..., 2000 in five chunks give the counts, the measured-bin
    counts and the step total of one walk capped at 2000; the angular sums agree
    to rounding.  A thick plate (tau = 30) so that photons are really capped;
    rough faces (the general step) with angular tallies and an instrument mask,
    smooth faces (the folded step) with integrals only."""
    args = (jnp.asarray(30.0), jnp.asarray(1.5), jnp.asarray(0.8), vsjax.HenyeyGreenstein(jnp.asarray(0.8)),
            jax.random.key(3), jnp.asarray(1e-3))
    common, measured = dict(n_photons=2000, n_steps=2000, lanes=512), None
    if faces == "rough":
        grid = AngularGrid(theta_edges=(0.0, 30.0, 60.0, 90.0), phi_edges=(0.0, 90.0, 180.0))
        common.update(grid=grid, track_azimuth=True, **ROUGH)
        measured = jnp.asarray(np.arange(12).reshape(2, 3, 2) % 3 == 0)
    run = eqx.filter_jit(walk)
    chunked = Walk(**common, keep_capped=True)
    whole, _ = run(chunked, *args, measured=measured, cap=jnp.int32(2000))  # the first chunk's program
    if faces == "smooth":  # keeping the capped photons changes nothing in the walk itself
        np.testing.assert_array_equal(np.asarray(whole.counts), np.asarray(run(Walk(**common), *args).counts))
    tally, kept = run(chunked, *args, measured=measured, cap=jnp.int32(400))
    capped = [int(kept.count)]
    for cap in range(800, 2001, 400):
        tally, kept = run(chunked, *args, measured=measured, cap=jnp.int32(cap), resume=(kept, tally))
        capped.append(int(kept.count))
    assert capped[0] > 50 and capped[-1] == int(whole.counts[INSIDE].sum())  # the chunks did continue photons
    assert all(a >= b for a, b in zip(capped, capped[1:]))
    np.testing.assert_array_equal(np.asarray(tally.counts), np.asarray(whole.counts))
    assert float(tally.steps) == float(whole.steps) and int(tally.photons) == 2000
    if measured is not None:
        assert int(tally.counts[4:].sum()) > 0  # the mask saw exits
        np.testing.assert_allclose(np.asarray(tally.angular), np.asarray(whole.angular), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(tally.angular_sq), np.asarray(whole.angular_sq), rtol=1e-12)


def test_auto_steps_stop_at_the_first_settled_chunk():
    """h/mu = 63: the walks need thousands of steps.  `steps="auto"` reports the
    cap it reached, where the weight left inside is at most RESIDUAL_SHARE of the
    smaller standard error of R and T, while one chunk less was not enough;
    its R and T are those of a walk with that cap given as the step count
    (float32: equal counts, sums of other lengths)."""
    case = dict(thickness=3.15, n=1.495, mu=0.05, kappa=1e-4, g=0.8, photons=4000, precision="float32")
    auto = vsjax.forward(**case, steps="auto")
    cap = int(auto.step_cap)
    assert cap % STEP_CHUNK == 0 and cap > STEP_CHUNK
    assert float(auto.residual) <= RESIDUAL_SHARE * min(float(auto.R_stderr), float(auto.T_stderr))
    # one walk capped there, and one chunk shorter: a traced cap, one compilation
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    config = Walk(n_photons=4000, n_steps=cap, precision="float32")
    run = lambda c: integrals(eqx.filter_jit(walk)(
        config, f32(3.15 / 0.05), f32(1.495), f32(1.0), vsjax.HenyeyGreenstein(f32(0.8)), jax.random.key(0), f32(1e-4),
        cap=jnp.int32(c)), f32(1e-4))
    fixed, shorter = run(cap), run(cap - STEP_CHUNK)
    for key in ("R", "T", "A", "residual", "R_stderr", "T_stderr"):
        np.testing.assert_allclose(float(getattr(auto, key)), float(fixed[key]), rtol=1e-5, atol=1e-9)
    assert not bool(settled(shorter))


def test_settled_is_the_rule_on_the_integrals():
    """`settled` reads what `integrals` returns (the same rule in the chunk loop)."""
    config = Walk(n_photons=1000, n_steps=50)
    t = eqx.filter_jit(walk)(config, jnp.asarray(20.0), jnp.asarray(1.5), jnp.asarray(1.0),
                             vsjax.HenyeyGreenstein(jnp.asarray(0.7)), jax.random.key(0), jnp.asarray(0.0))
    est = integrals(t, jnp.asarray(0.0))
    assert float(est["residual"]) > 0.1 and not bool(settled(est))
    assert bool(settled(integrals(t, jnp.asarray(1.0))))  # kappa = 1: nothing is left inside


def test_auto_steps_refuse_what_they_cannot_do():
    case = dict(thickness=1.0, n=1.5, mu=0.1, kappa=0.01, g=0.5, photons=100)
    with pytest.raises(ValueError, match="steps = 'auto' continues walks on one device"):
        vsjax.forward(**case, steps="auto", devices=2)
    with pytest.raises(ValueError, match="^steps "):
        vsjax.forward(**case, steps="many")
    with pytest.raises(ValueError, match="keep_capped"):
        Walk(keep_capped=True, devices=2)
