"""Time integrators (jaxdem.engine.integrators): the Gear predictor-corrector passes the
same physics tests as velocity Verlet, and both reach their order of accuracy on
a smooth problem against scipy's solve_ivp (float64)."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxdem import Runner, Scene, Wall, prepare_configuration
from jaxdem.run.runner import index

import test_contact_physics as phys  # shared helpers (same directory)

GEAR = "gear"


@pytest.mark.parametrize("orientation", ["end", "side"])
def test_gear_elastic_restitution_is_one(orientation):
    e_sim, _, _ = phys.collide(phys.ELASTIC.replace(integrator=GEAR), orientation)
    print(f"\n[measured] Gear elastic {orientation}-on restitution {e_sim:.8f}")
    assert abs(e_sim - 1.0) < 1e-3, e_sim


@pytest.mark.parametrize("orientation", ["end", "side"])
def test_gear_damped_restitution_matches_1d_hertz_dashpot(orientation):
    """Same references as the Verlet test (one contact end-on, two in parallel side-on)."""
    e_sim, e_ref, _ = phys.collide(phys.DAMPED.replace(integrator=GEAR), orientation)
    print(f"\n[measured] Gear damped {orientation}-on restitution {e_sim:.6f}, reference {e_ref:.6f}")
    assert e_sim == pytest.approx(e_ref, rel=1e-2), (e_sim, e_ref)


GAS_STEPS = 20_000


@pytest.mark.slow
def test_gear_elastic_gas_conserves_energy():
    """The elastic gas of the Verlet test, 2e4 steps (Gear is not symplectic: its
    drift grows with time, so it is checked over the shorter horizon)."""
    scene = phys.GAS.replace(integrator=GEAR)
    pos, angle, vel, omega, walls, t_c = phys.gas(scene)
    sim = prepare_configuration(scene, pos, angle, velocity=vel, angular_velocity=omega, walls=walls,
                                gravity=False, dt=t_c / 50, extent=32.0)
    e0 = phys.energy(sim.model, sim.params, sim.state)
    r, states = phys.advance(sim, GAS_STEPS, every=GAS_STEPS // 2, chunk=2000)
    e = [phys.energy(r.model, index(r.params, 0), s) for s in states]
    drift = max(abs(x - e0) / e0 for x in e)
    print(f"\n[measured] elastic gas (Gear, {GAS_STEPS} steps): relative energy drift {drift:.2e}")
    assert drift < 1e-4, drift


# ------------------------------------------------------------------ order of accuracy
SMOOTH = Scene(dtype="float64", aspect_ratio=1.0, gamma_t=0.0, mu=0.0)  # a disk, no damping
K = SMOOTH.k_n * math.sqrt(SMOOTH.width)
G = SMOOTH.gravity / SMOOTH.width
CHUNK = 20


def disk_on_wall():
    """A disk on a wall (inner face y = -1/2) pressed 1.5 x its resting overlap and let
    go: it bounces on the Hertz spring without ever leaving it (a smooth problem).
    The centre sits near y = 0, where float64 resolves the overlap to ~1e-22 w."""
    m = SMOOTH.density * SMOOTH.width**2 * math.pi / 4
    d_eq = (m * G / K) ** (2.0 / 3.0)
    d0 = 1.5 * d_eq
    period = 2 * math.pi / math.sqrt(1.5 * K * math.sqrt(d_eq) / m)
    return m, d0, period


def reference_overlap(m, d0, t_end):
    def rhs(t, y):
        d, v = y  # overlap and its rate
        return [v, (m * G - K * max(d, 0.0) ** 1.5) / m]

    sol = solve_ivp(rhs, (0.0, t_end), [d0, 0.0], method="DOP853", rtol=1e-13, atol=1e-22)
    assert sol.success and np.min(sol.y[0]) > 0.1 * d0  # never loses contact
    return sol.y[0, -1]


def final_overlap_error(integrator, per_period, periods=2):
    m, d0, period = disk_on_wall()
    dt = period / per_period
    n = per_period * periods
    scene = SMOOTH.replace(integrator=integrator)
    wall = Wall((-50.0, -1.0), (50.0, -1.0))
    sim = prepare_configuration(scene, [[0.0, -d0]], [0.0], walls=[wall], dt=dt, extent=4.0)
    r = Runner.from_simulation(sim, chunk_steps=CHUNK)
    r.advance(n)
    d_sim = -float(index(r.state, 0).grains.position[0, 1])
    return abs(d_sim - reference_overlap(m, d0, n * dt)) / d0


@pytest.mark.parametrize("integrator,order", [("verlet", 2.0), (GEAR, 5.0)])
def test_order_of_accuracy_on_a_smooth_hertz_oscillation(integrator, order):
    """Global error of the overlap after two periods, halving dt three times: the
    observed order is at least ``order`` (Verlet 2; Gear 5, measured ~6.5 over whole
    periods, once its higher derivatives start from the forces, not from zero)."""
    steps = [20, 40, 80, 160]
    err = np.array([final_overlap_error(integrator, s) for s in steps])
    observed = np.log2(err[:-1] / err[1:])
    print(f"\n[measured] {integrator}: errors {err}, observed orders {observed}")
    assert np.all(err[1:] < err[:-1]), err
    assert np.min(observed) > order - 0.3, (err, observed)


def test_gear_start_sets_higher_derivatives_from_the_forces():
    """At the top of the bounce (v = 0) the third derivative vanishes and the fourth is
    ``-(1.5 k / m) sqrt(delta) delta''``: the start-up estimate matches it to O(dt^2)."""
    m, d0, period = disk_on_wall()
    dt = period / 40
    wall = Wall((-50.0, -1.0), (50.0, -1.0))
    sim = prepare_configuration(SMOOTH.replace(integrator=GEAR), [[0.0, -d0]], [0.0], walls=[wall],
                                dt=dt, extent=4.0)
    h = np.asarray(sim.state.grains.higher)[0]
    acc_d = G - K / m * d0**1.5  # overlap acceleration
    d4 = -(1.5 * K / m) * math.sqrt(d0) * acc_d
    np.testing.assert_allclose(h[0], 0.0, atol=1e-6 * abs(d4) * dt**4 / 24)
    np.testing.assert_allclose(h[1, 1], -d4 * dt**4 / 24, rtol=2e-2)  # y = -delta
    assert np.all(h[2] == 0.0)


def test_gear_is_more_accurate_than_verlet_at_equal_step():
    assert final_overlap_error(GEAR, 40) < 0.1 * final_overlap_error("verlet", 40)
