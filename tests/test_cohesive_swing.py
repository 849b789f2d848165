"""A rod glued by one tip swings on its tangential springs, and the contact
dashpots hardly damp it: why a cohesive pile of the paper's grains rings.

The most energetic grain of the 40-rod d = 10, ``Bo_g = 1e4`` pile that is never
static without a quench (``benchmarks/mode_probe.py``) is a rod held only at one
tip, glued by cohesion into the notch between two other rods. It swings about
that tip at ~1,000 rad/s, exchanging energy with its neighbours for the whole run.
The swing turns the round cap about its own centre: the overlaps do not change
(no normal dashpot), and the contact points slip along the tangent only by the cap's
radius ``R`` times the turn, while the rod's centre moves ``l = a`` (the core's
half-length) times it. The tangential dashpot therefore sees ``(R / l)^2`` of the
motion's kinetic energy, and the swing decays at

    lambda_E ~ 2 gamma_t m_eff R^2 / (I_c + m a^2)      (energy, 1/s)

about 1.5 1/s for the paper's contact at d = 10 (``Q ~ 1,800``): its energy needs
``ln(1e6) / lambda_E ~ 9 s`` to fall by 1e6, ten million steps at the ~1e-6 s step
of a cohesive d = 10 pile. That is the paper's model (viscous damping at the contact
points, no rolling resistance), not a fault of the integration, and why the fast
preset adds Cundall's local damping to its cohesive quench.

The scene: one rod at 45 degrees with its lower cap in a corner of two cohesive
walls (a floor and a side wall), no gravity, resting overlaps ``delta_eq = (F_c /
k_n)^(2/3)`` at both, started turning about the cap centre. The hand model is the
linearised three-degree-of-freedom rod (cap-centre displacement and angle): Hertz
stiffness ``1.5 k_n sqrt(delta)`` along each normal, tangential stiffness ``k_t
sqrt(delta)`` on the slip ``C + R theta``, the cohesive pull constant (no stiffness),
dashpots ``m gamma`` on the same velocities. Its lowest mode gives the frequency and
the energy decay rate ``phi^T C phi / phi^T M phi``; the engine's swing is fitted with
``A exp(-lambda_E t / 2) cos(omega t + p) + c``. Measured (float64, ``dt = t_c / 20``):

    d    omega hand / engine [rad/s]   lambda_E hand / engine [1/s]
    10   2771 / 2760                   1.531 / 1.519
    3    16633 / 16603                 23.02 / 22.94
"""

import math

import numpy as np
import pytest
from scipy.linalg import eigh
from scipy.optimize import curve_fit

from jaxdem import Runner, Scene, Wall, prepare_configuration
from jaxdem.protocol.model import grain_constants
from jaxdem.run.runner import index

EVERY = 100  # steps between samples of the angle
TURN = 1e-3  # [rad] amplitude of the swing (its springs stay far below the Coulomb cap)
WALLS = [Wall((-100.0, -0.5), (100.0, -0.5), 0.5, True), Wall((-0.5, -100.0), (-0.5, 100.0), 0.5, True)]


def hand_mode(scene: Scene, params):
    """Frequency [rad/s] and energy decay rate [1/s] of the lowest mode of the
    linearised rod in the corner, and ``delta_eq`` [w]."""
    m, ic, _ = grain_constants(scene)
    k_n, k_t = float(params.k_n), float(params.k_t)
    f_c = float(params.cohesion_acceleration) * m
    delta = (f_c / k_n) ** (2.0 / 3.0)
    a, r, s = scene.half_length, scene.radius, math.sqrt(0.5)  # rod at 45 degrees
    mass = np.array([[m, 0.0, -m * a * s], [0.0, m, m * a * s], [-m * a * s, m * a * s, ic + m * a * a]])
    slip = np.outer([1.0, 0.0, r], [1.0, 0.0, r]) + np.outer([0.0, 1.0, -r], [0.0, 1.0, -r])
    normal = np.diag([1.0, 1.0, 0.0])
    stiff = 1.5 * k_n * math.sqrt(delta) * normal + k_t * math.sqrt(delta) * slip
    damp = m * float(params.gamma_n) * normal + m * float(params.gamma_t) * slip
    omega2, modes = eigh(stiff, mass)
    phi = modes[:, 0]
    return math.sqrt(omega2[0]), float(phi @ damp @ phi / (phi @ mass @ phi)), delta


def swing(scene: Scene, duration: float):
    """Times [s] and angles [rad] of the rod swinging in the corner; the hand model."""
    probe = prepare_configuration(scene, [[10.0, 10.0]], [0.0], gravity=False, extent=40.0)
    omega, lam, delta = hand_mode(scene, probe.params)
    a, r = scene.half_length, scene.radius
    u = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    centre = np.array([r - delta, r - delta]) + a * u
    spin = TURN * omega  # turning about the cap centre: v = spin x (a u)
    velocity = spin * a * np.array([-u[1], u[0]]) * scene.width  # [m/s]
    sim = prepare_configuration(scene, [centre], [math.pi / 4], velocity=[velocity],
                                angular_velocity=[spin], walls=WALLS, gravity=False, extent=40.0)
    runner = Runner.from_simulation(sim, chunk_steps=EVERY)
    dt = float(np.asarray(runner.params.dt)[0])
    angles = []
    for _ in range(int(duration / dt) // EVERY):
        runner.advance(EVERY)
        angles.append(float(index(runner.state, 0).grains.angle[0]) - math.pi / 4)
    times = dt * EVERY * np.arange(1, len(angles) + 1)
    return times, np.array(angles), (omega, lam)


def _damped(t, amp, lam, omega, phase, offset):
    return amp * np.exp(-0.5 * lam * t) * np.cos(omega * t + phase) + offset


@pytest.mark.parametrize("aspect_ratio, duration", [(10.0, 0.03), (3.0, 0.006)])
def test_a_rod_glued_by_its_tip_swings_at_the_hand_frequency_and_decay(aspect_ratio, duration):
    """13 and 16 periods of the swing."""
    scene = Scene(dtype="float64", aspect_ratio=aspect_ratio, bond_number=1e4)
    times, angles, (omega, lam) = swing(scene, duration)
    guess = (TURN, lam, omega, -0.5 * math.pi, 0.0)
    fit, _ = curve_fit(_damped, times, angles, p0=guess)
    amp, lam_fit, omega_fit = abs(fit[0]), fit[1], fit[2]
    print(f"\n[measured] d = {aspect_ratio:g}: omega hand {omega:.0f}, engine {omega_fit:.0f} rad/s; "
          f"lambda_E hand {lam:.3f}, engine {lam_fit:.3f} 1/s (Q = {omega / lam:.0f}); "
          f"amplitude {amp:.2e} rad")
    assert abs(omega_fit / omega - 1.0) < 0.01
    assert abs(lam_fit / lam - 1.0) < 0.05
