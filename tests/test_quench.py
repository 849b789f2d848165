"""The quench: a drag that switches on once a deposit has settled by the paper's
criterion, and only then.

A nearly elastic pile (the paper's restitution, 0.99) keeps vibrating long after
its kinetic energy has fallen below ``relax_threshold`` of its peak: net forces
of several weights on some grains (overlaps of 1e-5 w make a vibration of 1e-5 w
a force of order m g). The quench removes them without moving the packing.
"""

import math

import numpy as np

import jaxdem as jd
from jaxdem.protocol.model import prepare_deposition
from jaxdem.protocol.similarity import soften
from jaxdem.run.runner import Runner

# the paper's contact softened 100x with its damping rescaled (restitution 0.99)
SCENE = soften(jd.Scene(aspect_ratio=2.0, n_grains=30, seed=2, insertion="surface",
                        drop_height=2.0, feed_rate=4000.0, relax_threshold=1e-4,
                        quench_threshold=1e-3,
                        max_relax_time=0.4, box_width_factor=6.0, dtype="float64",
                        chunk_steps=250), 100.0)
QUENCH = 100.0  # contact damping x 100 once settled (restitution 0.99 -> ~0.4)


def run(scene, steps=None, progress=None):
    runner = Runner.from_simulation(prepare_deposition(scene), chunk_steps=scene.chunk_steps,
                                    progress=progress)
    if steps is None:
        runner.run_deposition()
    else:
        runner.advance(steps)
    return runner


def test_quench_acts_only_after_settling_and_makes_the_pile_static():
    # the unquenched pile, settled by the paper's criterion, is not static yet
    names = ("position", "velocity", "angle", "angular_velocity")
    chunks = {}  # step -> the unquenched grains at every chunk boundary
    rest = run(SCENE, progress=lambda r: chunks.setdefault(
        int(r.steps[0]), {k: np.asarray(getattr(r.state.grains, k)) for k in names}))
    settle = int(rest.state.feed.settle_step[0])
    assert bool(rest.state.feed.settled[0]) and settle > 0
    assert not bool(rest.state.feed.relaxed[0])

    # up to the settling step the quenched run is the unquenched engine's, bit for bit
    chunk = SCENE.chunk_steps
    upto = (settle // chunk) * chunk
    quenched = run(SCENE.replace(quench_damping=QUENCH), steps=upto)
    for name in names:
        np.testing.assert_array_equal(chunks[upto][name],
                                      np.asarray(getattr(quenched.state.grains, name)))
    before = np.asarray(quenched.state.grains.position[0])

    quenched.run_deposition()
    feed = quenched.state.feed
    assert int(feed.settle_step[0]) == settle
    assert bool(feed.relaxed[0]), "the quenched pile did not become static"
    assert float(quenched.state.force_residual[0]) < 1e-2
    moved = np.hypot(*(np.asarray(quenched.state.grains.position[0]) - before).T)
    print(f"\n[measured] settled at step {settle}; quenched static at step "
          f"{int(quenched.steps[0])}; unquenched at its limit (step {int(rest.steps[0])}): net "
          f"force {float(rest.state.force_residual[0]):.2g} m g; moved after settling: median "
          f"{np.median(moved):.1e} w, largest {moved.max():.2g} w")
    # what moves after settling is the odd grain still toppling, not the packing
    assert np.median(moved) < 1e-3
    assert np.mean(moved > 0.05) <= 0.1


def test_quench_after_starts_the_quench_at_a_set_time_whatever_the_kinetic_energy():
    """``quench_after``: the quench starts that long after every grain has landed
    (:attr:`Feed.landed_step`: fed, every grain touching something) even though the
    kinetic energy is still far above ``quench_threshold`` (a threshold no pile
    reaches here, 1e-9 of the peak)."""
    scene = SCENE.replace(quench_damping=QUENCH, quench_threshold=1e-9, relax_threshold=1e-10,
                          max_relax_time=0.07, quench_after=0.005)
    runner = run(scene)
    feed, dt = runner.state.feed, float(runner.params.dt[0])
    landed, fed = int(feed.landed_step[0]), int(feed.feed_end_step[0])
    assert bool(feed.settled[0])
    assert abs((int(feed.settle_step[0]) - landed) * dt - 0.005) <= dt
    # the last grain is inserted with 0.1 w of room at least, 2 w above the surface,
    # at most insert_speed downwards: it cannot touch anything before it has fallen 0.1 w
    v0, g = scene.insert_speed / scene.width, scene.gravity / scene.width  # [w/s], [w/s^2]
    fall = (-v0 + math.sqrt(v0**2 + 2 * g * 0.1)) / g
    assert landed - fed >= fall / dt - 1, (landed, fed, fall / dt)
    # fed faster than the grains fall: eight were still in the air when the feed ended and
    # the last landed 0.048 s later, after the longest fall from the band (0.032 s)
    assert (landed - fed) * dt > math.sqrt(2 * scene.drop_height * scene.width / scene.gravity)
    off = run(scene.replace(quench_after=0.0))
    assert not bool(off.state.feed.settled[0]) and int(off.state.feed.settle_step[0]) == -1
    assert int(off.state.feed.landed_step[0]) == landed  # the landing does not depend on it


def test_a_quench_the_step_cannot_integrate_is_refused_naming_the_field():
    # tiny-grid contact (gamma_n = 6000 1/s, dt ~ 2e-5 s): x 10 would put gamma_n dt at 1.2
    scene = jd.Scene(n_grains=10, aspect_ratio=2.0, k_n=2.0, gamma_t=2000.0, dt_fraction=10.0,
                     insertion="surface", drop_height=2.0, quench_damping=10.0,
                     quench_threshold=1e-2, relax_threshold=1e-3)
    import pytest

    with pytest.raises(jd.ConfigError, match="quench_damping: .* unstable; lower it to"):
        prepare_deposition(scene)
    prepare_deposition(scene.replace(quench_damping=3.0))
