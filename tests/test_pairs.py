"""The flat pair list of the step (jaxdem.engine.pairs): exactly the occupied list entries,
the same forces as the whole list, re-allocated on overflow, and recomputed for a
checkpoint written before it existed."""

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from test_checkpoint import TINY  # noqa: E402
from test_neighbors import make  # noqa: E402

from jaxdem.run import checkpoint  # noqa: E402
from jaxdem.engine import pairs
from jaxdem.engine.forces import system_forces  # noqa: E402
from jaxdem.protocol.model import prepare_deposition  # noqa: E402
from jaxdem.engine.neighbors import empty_contacts  # noqa: E402
from jaxdem.run.runner import Runner, index  # noqa: E402

STEPS = 40
# grains dropped from just above the pile: list entries from about step 2,500
LANDING = TINY.replace(drop_height=0.2, max_relax_time=0.01, relax_threshold=1e-30)


def occupied_entries(model, contacts):
    nbr = np.asarray(contacts.neighbors)
    return np.flatnonzero(nbr.reshape(-1) < model.n_slots + model.n_walls)


def test_pair_list_holds_exactly_the_occupied_entries():
    for seed in (0, 1):
        model, params, state = make(capacity=64, seed=seed)
        c = state.contacts
        want = occupied_entries(model, c)
        assert int(c.max_pairs) == want.size and not bool(c.overflow)
        assert pairs.capacity(model) == model.pair_capacity == pairs.sized(want.size)
        got = np.asarray(c.pairs)
        np.testing.assert_array_equal(got[:want.size], want)
        assert np.all(got[want.size:] == c.neighbors.size)  # the rest unused
        e = pairs.occupied(model, c)
        n, k = c.neighbors.shape
        np.testing.assert_array_equal(np.asarray(e.row)[:want.size], want // k)
        np.testing.assert_array_equal(np.asarray(e.other)[:want.size],
                                      np.asarray(c.neighbors).reshape(-1)[want])
        # the occupied entries give the whole list's forces, torques and checks
        whole = jax.jit(system_forces, static_argnums=0)(model, params, state.grains, c)
        flat = jax.jit(lambda p, g, c: system_forces(model, p, g, c, pairs.occupied(model, c)))(
            params, state.grains, c)
        scale = float(np.max(np.abs(np.asarray(whole.force))))
        np.testing.assert_allclose(np.asarray(flat.force), np.asarray(whole.force), rtol=0,
                                   atol=1e-12 * scale)
        np.testing.assert_allclose(np.asarray(flat.torque), np.asarray(whole.torque), rtol=1e-12,
                                   atol=1e-12 * scale)
        for name in ("touching", "deepest", "crossing"):
            np.testing.assert_array_equal(np.asarray(getattr(flat, name)),
                                          np.asarray(getattr(whole, name)))
        # springs written back land in their (N, K) entries
        spring = np.asarray(e.put(c.pair_spring, flat.contacts.spring)).reshape(n * k, -1)
        np.testing.assert_array_equal(spring[want], np.asarray(whole.contacts.spring).reshape(
            n * k, -1)[want])


def _grains_equal(a, b):
    for name in ("position", "angle", "velocity", "angular_velocity"):
        np.testing.assert_array_equal(np.asarray(getattr(a.grains, name)),
                                      np.asarray(getattr(b.grains, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(a.touching), np.asarray(b.touching))


def test_pair_overflow_is_detected_reallocated_and_rerun():
    """A pair list of 8 places overflows at the first step's rebuild; the runner grows
    it, re-runs the chunk, and ends where a run with room for every entry ends."""
    sim = make(capacity=64)
    c = sim.state.contacts
    small = sim.model.with_capacity(pair_capacity=8)
    assert int(c.max_pairs) > 8
    sim = sim._replace(model=small, state=sim.state.replace(contacts=c.replace(
        pairs=c.pairs[:8], reference_ends=jnp.full_like(c.reference_ends, 1e9))))
    r = Runner.from_simulation(sim, chunk_steps=STEPS)
    r.advance(2 * STEPS)
    assert r.reallocations == 1
    assert r.model.pair_capacity >= pairs.sized(int(np.asarray(r.state.contacts.max_pairs)[0]))
    assert r.model.capacity == sim.model.capacity
    ref = Runner.from_simulation(make(capacity=64), chunk_steps=STEPS)
    ref.advance(2 * STEPS)
    assert ref.reallocations == 0
    _grains_equal(index(r.state, 0), index(ref.state, 0))


def test_pair_list_grows_during_a_deposition():
    """A deposition starting with room for 2 entries re-allocates as grains land and
    feeds the same grains to the same places as one with room for the whole list."""
    scene = LANDING.replace(dtype="float64")

    def runner(pair_capacity):
        sim = prepare_deposition(scene)
        model = sim.model.with_capacity(pair_capacity=pair_capacity)
        contacts = empty_contacts(model, sim.state.grains.position.dtype)
        return Runner.from_simulation(sim._replace(model=model, state=sim.state.replace(
            contacts=contacts)), chunk_steps=500)

    tight = runner(2)
    tight.run_deposition(max_steps=3500)
    assert tight.reallocations > 0 and tight.model.pair_capacity > 2
    model = tight.model
    ref = runner(model.n_slots * model.capacity)
    ref.run_deposition(max_steps=3500)
    assert ref.reallocations == 0
    a, b = index(tight.state, 0), index(ref.state, 0)
    np.testing.assert_array_equal(np.asarray(a.grains.active), np.asarray(b.grains.active))
    assert int(a.feed.inserted) == int(b.feed.inserted) > 2
    assert int(a.contacts.max_pairs) == int(b.contacts.max_pairs) > 2
    act = np.asarray(a.grains.active)
    np.testing.assert_allclose(np.asarray(a.grains.position)[act],
                               np.asarray(b.grains.position)[act], rtol=0, atol=1e-9)


def test_a_long_deposition_starts_with_one_entry_per_slot_and_grows_by_half_at_least():
    """A long feed's pair list starts small (the step's cost is proportional to it),
    a short one at half the list (fewer compilations than it would save); each overflow
    grows it by 1.5x at least, never beyond the whole list. The deposition that grew it
    lands its grains where one with the whole list does
    (test_pair_list_grows_during_a_deposition)."""
    model = prepare_deposition(LANDING).model
    n, k = model.n_slots, model.capacity
    assert pairs.capacity(model) == n * k // 2  # 8 grains, a few thousand steps
    long_run = int(pairs.LONG_RUN)
    assert pairs.feed_start(model, long_run) == min(n + pairs.MARGIN, n * k // 2)
    big = prepare_deposition(LANDING.replace(n_grains=300, max_relax_time=1.0)).model
    start = pairs.capacity(big)
    assert start == big.n_slots + pairs.MARGIN < big.n_slots * big.capacity // 2
    small = model.with_capacity(pair_capacity=40)
    assert pairs.grown(small, 41) == max(pairs.sized(41), 60)
    assert pairs.grown(small, 10) == 40  # the pair list did not overflow (K or a cell did)
    assert pairs.grown(small, 50) == pairs.sized(50) < n * k
    assert pairs.grown(small, 10 * n * k) == n * k


def test_checkpoint_without_the_pair_list_resumes(tmp_path):
    """A checkpoint from before the pair list (no leaves, no model field) loads with
    the list recomputed for the whole list's size and continues the same run."""
    runner = Runner.from_simulation(prepare_deposition(LANDING), chunk_steps=LANDING.chunk_steps)
    runner.run_deposition(max_steps=3600)
    path = str(tmp_path / "c.ckpt")
    checkpoint.save(path, runner, LANDING)
    with np.load(path) as npz:
        kept = {k: npz[k] for k in npz.files}
    for key in ("state.contacts.pairs", "state.contacts.max_pairs"):
        kept.pop(key)
    meta = json.loads(str(kept["meta"]))
    del meta["model"]["pair_capacity"]
    kept["meta"] = np.array(json.dumps(meta))
    old = str(tmp_path / "old.ckpt")
    with open(old, "wb") as fh:
        np.savez(fh, **kept)
    ckpt = checkpoint.load(old, LANDING)
    model = ckpt.model
    assert model.pair_capacity == 0 and pairs.capacity(model) == model.n_slots * model.capacity
    c = index(ckpt.state.contacts, 0)
    want = occupied_entries(model, c)
    assert int(c.max_pairs) == want.size > 0
    np.testing.assert_array_equal(np.asarray(c.pairs)[:want.size], want)
    assert np.all(np.asarray(c.pairs)[want.size:] == c.neighbors.size)
    resumed = checkpoint.restore(ckpt, chunk_steps=LANDING.chunk_steps)
    resumed.advance(2 * LANDING.chunk_steps)
    same = checkpoint.restore(checkpoint.load(path, LANDING), chunk_steps=LANDING.chunk_steps)
    same.advance(2 * LANDING.chunk_steps)
    _grains_equal(index(resumed.state, 0), index(same.state, 0))


def test_a_chunk_keeps_the_history_flat_and_gives_the_single_steps_numbers():
    """A chunk takes the step's entries and contact history into the flat layout once
    per rebuild and puts them back before each rebuild and at its end
    (``step.make_batched_loop``); one batched step at a time takes and puts them every
    step. Over a cohesive deposition with rebuilds and touching grains inside the chunk,
    the two give the same state, bit for bit (a history lost or left stale at a rebuild
    would change the springs and the cohesive energies, and the trajectory)."""
    from trajectory_scenes import simulation

    from jaxdem.engine.step import make_batched_step
    from jaxdem.run.runner import chunk_fn, steps_arg

    r = Runner.from_simulation(simulation("deposition"), chunk_steps=500)
    r.advance(3250)  # grains on the floor and on each other, springs loaded (measured)
    start, n_steps = r.state, 750  # 9 rebuilds in them (measured)
    chunked = chunk_fn(r.model)(r.params, start, steps_arg(start, n_steps))
    step = jax.jit(make_batched_step(r.model))
    single = start
    for _ in range(n_steps):
        single = step(r.params, single)
    rebuilds = int(np.asarray(chunked.contacts.rebuilds)[0] - np.asarray(start.contacts.rebuilds)[0])
    assert rebuilds >= 2, rebuilds
    assert np.any(np.asarray(chunked.contacts.pair_spring) != 0)
    assert np.any(np.isfinite(np.asarray(chunked.contacts.pair_energy)))
    for a, b in zip(jax.tree_util.tree_leaves(chunked), jax.tree_util.tree_leaves(single)):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
