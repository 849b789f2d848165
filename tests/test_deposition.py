"""Deposition under gravity: relaxed, inside the box, shallow overlaps, reproducible,
and compiled once however many grains are fed in."""

import jax
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine.forces import contact_forces
from jaxdem.protocol.model import prepare_deposition, prepare_depositions
from jaxdem.run.runner import Runner, index
from jaxdem.engine.step import TRACES

# Softened stiffness (dt follows the contact time) and stronger damping keep
# these depositions to seconds; the protocol is the paper's otherwise.
FAST = dict(k_n=1e1, gamma_t=1e3, insertion="surface", drop_height=2.0, feed_rate=4000.0,
            relax_threshold=1e-4, max_relax_time=0.5, chunk_steps=2000)


def deposit(scene):
    sim = prepare_deposition(scene)
    runner = Runner.from_simulation(sim, chunk_steps=scene.chunk_steps)
    runner.run_deposition()
    return runner


# one compiled program per model (eagerly, each of its ~250 operations compiled alone)
_contact_forces = jax.jit(contact_forces, static_argnums=0)


def largest_overlap(runner):
    params, state = index(runner.params, 0), index(runner.state, 0)
    pair, wall = _contact_forces(runner.model, params, state.grains, state.contacts)
    return max(float(np.max(pair.overlap)), float(np.max(wall.overlap)))


def check_packing(runner, scene):
    g = index(runner.state.grains, 0)
    active = np.asarray(g.active)
    assert active.sum() == scene.n_grains
    pos = np.asarray(g.position)[active]
    assert np.all(np.isfinite(pos))
    # every grain's centre inside the box, above the bottom
    assert np.all(pos[:, 0] > 0) and np.all(pos[:, 0] < scene.box_width)
    assert np.all(pos[:, 1] > 0)
    assert largest_overlap(runner) < 0.01


@pytest.mark.slow
def test_d3_non_cohesive_relaxes_and_is_reproducible():
    # 100 rods (300 took 97 s on two cores once relaxed meant static). Less damping than
    # FAST: with gamma_t = 1e3 rods creep, held by their dashpots, and were not static
    # after 1 s (net force without dashpots 0.84 m g); with 300 1/s static at step
    # 65,193 (58,035 with XLA's other CPU code generator). float64: in float32 this
    # pile at rest keeps 0.2-0.7 m g of net force from round-off, above the 0.22 m g
    # floor its float32 force test allows, so whether it "relaxes" was a coin toss
    scene = jd.Scene(aspect_ratio=3.0, bond_number=0.0, n_grains=100, seed=7,
                     **{**FAST, "gamma_t": 300.0, "dtype": "float64"})
    first = deposit(scene)
    assert bool(first.state.feed.relaxed[0]), "100 rods at d=3 did not relax"
    check_packing(first, scene)
    # grains settle into a pile at the bottom: the highest centre is well below the
    # height a loose layer would reach (100 x 2.785 w^2 over a 60 w box at phi > 0.4)
    top = float(np.max(np.asarray(first.state.grains.position[0, :, 1])))
    assert top < scene.n_grains * scene.grain_area / (scene.box_width * 0.4) + scene.aspect_ratio


def test_same_seed_same_final_state_bit_for_bit():
    # a short relaxation: reproducibility, not relaxation, is the point here
    scene = jd.Scene(aspect_ratio=3.0, n_grains=40, seed=3, **{**FAST, "max_relax_time": 0.05})
    a, b = deposit(scene), deposit(scene)
    np.testing.assert_array_equal(np.asarray(a.state.grains.position),
                                  np.asarray(b.state.grains.position))
    np.testing.assert_array_equal(np.asarray(a.state.grains.angle), np.asarray(b.state.grains.angle))
    c = deposit(scene.replace(seed=4))
    assert not np.array_equal(np.asarray(a.state.grains.position), np.asarray(c.state.grains.position))


def test_d10_strongly_cohesive_stays_finite_with_shallow_overlaps():
    # paper stiffness: cohesion at Bo_g = 1e4 pulls grains into each other, and the
    # material was chosen so that the equilibrium overlap stays below 1 % of w.
    # (Full relaxation of this scene takes longer than a test affords: cohesive
    # rods keep vibrating on their contacts; see the deposition notes.)
    scene = jd.Scene(aspect_ratio=10.0, bond_number=1e4, n_grains=24, seed=1,
                     **{**FAST, "k_n": 1e3, "max_relax_time": 0.03})
    runner = deposit(scene)
    assert bool(runner.state.feed.done[0])
    check_packing(runner, scene)
    cohesive = jd.time_step(scene).max_overlap
    assert cohesive < 0.01


def test_step_traced_once_for_a_whole_deposition():
    scene = jd.Scene(aspect_ratio=2.0, n_grains=23, seed=5, **{**FAST, "chunk_steps": 500})
    sim = prepare_deposition(scene)
    before = TRACES[sim.model]
    runner = Runner.from_simulation(sim, chunk_steps=500)
    runner.run_deposition()
    assert int(runner.state.feed.inserted[0]) == 23
    assert int(np.asarray(runner.steps)[0]) > 10 * 500  # many chunks, many insertions
    assert TRACES[runner.model] - before == 1


def test_points_of_a_batch_keep_their_own_parameters():
    scenes = [jd.Scene(aspect_ratio=d, bond_number=b, n_grains=12, **FAST)
              for d in (2.0, 3.0) for b in (0.0, 1e3)]
    sim = prepare_depositions(scenes)
    assert sim.state.grains.position.shape == (4, 12, 2)
    np.testing.assert_allclose(np.asarray(sim.params.box_width), [40, 40, 60, 60])
    assert sim.model.cohesion
    np.testing.assert_allclose(np.asarray(sim.params.cohesion_acceleration)[[0, 2]], 0.0)


def test_a_feed_that_finds_no_room_stops_with_the_step_and_the_cause():
    """A pile grown into the insertion band leaves no room: the run stops with an
    error naming the step, the grain and the cause instead of waiting forever."""
    scene = jd.Scene(aspect_ratio=2.0, n_grains=20, seed=1, box_height=2.0, box_width_factor=3.0,
                     **{**FAST, "insertion": "top", "k_n": 1.0})
    runner = Runner.from_simulation(prepare_deposition(scene), chunk_steps=2000)
    with pytest.raises(jd.SimulationError, match="no room to insert") as info:
        runner.run_deposition(max_steps=400_000)
    assert 0 < info.value.grain < scene.n_grains  # the grain that could not be inserted
    assert info.value.value >= 0.5  # seconds without room


def test_relaxation_time_counts_from_the_last_landing_not_the_feed_end():
    # one grain released at rest from a band 30 w up, its lowest point at the band: it
    # lands after the free fall sqrt(2 h / g) (by hand), and the allowance (never relaxed
    # here) runs from there, so the fall from a tall box is not counted as relaxation
    scene = jd.Scene(aspect_ratio=2.0, n_grains=1, seed=2, insertion="top", box_height=30.0,
                     insert_speed=0.0, k_n=1e2, gamma_t=1e3, relax_threshold=1e-30,
                     max_relax_time=0.01, dtype="float64", chunk_steps=2000)
    runner = deposit(scene)
    feed, params = index(runner.state.feed, 0), index(runner.params, 0)
    dt = float(params.dt)
    fall = np.sqrt(2.0 * 30.0 * scene.width / scene.gravity) / dt
    assert fall > 4 * int(params.relax_steps)  # the old allowance would have ended mid-air
    landed, fed = int(feed.landed_step), int(feed.feed_end_step)
    assert abs((landed - fed) - fall) <= 2
    assert not bool(feed.relaxed[()]) and bool(feed.done[()])
    assert int(runner.state.step[0]) == landed + int(params.relax_steps)
