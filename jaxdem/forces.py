"""Contact forces on every grain: the one place where the per-contact laws of
:mod:`jaxdem.contact` and the geometry of :mod:`jaxdem.geometry` are lifted to
the whole system.

Layout is structure of arrays: neighbour pairs are ``(N, K)`` arrays of
coordinates gathered from the list, each with 4 contact slots, so ``(N, K, 4)``;
walls are ``(N, n_w, 4)``. The list is full (each pair in both rows), so the
force on grain i is a sum over its own row and no scatter is needed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .contact import cohesion_share, hertz_normal_force, tangential_force
from .geometry import Body, pair_weights, segments_cross, slot_geometry
from .neighbors import grain_bodies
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
    pair: ContactForces
    wall: ContactForces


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


def contact_forces(model: Model, params: Params, grains: Grains, contacts: Contacts):
    """Per-slot forces from neighbours and walls, with updated springs."""
    n = model.n_slots
    bodies = grain_bodies(grains)
    vel = (grains.velocity[:, 0], grains.velocity[:, 1], grains.angular_velocity)
    mass = grains.mass

    nbr = contacts.neighbors
    valid = (nbr < n) & grains.active[:, None]
    j = jnp.minimum(nbr, n - 1)
    bi = Body(*(f[:, None] for f in bodies))
    bj = Body(*(f[j] for f in bodies))
    vi = tuple(v[:, None] for v in vel)
    vj = tuple(v[j] for v in vel)
    mi, mj = mass[:, None], mass[j]
    m_eff = mi * mj / (mi + mj)
    # F_c = Bo_g g m_pair with m_pair = 2 m_eff (= m for equal grains)
    f_c = params.cohesion_acceleration * 2.0 * m_eff
    pair = _slot_forces(model, params, bi, bj, vi, vj, m_eff, f_c,
                        contacts.pair_spring, valid)

    bw = Body(params.wall_x[None, :], params.wall_y[None, :], params.wall_ux[None, :],
              params.wall_uy[None, :], params.wall_a[None, :], params.wall_r[None, :])
    zero = jnp.zeros((1, model.n_walls), grains.velocity.dtype)
    m_wall = jnp.broadcast_to(mi, (n, model.n_walls))
    f_cw = params.cohesion_acceleration * m_wall * params.wall_cohesion[None, :]
    valid_w = jnp.broadcast_to(grains.active[:, None], (n, model.n_walls))
    wall = _slot_forces(model, params, bi, bw, vi, (zero, zero, zero), m_wall, f_cw,
                        contacts.wall_spring, valid_w)
    return pair, wall


def _moment(c: ContactForces, x, y):
    lx, ly = c.px - x[:, None, None], c.py - y[:, None, None]
    return jnp.sum(lx * c.fy - ly * c.fx, axis=(1, 2))


def system_forces(model: Model, params: Params, grains: Grains, contacts: Contacts) -> SystemForces:
    """Total force (gravity included) and torque on every slot; zero where inactive."""
    pair, wall = contact_forces(model, params, grains, contacts)
    fx = jnp.sum(pair.fx, axis=(1, 2)) + jnp.sum(wall.fx, axis=(1, 2))
    fy = jnp.sum(pair.fy, axis=(1, 2)) + jnp.sum(wall.fy, axis=(1, 2))
    if model.gravity:
        fy = fy - grains.mass * params.gravity
    x, y = grains.position[:, 0], grains.position[:, 1]
    torque = _moment(pair, x, y) + _moment(wall, x, y)
    active = grains.active
    force = jnp.where(active[:, None], jnp.stack([fx, fy], axis=-1), 0.0)
    torque = jnp.where(active, torque, 0.0)
    return SystemForces(force, torque, pair, wall)
