"""The three calibration set-ups: a scene, initial grains, a horizon, an observable.

1. ``restitution_experiment``: two rods colliding end to end (head on, no
   rotation); observable ``e = v_sep / v_app`` of the normal relative velocity
   after the contact has opened; fitted: ``gamma_n`` [1/s].
2. ``friction_experiment``: a rod resting on the bottom wall, pushed along
   it; observable: the distance it slides [w]; fitted: ``mu``.
3. ``packing_experiment``: loose random configurations (one per seed, a
   ``vmap`` batch) settling under gravity in the box; observable: the
   centre-of-mass volume fraction ``phi_cm = sum A / (W 2 <y>)`` (a uniform
   column of height ``H`` has its mean centre height at ``H / 2``), a smooth
   proxy of the bulk volume fraction; fitted: ``Bo_g`` or ``mu``. Not the fed
   deposition: its horizon (tens of thousands of steps) is too long to
   differentiate on a CPU.

Contacts are softened (``k_n`` 1e2, 1 for the packing) so that horizons are a
few hundred to ten thousand steps: calibration demonstrations, not paper runs.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..engine.geometry import Body, segment_distance
from ..protocol.model import Simulation, Wall, box_walls, grain_constants, prepare_configuration
from ..protocol.scene import ConfigError, Scene
from .fit import Experiment

RESTITUTION_SCENE = Scene(aspect_ratio=2.0, k_n=1e2, dtype="float64")
# d = 5: the friction torque cannot lift the rod's rear end below mu = 2 a / R = 8;
# gamma_t = 1e3 damps the tangential spring's ringing after the stop (gamma_t =
# 100 leaves a few per cent of elastic oscillation in the rest position)
# without yet making the stop viscous (larger gamma_t: the distance stops being
# monotone in mu)
FRICTION_SCENE = Scene(aspect_ratio=5.0, k_n=1e2, gamma_t=1e3, mu=0.5, dtype="float64")
# k_n softened to 1 N/m^1.5 (largest overlaps about 2 % of w) so that the
# settling fits a few thousand steps
# Bo_g = 10: cohesion is traced (static); its value is the calibrated leaf.
# neighbor_capacity fixed: the list is sized for the settled packing, not from the
# loose start, and every seed of the batch needs the same static capacity
PACKING_SCENE = Scene(aspect_ratio=2.0, k_n=1.0, box_width_factor=8.0, mu=0.5, skin=0.4,
                      bond_number=10.0, neighbor_capacity=10, dtype="float32")


# ---- experiment 1: restitution of a head-on collision --------------------------------


def _restitution_observable(params, initial, final):
    """``e`` from the normal relative velocity before and after; valid once the contact opened."""
    g0, g1 = initial.grains, final.grains
    d = g0.position[1] - g0.position[0]
    n = d / jnp.sqrt(jnp.sum(d * d))
    approach = -jnp.dot(g0.velocity[1] - g0.velocity[0], n)
    separation = jnp.dot(g1.velocity[1] - g1.velocity[0], n)
    body = lambda i: Body(g1.position[i, 0], g1.position[i, 1], jnp.cos(g1.angle[i]),  # noqa: E731
                          jnp.sin(g1.angle[i]), g1.half_length[i], g1.radius[i])
    gap = segment_distance(body(0), body(1)) - g1.radius[0] - g1.radius[1]
    return separation / approach, (gap > 0) & (separation > 0)


def restitution_experiment(scene: Scene = RESTITUTION_SCENE, impact_speed: float = 0.05,
                           steps_per_contact: int = 50, horizon: float = 2.0,
                           checkpoint_every=None) -> Experiment:
    """Two equal rods on one axis, tips exactly touching, approaching head on.

    Args:
        impact_speed: relative approach speed [m/s] (each rod moves at half of it).
        steps_per_contact: ``dt`` = undamped Hertz contact time / this.
        horizon: integrated time in contact times (the contact must have opened).
    """
    mass, _, _ = grain_constants(scene)
    k = scene.k_n * math.sqrt(scene.width)
    v = impact_speed / scene.width  # [w/s]
    m_eff = 0.5 * mass  # central impact along the axes: no rotation
    t_c = 2.94 * (1.25 * m_eff / k) ** 0.4 * v**-0.2
    dt = t_c / steps_per_contact
    reach = scene.half_length + scene.radius
    half = 0.5 * impact_speed
    sim = prepare_configuration(scene, [[-reach, 1.0], [reach, 1.0]], [0.0, 0.0],
                                velocity=[[half, 0.0], [-half, 0.0]], gravity=False, dt=dt)
    n = int(math.ceil(horizon * steps_per_contact))
    info = dict(impact_speed_m_s=impact_speed, contact_time_s=t_c, dt_s=dt, n_steps=n,
                setup="two rods on one axis, tips touching at t = 0, no gravity, no walls")
    return Experiment("restitution", "gamma_n", scene, sim, n, _restitution_observable,
                      checkpoint_every=checkpoint_every, info=info)


# ---- experiment 2: sliding distance of a pushed rod ----------------------------------


def _sliding_observable(params, initial, final):
    """Distance slid along x [w]; valid once the rod is at rest (speed < 1 % of the push)."""
    distance = final.grains.position[0, 0] - initial.grains.position[0, 0]
    v0 = jnp.sqrt(jnp.sum(initial.grains.velocity[0] ** 2))
    at_rest = jnp.sqrt(jnp.sum(final.grains.velocity[0] ** 2)) < 1e-2 * v0
    return distance, at_rest


def friction_experiment(scene: Scene = FRICTION_SCENE, push_speed: float = 0.02,
                        mu_min: float = 0.15, steps_per_period: int = 20,
                        horizon: float = 1.6, checkpoint_every=None) -> Experiment:
    """A rod lying on the bottom wall at its equilibrium overlap, pushed along it.

    The Coulomb estimate of the distance is ``v0^2 / (2 mu g)``.

    Args:
        push_speed: initial speed along the wall [m/s].
        mu_min: smallest friction coefficient for which the rod must have
            stopped within the horizon.
        steps_per_period: ``dt`` = normal oscillation period on the wall / this.
        horizon: integrated time in stopping times at ``mu_min``.
    """
    mass, _, _ = grain_constants(scene)
    k = scene.k_n * math.sqrt(scene.width)
    g = scene.gravity / scene.width
    supports = 2 if scene.half_length > 0 else 1
    overlap = (mass * g / (supports * k)) ** (2.0 / 3.0)
    period = 2.0 * math.pi * math.sqrt((mass / supports) / (1.5 * k * math.sqrt(overlap)))
    dt = period / steps_per_period
    v0 = push_speed / scene.width
    n = int(math.ceil(horizon * v0 / (mu_min * g) / dt))
    # the list must outlast the longest slide: endpoints move less than skin / 2
    scene = scene.replace(skin=max(scene.skin, 3.0 * v0**2 / (2.0 * mu_min * g)))
    reach = 50.0 + scene.half_length
    wall = Wall((-reach, -0.5), (reach, -0.5), 0.5, scene.wall_cohesion)
    sim = prepare_configuration(scene, [[0.0, scene.radius - overlap]], [0.0],
                                velocity=[[push_speed, 0.0]], walls=[wall], gravity=True, dt=dt)
    info = dict(push_speed_m_s=push_speed, rest_overlap_w=overlap, dt_s=dt, n_steps=n,
                coulomb_distance_at_mu_0_5_w=v0**2 / (2 * 0.5 * g), skin_w=scene.skin,
                setup="one rod at its equilibrium overlap on the bottom wall, pushed along it")
    return Experiment("friction", "mu", scene, sim, n, _sliding_observable,
                      checkpoint_every=checkpoint_every, info=info)


# ---- experiment 3: volume fraction of a settled loose configuration -------------------


def _segment_gaps(x, y, c, s, a, others):
    """Core-to-core distance from one segment to many (numpy; host-side placement)."""
    ox, oy, oc, os_, oa = others

    def point_segment(px, py, qx, qy, uc, us, ua):
        t = np.clip((px - qx) * uc + (py - qy) * us, -ua, ua)
        return np.hypot(px - qx - t * uc, py - qy - t * us)

    d = np.minimum.reduce([
        point_segment(x - a * c, y - a * s, ox, oy, oc, os_, oa),
        point_segment(x + a * c, y + a * s, ox, oy, oc, os_, oa),
        point_segment(ox - oa * oc, oy - oa * os_, x, y, c, s, a),
        point_segment(ox + oa * oc, oy + oa * os_, x, y, c, s, a)])
    # properly crossing cores
    side = lambda qx, qy, uc, us, px, py: uc * (py - qy) - us * (px - qx)  # noqa: E731
    s1 = (side(x, y, c, s, ox - oa * oc, oy - oa * os_)
          * side(x, y, c, s, ox + oa * oc, oy + oa * os_))
    s2 = side(ox, oy, oc, os_, x - a * c, y - a * s) * side(ox, oy, oc, os_, x + a * c, y + a * s)
    return np.where((s1 < 0) & (s2 < 0), 0.0, d)


def loose_configuration(scene: Scene, n_grains: int, volume_fraction: float, seed: int,
                        clearance: float = 0.05, max_tries: int = 200000):
    """Random sequential placement of ``n_grains`` rods with uniform orientations in
    [0, pi) in the box, filling a height that gives ``volume_fraction``.

    Returns ``(position (N, 2) [w], angle (N,), height [w])``.
    """
    rng = np.random.default_rng(seed)
    a, r, width = scene.half_length, scene.radius, scene.box_width
    height = n_grains * scene.grain_area / (width * volume_fraction)
    pos, ang = np.zeros((n_grains, 2)), np.zeros(n_grains)
    placed, tries = 0, 0
    while placed < n_grains:
        tries += 1
        if tries > max_tries:
            raise ConfigError(f"volume_fraction: cannot place {n_grains} grains loosely at "
                              f"{volume_fraction} (placed {placed})")
        th = rng.uniform(0.0, math.pi)
        c, s = math.cos(th), math.sin(th)
        rx, ry = a * abs(c) + r + clearance, a * abs(s) + r + clearance
        x, y = rng.uniform(rx, width - rx), rng.uniform(ry, height - ry + 2 * clearance)
        if placed:
            o = (pos[:placed, 0], pos[:placed, 1], np.cos(ang[:placed]), np.sin(ang[:placed]),
                 np.full(placed, a))
            if np.any(_segment_gaps(x, y, c, s, a, o) < 2 * r + clearance):
                continue
        pos[placed], ang[placed] = (x, y), th
        placed += 1
    return pos, ang, height


def proxy_volume_fraction(params, initial, final):
    """Centre-of-mass volume fraction ``sum A / (W 2 <y>)`` (differentiable proxy)."""
    g = final.grains
    active = g.active
    area = jnp.sum(jnp.where(active, 4.0 * g.half_length * g.radius + jnp.pi * g.radius**2, 0.0))
    mean_y = jnp.sum(jnp.where(active, g.position[:, 1], 0.0)) / jnp.sum(active)
    return area / (params.box_width * 2.0 * mean_y), jnp.asarray(True)


def packing_experiment(scene: Scene = PACKING_SCENE, parameter: str = "bond_number",
                       n_grains: int = 48, seeds=(0, 1, 2, 3),
                       initial_fraction: float = 0.4, horizon: float = 1.5,
                       steps_per_contact: float = 15.0, rebuild_every: int = 20,
                       checkpoint_every="sqrt") -> Experiment:
    """Loose random configurations (one per seed) settling under gravity in the box.

    Args:
        parameter: ``"bond_number"`` (``Bo_g``; the scene must have ``Bo_g > 0``
            so that cohesion is traced) or ``"mu"``.
        n_grains: grains per configuration.
        seeds: one configuration per seed, run as a batch with ``vmap``.
        initial_fraction: volume fraction of the loose start.
        horizon: integrated time in free-fall times of the initial height.
        steps_per_contact: ``dt`` = Hertz contact time at the largest impact speed / this.
        rebuild_every: neighbour rebuild period [steps] (out of the gradient).
    """
    mass, _, reduced = grain_constants(scene)
    k = scene.k_n * math.sqrt(scene.width)
    g = scene.gravity / scene.width
    sims, heights = [], []
    for seed in seeds:
        pos, ang, height = loose_configuration(scene, n_grains, initial_fraction, seed)
        heights.append(height)
        v = math.sqrt(2.0 * g * height)
        t_c = 2.94 * (1.25 * 0.5 * reduced / k) ** 0.4 * v**-0.2
        dt = t_c / steps_per_contact
        top = height + scene.aspect_ratio + 2.0
        sims.append(prepare_configuration(scene.replace(seed=seed), pos, ang,
                                          walls=box_walls(scene, top), gravity=True, dt=dt,
                                          extent=top))
    stack = lambda *x: jnp.stack(x)  # noqa: E731
    state = jax.tree_util.tree_map(stack, *[s.state for s in sims])
    fall = math.sqrt(2.0 * max(heights) / g)
    n = int(math.ceil(horizon * fall / dt))
    n = 20 * rebuild_every * int(math.ceil(n / (20 * rebuild_every)))  # 20 study segments
    info = dict(n_grains=n_grains, seeds=list(seeds), initial_fraction=initial_fraction,
                initial_height_w=max(heights), dt_s=dt, n_steps=n, rebuild_every=rebuild_every,
                proxy="phi_cm = sum A / (W * 2 <y>), centre-of-mass height proxy",
                setup="random sequential placement, uniform orientations, settling under "
                      "gravity in the box (bottom and side walls)")
    if parameter == "bond_number":
        if scene.bond_number <= 0:
            raise ConfigError("bond_number: the packing scene needs Bo_g > 0 to fit Bo_g")
        leaf, scale, label = "cohesion_acceleration", g, "Bo_g"
    elif parameter == "mu":
        leaf, scale, label = "mu", 1.0, "mu"
    else:
        raise ConfigError(f"parameter: must be 'bond_number' or 'mu', got {parameter!r}")
    return Experiment("packing", leaf, scene, Simulation(sims[0].model, sims[0].params, state),
                      n, proxy_volume_fraction, batched=True, checkpoint_every=checkpoint_every,
                      rebuild_every=rebuild_every, info=info, scale=scale, label=label)
