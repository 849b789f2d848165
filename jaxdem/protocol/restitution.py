"""Restitution coefficients of a scene's contact, measured by the engine.

Two-body impacts without gravity, integrated by the engine itself (the scene's
force law, integrator and precision) at a time step fine enough to resolve the
contact (``steps_per_contact``), or at the protocol's own step
(``steps_per_contact = scene.dt_fraction``) to see what the deposition sees.

- ``"grain"``: two equal rods on one axis, tips approaching head on: one contact
  point on both axes, so the impact is central and nothing turns; with an
  incidence angle the rods also slide past each other (``v_t = v_n tan(angle)``).
- ``"wall"``: a rod standing on its tip, falling onto a flat wall (the box's
  bottom); central for a normal impact, oblique with an incidence angle.

Normal restitution ``e_n = -u_n' / u_n`` and tangential restitution
``e_t = -u_t' / u_t`` of the relative velocity ``u`` of the two surfaces at the
contact point (translation plus rotation), before and after the impact. With
this sign ``e_t = -1`` is a frictionless impact (the tangential velocity is kept)
and ``e_t = +1`` a perfectly rough one (reversed); a Coulomb slide gives values
in between.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .model import Wall, grain_constants, prepare_configuration
from ..run.runner import Runner, index
from .scene import ConfigError, Scene

TARGETS = ("grain", "wall")


class Restitution(NamedTuple):
    normal: float  # e_n
    tangential: float  # e_t (NaN for a normal impact)
    contact_time: float  # time the surfaces spent in contact [s]
    dt: float  # step used [s]


def hertz_time(scene: Scene, speed: float, target: str = "grain") -> float:
    """Hertz contact time [s] of a central impact at ``speed`` [m/s] (no damping)."""
    mass, _, _ = grain_constants(scene)
    m_eff = 0.5 * mass if target == "grain" else mass
    k = scene.k_n * math.sqrt(scene.width)
    v = speed / scene.width
    return 2.94 * (1.25 * m_eff / k) ** 0.4 * v**-0.2


def _setup(scene: Scene, speed: float, target: str, incidence: float, gap: float):
    """Positions, angles, velocities [m/s] and walls of the impact, contact normal +y."""
    a, r = scene.half_length, scene.radius
    vn, vt = speed, speed * math.tan(incidence)
    if target == "grain":
        # rods along y (angle pi/2), tips facing, approaching along y
        reach = a + r + 0.5 * gap
        pos = [[0.0, -reach], [0.0, reach]]
        vel = [[0.5 * vt, 0.5 * vn], [-0.5 * vt, -0.5 * vn]]
        return pos, [0.5 * math.pi] * 2, vel, []
    # a standing rod above a floor whose inner face is y = 0
    pos = [[0.0, a + r + gap]]
    return pos, [0.5 * math.pi], [[-vt, -vn]], [Wall((-1e3, -0.5), (1e3, -0.5))]


def _contact_velocity(g, target: str) -> np.ndarray:
    """Relative velocity (x, y) of the upper surface against the lower at the contact [w/s]."""
    v = np.asarray(g.velocity, float)
    om = np.asarray(g.angular_velocity, float)
    c, s = np.cos(np.asarray(g.angle)), np.sin(np.asarray(g.angle))
    reach = np.asarray(g.half_length) + np.asarray(g.radius)
    if target == "grain":
        # contact at the lower tip of grain 1 and the upper tip of grain 0
        arm1 = -reach[1] * np.array([c[1], s[1]])
        arm0 = reach[0] * np.array([c[0], s[0]])
        u1 = v[1] + om[1] * np.array([-arm1[1], arm1[0]])
        u0 = v[0] + om[0] * np.array([-arm0[1], arm0[0]])
        return u1 - u0
    arm = -reach[0] * np.array([c[0], s[0]])
    return v[0] + om[0] * np.array([-arm[1], arm[0]])


def _gap(g, target: str) -> float:
    p = np.asarray(g.position, float)
    s = np.sin(np.asarray(g.angle, float))
    reach = np.asarray(g.half_length) + np.asarray(g.radius)
    if target == "grain":
        return float((p[1, 1] - reach[1] * abs(s[1])) - (p[0, 1] + reach[0] * abs(s[0])))
    return float(p[0, 1] - reach[0] * abs(s[0]))


def restitution(scene: Scene, speed: float, target: str = "grain", incidence: float = 0.0,
                steps_per_contact: float = 200.0) -> Restitution:
    """Measure ``e_n`` (and ``e_t`` when ``incidence > 0``) of one impact.

    Args:
        scene: contact law, material, integrator and dtype (box and feed unused;
            cohesion acts if ``bond_number > 0``: the grains may then stick, and
            ``e_n`` is 0).
        speed: normal approach speed [m/s] of the two surfaces.
        target: ``"grain"`` (rod on rod, tip to tip) or ``"wall"`` (rod onto the floor).
        incidence: angle of the approach from the normal [rad], ``0 <= angle < pi/2``.
        steps_per_contact: ``dt`` = Hertz contact time at ``speed`` / this.
    """
    if target not in TARGETS:
        raise ConfigError(f"target: expected one of {TARGETS}, got {target!r}")
    if not speed > 0:
        raise ConfigError(f"speed: must be > 0 m/s, got {speed!r}")
    if not 0.0 <= incidence < 0.5 * math.pi:
        raise ConfigError(f"incidence: must be in [0, pi/2), got {incidence!r}")
    t_c = hertz_time(scene, speed, target)
    dt = t_c / steps_per_contact
    v = speed / scene.width  # [w/s]
    gap = 0.05 * v * t_c  # starts just apart: a twentieth of a contact time of flight
    pos, angle, vel, walls = _setup(scene, speed, target, incidence, gap)
    sim = prepare_configuration(scene, pos, angle, velocity=vel, walls=walls, gravity=False,
                                dt=dt, extent=4.0 * (scene.half_length + 1.0))
    before = _contact_velocity(index(sim.state, 0).grains if _batched(sim) else sim.state.grains,
                               target)
    chunk = max(1, int(math.ceil(0.05 * steps_per_contact)))
    runner = Runner.from_simulation(sim, chunk_steps=chunk)
    touched, steps_in_contact, limit = False, 0, int(40 * steps_per_contact)
    while runner.steps[0] < limit:
        runner.advance(chunk)
        g = index(runner.state, 0).grains
        apart = _gap(g, target) > 0.0
        if not apart:
            touched = True
            steps_in_contact += chunk
        elif touched:
            break
    else:
        raise RuntimeError(f"restitution: the impact at {speed} m/s did not end within "
                           f"{limit} steps (grains stuck?)")
    after = _contact_velocity(g, target)
    e_n = -after[1] / before[1]
    e_t = -after[0] / before[0] if incidence > 0 else float("nan")
    return Restitution(float(e_n), float(e_t), steps_in_contact * dt, dt)


def _batched(sim) -> bool:
    return np.ndim(sim.state.step) > 0
