"""Contact forces on every grain: the one place where the per-contact laws of
:mod:`jaxdem.contact` and the geometry of :mod:`jaxdem.geometry` are lifted to
the whole system.

Layout is structure of arrays: neighbour pairs are ``(N, K)`` arrays of
coordinates gathered from the list, each with 4 contact slots, so ``(N, K, 4)``.
Walls are list entries like grains (infinite mass, zero velocity). The list is
full (each pair in both rows), so the force on grain i is a sum over its own
row and no scatter is needed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .contact import cohesion_share, hertz_normal_force, tangential_force
from .geometry import Body, pair_weights, segments_cross, slot_geometry
from .neighbors import all_bodies
from .state import Contacts, Grains, Model, Params


class ContactForces(NamedTuple):
    """Force on grain i at each contact slot, shape ``(N, M, 4)`` (M = K or n_w)."""

    fx: jnp.ndarray  # force on i [kg w/s^2]
    fy: jnp.ndarray
    px: jnp.ndarray  # contact point [w]
    py: jnp.ndarray
    touching: jnp.ndarray  # bool: overlap > 0 or cohesive
    overlap: jnp.ndarray  # [w], -inf where the slot is not live
    spring: jnp.ndarray  # updated tangential spring [w]
    crossing: jnp.ndarray  # (N, M) bool: core segments intersect


class SystemForces(NamedTuple):
    force: jnp.ndarray  # (N, 2) total force incl. gravity [kg w/s^2]
    torque: jnp.ndarray  # (N,) [kg w^2/s^2]
    touching: jnp.ndarray  # (N,) int32, bodies (grains and walls) in contact with i
    contacts: ContactForces  # per list entry and slot, (N, K, 4)


def _slot_forces(model: Model, params: Params, bi: Body, bj: Body, vi, vj, m_eff,
                 cohesion_force, spring, valid):
    """Forces on i from body j at the four slots (broadcast over the batch shape).

    ``vi``/``vj`` are ``(vx, vy, omega)`` tuples of the two bodies; ``m_eff`` the
    reduced mass and ``cohesion_force`` the pair's ``F_c`` (batch shaped).
    """
    g = slot_geometry(bi, bj)
    live = g.live & valid[..., None]
    reach = params.cohesion_range if model.cohesion else 0.0
    weights = pair_weights(g, reach, bi.r + bj.r)

    # relative velocity of i with respect to j at the contact point
    ex = lambda a: a[..., None]  # noqa: E731
    lix, liy = g.px - ex(bi.x), g.py - ex(bi.y)
    ljx, ljy = g.px - ex(bj.x), g.py - ex(bj.y)
    vrx = ex(vi[0]) - ex(vi[2]) * liy - (ex(vj[0]) - ex(vj[2]) * ljy)
    vry = ex(vi[1]) + ex(vi[2]) * lix - (ex(vj[1]) + ex(vj[2]) * ljx)
    v_n = vrx * g.nx + vry * g.ny
    v_t = -vrx * g.ny + vry * g.nx  # along t = (-n_y, n_x)

    m = ex(m_eff)
    gamma_n = params.gamma_n if model.damping else 0.0
    overlap = jnp.where(live, g.overlap, -jnp.inf)
    f_n = hertz_normal_force(overlap, v_n, m, params.k_n, gamma_n)
    if model.friction:
        gamma_t = params.gamma_t if model.damping else 0.0
        f_t, spring = tangential_force(spring, v_t, overlap, f_n, m, params.k_t, gamma_t,
                                       params.mu, params.dt)
    else:
        f_t = jnp.zeros_like(f_n)
    f_n = f_n * weights
    f_t = f_t * weights
    touching = overlap > 0
    if model.cohesion:
        share = cohesion_share(-overlap, live, weights, params.cohesion_range)
        f_n = f_n - share * ex(cohesion_force)
        touching = touching | (share > 0)
    fx = f_n * g.nx - f_t * g.ny
    fy = f_n * g.ny + f_t * g.nx
    crossing = segments_cross(bi, bj) & valid
    return ContactForces(fx, fy, g.px, g.py, touching, overlap, spring, crossing)


def _body_arrays(model: Model, params: Params, grains: Grains):
    """Bodies, velocities, inverse masses and cohesion flags of grains then walls."""
    dtype = grains.position.dtype
    nw = model.n_walls
    bodies = all_bodies(grains, params)
    zeros = jnp.zeros((nw,), dtype)
    vel = (jnp.concatenate([grains.velocity[:, 0], zeros]),
           jnp.concatenate([grains.velocity[:, 1], zeros]),
           jnp.concatenate([grains.angular_velocity, zeros]))
    inv_mass = jnp.concatenate([1.0 / grains.mass, zeros])  # walls: infinite mass
    mass = jnp.concatenate([grains.mass, jnp.full((nw,), jnp.inf, dtype)])
    cohesive = jnp.concatenate([jnp.ones_like(grains.mass), params.wall_cohesion.astype(dtype)])
    return bodies, vel, inv_mass, mass, cohesive


def _forces_against(model: Model, params: Params, grains: Grains, other, spring):
    """Slot forces on every grain from the bodies ``other`` (N, M) indexes (walls included)."""
    n = model.n_slots
    empty = n + model.n_walls
    bodies, vel, inv_mass, mass, cohesive = _body_arrays(model, params, grains)
    valid = (other < empty) & grains.active[:, None]
    j = jnp.minimum(other, empty - 1)
    bi = Body(*(f[:n, None] for f in bodies))
    bj = Body(*(f[j] for f in bodies))
    vi = tuple(v[:n, None] for v in vel)
    vj = tuple(v[j] for v in vel)
    m_eff = 1.0 / (inv_mass[:n, None] + inv_mass[j])
    # F_c = Bo_g g m with m the lighter body's mass (the grain's, against a wall)
    f_c = params.cohesion_acceleration * jnp.minimum(mass[:n, None], mass[j]) * cohesive[j]
    return _slot_forces(model, params, bi, bj, vi, vj, m_eff, f_c, spring, valid)


def list_forces(model: Model, params: Params, grains: Grains, contacts: Contacts) -> ContactForces:
    """Slot forces over the neighbour list (grains and walls), ``(N, K, 4)``."""
    return _forces_against(model, params, grains, contacts.neighbors, contacts.pair_spring)


def contact_forces(model: Model, params: Params, grains: Grains, contacts: Contacts):
    """Per-slot forces split into grain pairs ``(N, K, 4)`` and walls ``(N, n_w, 4)``.

    For measurements: the same physics as :func:`list_forces` (the springs of wall
    contacts are read from the list), with wall slots zeroed in ``pair`` and
    every wall listed densely in ``wall`` (wall ``w`` at index ``w``).
    """
    n, nw = model.n_slots, model.n_walls
    pair = list_forces(model, params, grains, contacts)
    is_grain = (contacts.neighbors < n)[..., None]
    pair = pair._replace(
        fx=jnp.where(is_grain, pair.fx, 0.0), fy=jnp.where(is_grain, pair.fy, 0.0),
        touching=pair.touching & is_grain, overlap=jnp.where(is_grain, pair.overlap, -jnp.inf),
        crossing=pair.crossing & is_grain[..., 0])
    walls = jnp.broadcast_to(n + jnp.arange(nw, dtype=jnp.int32), (n, nw))
    match = (contacts.neighbors[:, None, :] == walls[:, :, None]).astype(contacts.pair_spring.dtype)
    spring = jnp.einsum("iwk,iks->iws", match, contacts.pair_spring)
    wall = _forces_against(model, params, grains, walls, spring)
    return pair, wall


def _moment(c: ContactForces, x, y):
    lx, ly = c.px - x[:, None, None], c.py - y[:, None, None]
    return jnp.sum(lx * c.fy - ly * c.fx, axis=(1, 2))


def system_forces(model: Model, params: Params, grains: Grains, contacts: Contacts) -> SystemForces:
    """Total force (gravity included) and torque on every slot; zero where inactive."""
    c = list_forces(model, params, grains, contacts)
    fx = jnp.sum(c.fx, axis=(1, 2))
    fy = jnp.sum(c.fy, axis=(1, 2))
    if model.gravity:
        fy = fy - grains.mass * params.gravity
    torque = _moment(c, grains.position[:, 0], grains.position[:, 1])
    active = grains.active
    force = jnp.where(active[:, None], jnp.stack([fx, fy], axis=-1), 0.0)
    torque = jnp.where(active, torque, 0.0)
    touching = jnp.sum(jnp.any(c.touching, axis=-1), axis=1).astype(jnp.int32)
    return SystemForces(force, torque, jnp.where(active, touching, 0), c)
