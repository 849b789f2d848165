"""Contact forces on every grain: the one place where the per-contact laws of
:mod:`jaxdem.engine.contact` and the geometry of :mod:`jaxdem.engine.geometry` are lifted to
the whole system.

Layout is structure of arrays: neighbour pairs are ``(N, K)`` arrays of
coordinates gathered from the list, each with 4 contact slots, so ``(N, K, 4)``.
Walls are list entries like grains (infinite mass, zero velocity). The list is
a half list: a grain pair ``(i, j)`` sits once, in row ``i < j``, with one
record of contact history. Its force is computed once and applied as ``+F`` on
``i`` and ``-F`` on ``j`` at the same contact point, so momentum and angular
momentum are conserved to round-off whatever the contact's slots do.

The step evaluates only the occupied entries, gathered into a flat batch of
shape ``(P,)`` (:mod:`jaxdem.engine.pairs`); the measurements take the whole list.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp

from .contact import (cohesion_fraction, cohesion_potential, hertz_normal_force, pair_gap,
                      resting_force, tangential_force)
from .fusion import stored
from .geometry import N_SLOTS, Body, pair_weights, segments_cross, slot_geometry
from .neighbors import all_bodies
from .pairs import Entries, gather_mirrored, whole_list  # noqa: F401 (gather_mirrored: re-export)
from .state import Contacts, Grains, Model, Params

_FAR_GAP = 1e3  # [w] gap given to masked slots (finite: no inf - inf in the pair gap)


class CohesionTerms(NamedTuple):
    """What the conservative cohesion switch needs per list entry, shape ``(N, M)``."""

    energy: jnp.ndarray  # cohesive potential energy of the pair [kg w^2/s^2] (<= 0)
    force: jnp.ndarray  # F_c of the pair [kg w/s^2], 0 where not cohesive
    load: jnp.ndarray  # (N, M, 4): cohesive force on i (x, y), torque on i, torque on j
    nx: jnp.ndarray  # normal (j towards i) of the slot with the largest share
    ny: jnp.ndarray
    px: jnp.ndarray  # its contact point [w]
    py: jnp.ndarray


class ContactForces(NamedTuple):
    """Force on grain i (the row's grain) at each contact slot, shape ``(N, M, 4)``
    (or ``(P, 4)`` over the step's flat entries: then ``mirror`` is the list's table).

    The partner feels ``-F`` at the same point. ``partner`` is the partner's grain
    index (``N`` for walls and empty entries: nothing is applied to them);
    ``mirror`` lists for each grain the flat entries ``i * M + m`` naming it.
    """

    fx: jnp.ndarray  # force on i [kg w/s^2]
    fy: jnp.ndarray
    px: jnp.ndarray  # contact point [w]
    py: jnp.ndarray
    touching: jnp.ndarray  # bool: overlap > 0 or cohesive
    overlap: jnp.ndarray  # [w], -inf where the slot is not live
    spring: jnp.ndarray  # updated tangential spring [w]
    crossing: jnp.ndarray  # (N, M) bool: core segments intersect
    partner: jnp.ndarray  # (N, M) int32 grain index of the partner, N for walls / empty
    mirror: jnp.ndarray  # (N, M) int32 flat entries naming the grain, N M where empty
    cohesion: Optional[CohesionTerms] = None  # None when the model has no cohesion
    static_fx: Optional[jnp.ndarray] = None  # force on i without the dashpots (contact.resting_force)
    static_fy: Optional[jnp.ndarray] = None


class SystemForces(NamedTuple):
    force: jnp.ndarray  # (N, 2) total force incl. gravity [kg w/s^2]
    torque: jnp.ndarray  # (N,) [kg w^2/s^2]
    touching: jnp.ndarray  # (N,) int32, bodies (grains and walls) in contact with i
    contacts: ContactForces  # per evaluated entry and slot: (N, K, 4) or (P, 4)
    deepest: jnp.ndarray  # (N,) largest overlap over the grain's row [w], -inf if none
    crossing: jnp.ndarray  # (N,) bool: some entry of the grain's row has crossing cores
    static_force: jnp.ndarray  # (N, 2) the force without the dashpots, gravity incl.


def _inherit_springs(spring, touching, g, lobe_length):
    """A slot that starts touching takes the spring of the slot it replaces.

    As a rod slides along a rod through the aligned position, or a vertex-vertex
    contact becomes vertex-edge, the contact passes from a vertex of one body
    (slot 0/1) to a vertex of the other (slot 2/3) at the same point. A slot
    with no history that touches now inherits the spring of the nearest slot of
    the other group that has one, if their contact points lie within
    ``lobe_length / 2`` (the same overlap lobe).
    """
    limit2 = 0.25 * lobe_length * lobe_length
    # squared distances of the four cross pairs (k in 0, 1 against m in 2, 3)
    d2 = {(k, m): (g.px[..., k] - g.px[..., m]) ** 2 + (g.py[..., k] - g.py[..., m]) ** 2
          for k in (0, 1) for m in (2, 3)}
    out = []
    for k in range(N_SLOTS):
        others = (2, 3) if k < 2 else (0, 1)
        best, best_d2 = spring[..., k], jnp.full_like(spring[..., k], jnp.inf)
        for m in others:
            dist2 = d2[(k, m) if k < 2 else (m, k)]
            take = (spring[..., m] != 0) & (dist2 < limit2) & (dist2 < best_d2)
            best = jnp.where(take, spring[..., m], best)
            best_d2 = jnp.where(take, dist2, best_d2)
        fresh = (spring[..., k] == 0) & touching[..., k]
        out.append(jnp.where(fresh, best, spring[..., k]))
    return jnp.stack(out, axis=-1)


def _cohesion(model: Model, params: Params, g, valid, live, weights, bi: Body, bj: Body,
              cohesion_force):
    """Cohesive pull per slot ``batch + (4,)`` and the pair's potential energy ``batch``.

    ``"pair"``: ``F_c U(G)`` with ``G`` the smooth minimum of the four
    vertex-to-segment gaps (dead slots included, so ``G`` is smooth), pulled at
    the closest points (:func:`jaxdem.engine.contact.pair_gap`). ``"contact"``: each live
    slot ``k`` its own ``F_c w_k U(g_k)`` (``w_k`` the weights that count
    coincident slots once), so a rod lying on a rod is held at both ends.
    """
    d_c = params.cohesion_range
    f_c = cohesion_force[..., None]
    if model.cohesion_sharing == "contact":
        gaps = jnp.where(live, -g.overlap, _FAR_GAP)
        pull = f_c * weights * cohesion_fraction(gaps, d_c)
        energy = jnp.sum(f_c * weights * cohesion_potential(gaps, d_c), axis=-1)
        return pull, energy
    shape = valid.shape
    rod_i = jnp.broadcast_to(bi.a > 0, shape)
    rod_j = jnp.broadcast_to(bj.a > 0, shape)
    every = jnp.ones(shape, bool)
    use = valid[..., None] & jnp.stack([every, rod_i, every, rod_j], -1)
    gap, share = pair_gap(jnp.where(use, -g.overlap, _FAR_GAP), d_c)
    pull = share * f_c * cohesion_fraction(gap, d_c)[..., None]
    return pull, cohesion_force * cohesion_potential(gap, d_c)


def slot_velocities(g, bi: Body, bj: Body, vi, vj):
    """Lever arms ``l_i, l_j`` [w] of the slots' contact points and the relative
    velocity of i with respect to j there, along the normal (> 0 separating) and
    the tangent ``t = (-n_y, n_x)`` [w/s]; ``vi``/``vj`` are ``(vx, vy, omega)``."""
    ex = lambda a: a[..., None]  # noqa: E731
    lix, liy = g.px - ex(bi.x), g.py - ex(bi.y)
    ljx, ljy = g.px - ex(bj.x), g.py - ex(bj.y)
    vrx = ex(vi[0]) - ex(vi[2]) * liy - (ex(vj[0]) - ex(vj[2]) * ljy)
    vry = ex(vi[1]) + ex(vi[2]) * lix - (ex(vj[1]) + ex(vj[2]) * ljx)
    return lix, liy, ljx, ljy, vrx * g.nx + vry * g.ny, -vrx * g.ny + vry * g.nx


def _slot_forces(model: Model, params: Params, bi: Body, bj: Body, vi, vj, m_eff,
                 cohesion_force, spring, valid, partner, mirror):
    """Forces on i from body j at the four slots (broadcast over the batch shape).

    ``vi``/``vj`` are ``(vx, vy, omega)`` tuples of the two bodies; ``m_eff`` the
    reduced mass and ``cohesion_force`` the pair's ``F_c`` (batch shaped).
    """
    # each intermediate read by several later stages is stored once (engine.fusion):
    # the slot geometry, the weights, the slot velocities, the springs and the laws
    g = slot_geometry(bi, bj)
    g = g._replace(**dict(zip(g._fields, stored(*g))))
    live = g.live & valid[..., None]
    reach = params.cohesion_range if model.cohesion else 0.0
    weights = stored(pair_weights(g, reach, bi.r + bj.r))

    lix, liy, ljx, ljy, v_n, v_t = slot_velocities(g, bi, bj, vi, vj)
    v_n, v_t = stored(v_n, v_t)
    m = m_eff[..., None]
    gamma_n = params.gamma_n if model.damping else 0.0
    overlap = jnp.where(live, g.overlap, -jnp.inf)
    touching = overlap > 0
    f_n = hertz_normal_force(overlap, v_n, m, params.k_n, gamma_n)
    if model.friction:
        gamma_t = params.gamma_t if model.damping else 0.0
        spring = stored(_inherit_springs(spring, touching, g, bi.r + bj.r))
        f_t, spring = stored(*tangential_force(spring, v_t, overlap, f_n, m, params.k_t,
                                               gamma_t, params.mu, params.dt,
                                               model.tangential_spring))
    else:
        f_t = jnp.zeros_like(f_n)
    f_n = f_n * weights
    f_t = f_t * weights
    terms = None
    if model.cohesion:
        pull, energy = stored(*_cohesion(model, params, g, valid, live, weights, bi, bj,
                                         cohesion_force))
        f_n = f_n - pull
        touching = touching | (pull > 0)
        top = jnp.argmax(pull, axis=-1)[..., None]
        pick = lambda a: jnp.take_along_axis(a, top, axis=-1)[..., 0]  # noqa: E731
        cx, cy = -pull * g.nx, -pull * g.ny
        load = jnp.stack([jnp.sum(cx, -1), jnp.sum(cy, -1), jnp.sum(lix * cy - liy * cx, -1),
                          -jnp.sum(ljx * cy - ljy * cx, -1)], -1)
        terms = CohesionTerms(energy, cohesion_force, load, pick(g.nx), pick(g.ny), pick(g.px),
                              pick(g.py))
    # what the slot pushes with at rest (the relaxation's force test, SystemForces.static_force)
    s_n, s_t = resting_force(overlap, spring, params.k_n, params.k_t,
                             params.mu if model.friction else 0.0, model.tangential_spring)
    s_n = s_n * weights - (pull if model.cohesion else 0.0)
    s_t = s_t * weights
    f_n, f_t, s_n, s_t = stored(f_n, f_t, s_n, s_t)
    fx = f_n * g.nx - f_t * g.ny
    fy = f_n * g.ny + f_t * g.nx
    crossing = segments_cross(bi, bj) & valid
    return ContactForces(fx, fy, g.px, g.py, touching, overlap, spring, crossing, partner,
                         mirror, terms, s_n * g.nx - s_t * g.ny, s_n * g.ny + s_t * g.nx)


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


def _forces_against(model: Model, params: Params, grains: Grains, other, spring, mirror=None,
                    row=None):
    """Slot forces on grains ``row`` from the bodies ``other`` indexes (walls included).

    ``other`` is ``(N, M)`` with ``row`` None (row ``i`` is grain ``i``), or any batch
    shape with ``row`` the grain of each entry; ``spring`` is ``other``'s shape + (4,).
    """
    n = model.n_slots
    empty = n + model.n_walls
    bodies, vel, inv_mass, mass, cohesive = _body_arrays(model, params, grains)
    of_i = (lambda f: f[:n, None]) if row is None else (lambda f: f[row])  # noqa: E731
    valid = (other < empty) & of_i(grains.active)
    j = jnp.minimum(other, empty - 1)
    bi = Body(*(of_i(f) for f in bodies))
    bj = Body(*(f[j] for f in bodies))
    vi = tuple(of_i(v) for v in vel)
    vj = tuple(v[j] for v in vel)
    m_eff = 1.0 / (of_i(inv_mass) + inv_mass[j])
    # F_c = Bo_g g m with m the lighter body's mass (the grain's, against a wall)
    f_c = params.cohesion_acceleration * jnp.minimum(of_i(mass), mass[j]) * cohesive[j]
    f_c = jnp.where(valid, f_c, 0.0)
    partner = jnp.where(valid & (other < n), other, n).astype(jnp.int32)
    if mirror is None:  # no grain partners (walls)
        mirror = jnp.full(other.shape, other.size, jnp.int32)
    return _slot_forces(model, params, bi, bj, vi, vj, m_eff, f_c, spring, valid, partner,
                        mirror)


def list_forces(model: Model, params: Params, grains: Grains, contacts: Contacts) -> ContactForces:
    """Slot forces over the neighbour list (grains and walls), ``(N, K, 4)``."""
    return _forces_against(model, params, grains, contacts.neighbors, contacts.pair_spring,
                           contacts.mirror)


def contact_forces(model: Model, params: Params, grains: Grains, contacts: Contacts):
    """Per-slot forces split into grain pairs ``(N, K, 4)`` and walls ``(N, n_w, 4)``.

    For measurements: the same physics as :func:`list_forces` (the springs of wall
    contacts are read from the list), with wall slots zeroed in ``pair`` (each
    grain pair once, in the row of its lower index: see :func:`on_grains`) and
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


def on_grains(c: ContactForces, own, mirrored):
    """Per-grain sums of an entry quantity: ``own`` (N, M) to the row's grain,
    ``mirrored`` (N, M) to the partner (none for walls and empty entries), (N,)."""
    return jnp.sum(own, axis=1) + gather_mirrored(c.mirror, mirrored)


def moments(c: ContactForces, position):
    """``(M_i, M_partner)``: ``sum_s l_a F_b`` of each entry for the row's grain and for
    the partner (force ``-F`` on it), each ``(N, M, 2, 2)`` (``l`` from the centre)."""
    n = position.shape[0]
    j = jnp.minimum(c.partner, n - 1)
    out = []
    for x, y, sign in ((position[:, 0, None, None], position[:, 1, None, None], 1.0),
                       (position[j, 0][..., None], position[j, 1][..., None], -1.0)):
        lx, ly = c.px - x, c.py - y
        fx = sign * jnp.where(c.touching, c.fx, 0.0)
        fy = sign * jnp.where(c.touching, c.fy, 0.0)
        m = jnp.stack([jnp.stack([lx * fx, lx * fy], -1), jnp.stack([ly * fx, ly * fy], -1)], -2)
        out.append(jnp.sum(m, axis=2))
    return out[0], out[1]


def system_forces(model: Model, params: Params, grains: Grains, contacts: Contacts,
                  entries: Entries = None, spring=None) -> SystemForces:
    """Total force (gravity included) and torque on every slot; zero where inactive.

    ``entries`` are the list entries evaluated: the whole ``(N, K)`` list by
    default, or the occupied ones (:func:`jaxdem.engine.pairs.occupied`, the step's).
    ``spring`` is their tangential springs (``entries``' shape + (4,)); None reads
    them from ``contacts``.
    """
    e = whole_list(model, contacts) if entries is None else entries
    if spring is None:
        spring = e.take(contacts.pair_spring)
    c = _forces_against(model, params, grains, e.other, spring, contacts.mirror,
                        None if e.dense else e.row)
    pos = grains.position
    fx_e, fy_e = jnp.sum(c.fx, axis=-1), jnp.sum(c.fy, axis=-1)  # on the row's grain
    lx, ly = c.px - pos[e.row, 0][..., None], c.py - pos[e.row, 1][..., None]
    torque_i = jnp.sum(lx * c.fy - ly * c.fx, axis=-1)
    j = jnp.minimum(c.partner, model.n_slots - 1)
    ljx, ljy = c.px - pos[j, 0][..., None], c.py - pos[j, 1][..., None]
    torque_j = -jnp.sum(ljx * c.fy - ljy * c.fx, axis=-1)
    touch = jnp.any(c.touching, axis=-1).astype(fx_e.dtype)
    # the partner's share in one gather: -F, its torque, and the contact count
    sx_e, sy_e = jnp.sum(c.static_fx, axis=-1), jnp.sum(c.static_fy, axis=-1)
    own, mirrored = e.sums(jnp.stack([fx_e, fy_e, torque_i, touch, sx_e, sy_e], -1),
                           jnp.stack([-fx_e, -fy_e, torque_j, touch, -sx_e, -sy_e], -1))
    fx, fy, torque, touching, sx, sy = (own + mirrored).T
    if model.gravity:
        fy = fy - grains.mass * params.gravity
        sy = sy - grains.mass * params.gravity
    active = grains.active
    force = jnp.where(active[:, None], jnp.stack([fx, fy], axis=-1), 0.0)
    torque = jnp.where(active, torque, 0.0)
    touching = jnp.where(active, jnp.round(touching), 0).astype(jnp.int32)
    deepest = e.row_max(jnp.max(c.overlap, axis=-1), -jnp.inf)
    crossing = e.row_max(c.crossing.astype(jnp.int32), 0) > 0
    static = jnp.where(active[:, None], jnp.stack([sx, sy], axis=-1), 0.0)
    return SystemForces(force, torque, touching, c, deepest, crossing, static)
