"""Cundall's local damping (``Scene.quench_local_damping``), checked against hand results.

Each component of a grain's net force is scaled by ``1 - alpha sign(F v)``:

- a grain falling (force along its velocity) accelerates at ``(1 - alpha) g``, a
  grain thrown up decelerates at ``(1 + alpha) g``: its apex is ``v0^2 / (2 (1 +
  alpha) g)``; a grain under no force keeps its motion (no drag);
- in any one-dimensional potential the motion away from equilibrium feels ``(1 +
  alpha) F`` and the way back ``(1 - alpha) F``, so the kinetic energy at successive
  passes through equilibrium falls by ``(1 - alpha) / (1 + alpha)`` each, whatever
  the potential's shape: checked on the Hertz bounce of a rod lying on the floor.
"""

import math

import jax
import numpy as np
import pytest

from jaxdem import Runner, Scene, Wall, prepare_configuration
from jaxdem.protocol.model import grain_constants, prepare_deposition
from jaxdem.run.runner import index
from jaxdem.protocol.scene import ConfigError
from jaxdem.engine.step import make_step

ALPHA = 0.3
SCENE = Scene(dtype="float64", aspect_ratio=3.0, gamma_t=0.0, mu=0.0,
              quench_local_damping=ALPHA)
W = SCENE.width
G = SCENE.gravity / W  # [w/s^2]
K = SCENE.k_n * math.sqrt(W)
MASS = grain_constants(SCENE)[0]


def run_steps(sim, n, chunk):
    runner = Runner.from_simulation(sim, chunk_steps=chunk)
    out = []
    for _ in range(n // chunk):
        runner.advance(chunk)
        out.append(index(runner.state, 0).grains)
    return out


def vertical_velocities(sim, n):
    """``(n,)`` vertical velocity of grain 0 after each of ``n`` steps (no rebuild: the
    motion stays far inside the skin)."""
    step = make_step(sim.model)

    def body(state, _):
        state = step(sim.params, state)
        return state, state.grains.velocity[0, 1]

    _, v = jax.jit(lambda s: jax.lax.scan(body, s, None, length=n))(sim.state)
    return np.asarray(v)


@pytest.mark.parametrize("integrator", ["verlet", "gear"])
def test_a_falling_grain_keeps_one_minus_alpha_of_gravity_and_free_spin_is_not_damped(integrator):
    dt, n = 1e-4, 200
    v0, omega = -0.5, 3.0  # [m/s] down, [rad/s]
    scene = SCENE.replace(integrator=integrator)
    sim = prepare_configuration(scene, [[0.0, 500.0]], [0.0], velocity=[[0.0, v0]],
                                angular_velocity=[omega], dt=dt, extent=600.0)
    (end,) = run_steps(sim, n, n)
    t = n * dt
    expected = 500.0 + v0 / W * t - 0.5 * (1 - ALPHA) * G * t * t
    # velocity Verlet and Gear integrate a constant acceleration exactly (Gear's start
    # from damped forces too: 3.5e-12 w; from undamped ones it was 5e-8 w off)
    assert float(end.position[0, 1]) == pytest.approx(expected, abs=1e-9)
    assert float(end.velocity[0, 1]) == pytest.approx(v0 / W - (1 - ALPHA) * G * t, abs=1e-9)
    assert float(end.angular_velocity[0]) == omega  # no torque, no damping
    assert float(end.velocity[0, 0]) == 0.0


def test_a_grain_thrown_up_stops_at_v0_squared_over_two_one_plus_alpha_g():
    dt, v0 = 1e-5, 0.5  # [s], [m/s] up
    t_top = v0 / W / ((1 + ALPHA) * G)
    n = int(math.ceil(1.2 * t_top / dt / 100)) * 100
    sim = prepare_configuration(SCENE, [[0.0, 100.0]], [0.0], velocity=[[0.0, v0]], dt=dt,
                                extent=600.0)
    heights = [float(g.position[0, 1]) for g in run_steps(sim, n, 100)]
    apex = max(heights) - 100.0
    expected = (v0 / W) ** 2 / (2 * (1 + ALPHA) * G)
    undamped = (v0 / W) ** 2 / (2 * G)
    print(f"\n[measured] apex {apex:.6f} w, hand {expected:.6f} w (undamped {undamped:.3f} w)")
    # sampled every 100 steps: the apex is missed by at most (1 + alpha) g (50 dt)^2 / 2
    assert apex == pytest.approx(expected, abs=0.5 * (1 + ALPHA) * G * (50 * dt) ** 2 + 1e-9)


def test_oscillation_on_a_hertz_contact_loses_the_hand_ratio_per_half_cycle():
    # a flat rod resting on the floor on two Hertz supports, kicked up: it oscillates
    # about its resting overlap; contacts undamped and frictionless
    delta = (MASS * G / (2 * K)) ** (2.0 / 3.0)
    omega = math.sqrt(2 * 1.5 * K * math.sqrt(delta) / MASS)
    period = 2 * math.pi / omega
    dt = period / 2000
    v_kick = 0.2 * delta * omega * W  # [m/s]: an amplitude of ~0.2 delta, in contact
    wall = Wall((-200.0, -0.5), (200.0, -0.5))
    sim = prepare_configuration(SCENE, [[0.0, 0.5 - delta]], [0.0], velocity=[[0.0, v_kick]],
                                walls=[wall], dt=dt, extent=40.0)
    ke = 0.5 * MASS * vertical_velocities(sim, 6000) ** 2  # three periods
    peaks = [ke[0]] + [ke[i] for i in range(1, len(ke) - 1) if ke[i - 1] < ke[i] >= ke[i + 1]]
    ratios = np.array(peaks[1:5]) / np.array(peaks[:4])
    hand = (1 - ALPHA) / (1 + ALPHA)
    print(f"\n[measured] kinetic energy ratio per half cycle {np.round(ratios, 5)}, "
          f"hand {hand:.5f}")
    assert len(peaks) >= 5
    np.testing.assert_allclose(ratios, hand, rtol=1e-3)


def test_in_a_deposition_it_waits_for_the_quench():
    # the same deposition with and without local damping: identical until settled
    base = dict(aspect_ratio=2.0, n_grains=4, dtype="float64", insertion="surface",
                drop_height=2.0, box_width_factor=4.0, chunk_steps=500, seed=3)
    runs = []
    for alpha in (0.0, 0.5):
        runner = Runner.from_simulation(prepare_deposition(Scene(**base, quench_local_damping=alpha)),
                                        chunk_steps=500)
        runner.advance(1000)
        runs.append(index(runner.state, 0))
    assert not bool(runs[1].feed.settled)
    np.testing.assert_array_equal(np.asarray(runs[0].grains.position),
                                  np.asarray(runs[1].grains.position))


@pytest.mark.parametrize("alpha", [-0.1, 1.0, 1.5])
def test_a_local_damping_outside_zero_to_one_is_refused_naming_the_field(alpha):
    with pytest.raises(ConfigError, match="quench_local_damping"):
        Scene(quench_local_damping=alpha)
