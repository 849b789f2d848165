"""Contact geometry of two 2D spherocylinders (vertex-segment decomposition).

A body is a core segment (centre ``c``, unit axis ``u``, half-length ``a``) swept
by a disk of radius ``R``. A pair ``(i, j)`` is described by four candidate contact
*slots*, each a vertex of one core against the other core:

    slot 0: vertex ``c_i - a_i u_i`` on segment j     slot 2: vertex ``c_j - a_j u_j`` on segment i
    slot 1: vertex ``c_i + a_i u_i`` on segment j     slot 3: vertex ``c_j + a_j u_j`` on segment i

A slot is *live* when the vertex projects strictly inside the other segment
(vertex-edge contact) or, for slots 0 and 1, when the vertex and the nearest
end of the other segment are each other's closest points (vertex-vertex
contact, counted once per row). A rod lying on a rod thus has two live slots at
the ends of the overlap; end-to-end contact has one; a disk (``a = 0``) has
vertex-vertex slots only. Switching between slots happens where both give the
same point and distance, so forces stay continuous as a contact slides past an end.

Every function takes structure-of-arrays inputs that broadcast together (for
example ``(N, K)`` for a neighbour list or ``(N, n_walls)`` for walls) and
returns arrays with a trailing slot axis of 4. Lengths are in widths.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

N_SLOTS = 4


class Body(NamedTuple):
    """A spherocylinder in structure-of-arrays form (all fields broadcast)."""

    x: jnp.ndarray  # centre x [w]
    y: jnp.ndarray  # centre y [w]
    ux: jnp.ndarray  # cos(angle)
    uy: jnp.ndarray  # sin(angle)
    a: jnp.ndarray  # core half-length [w]
    r: jnp.ndarray  # radius [w]


class SlotGeometry(NamedTuple):
    """Geometry of the four slots, each field shaped ``batch + (4,)``."""

    live: jnp.ndarray  # bool, slot is a candidate contact
    overlap: jnp.ndarray  # R_i + R_j - distance between core points [w]
    nx: jnp.ndarray  # unit normal pointing from j towards i
    ny: jnp.ndarray
    px: jnp.ndarray  # contact point, middle of the overlap [w]
    py: jnp.ndarray


def _project(px, py, b: Body):
    """Raw axial coordinate of point p on body b's line, and the clamped core point."""
    tau = (px - b.x) * b.ux + (py - b.y) * b.uy
    t = jnp.clip(tau, -b.a, b.a)
    return tau, b.x + t * b.ux, b.y + t * b.uy


def _own_vertex_slot(sign, bi: Body, bj: Body):
    """Vertex ``c_i + sign a_i u_i`` against segment j: core points and liveness."""
    vx, vy = bi.x + sign * bi.a * bi.ux, bi.y + sign * bi.a * bi.uy
    tau, qx, qy = _project(vx, vy, bj)
    interior = jnp.abs(tau) < bj.a
    # nearest end of j (the centre when j is a disk), and whether it sees v as its closest point
    ex = bj.x + jnp.where(tau >= 0, 1.0, -1.0) * bj.a * bj.ux
    ey = bj.y + jnp.where(tau >= 0, 1.0, -1.0) * bj.a * bj.uy
    tau_e = (ex - bi.x) * bi.ux + (ey - bi.y) * bi.uy
    mutual = jnp.where(bi.a > 0, sign * tau_e >= bi.a, True)
    live = interior | mutual
    if sign > 0:
        live = live & (bi.a > 0)
    return live, vx, vy, qx, qy


def _other_vertex_slot(sign, bi: Body, bj: Body):
    """Vertex ``c_j + sign a_j u_j`` against segment i (vertex-edge only)."""
    vx, vy = bj.x + sign * bj.a * bj.ux, bj.y + sign * bj.a * bj.uy
    tau, qx, qy = _project(vx, vy, bi)
    live = jnp.abs(tau) < bi.a
    if sign > 0:
        live = live & (bj.a > 0)
    return live, qx, qy, vx, vy


def slot_geometry(bi: Body, bj: Body) -> SlotGeometry:
    """Overlap, normal and contact point of the four slots of pair (i, j)."""
    slots = (
        _own_vertex_slot(-1.0, bi, bj),
        _own_vertex_slot(1.0, bi, bj),
        _other_vertex_slot(-1.0, bi, bj),
        _other_vertex_slot(1.0, bi, bj),
    )
    shape = jnp.broadcast_shapes(*(jnp.shape(f) for f in (*bi, *bj)))
    stack = lambda k: jnp.stack([jnp.broadcast_to(s[k], shape) for s in slots], axis=-1)  # noqa: E731
    live = stack(0)
    pix, piy = stack(1), stack(2)  # core point on i
    pjx, pjy = stack(3), stack(4)  # core point on j
    ri, rj = bi.r[..., None], bj.r[..., None]
    dx, dy = pix - pjx, piy - pjy
    d2 = dx * dx + dy * dy
    # double where: no sqrt(0) (nor 0/0) reaches a gradient through the untaken branch
    safe = d2 > 1e-30
    dist = jnp.sqrt(jnp.where(safe, d2, 1.0))
    # a vertex lying exactly on the other core (crossing) gets the other rod's normal
    fallback_x = jnp.broadcast_to(-bj.uy[..., None], d2.shape)
    fallback_y = jnp.broadcast_to(bj.ux[..., None], d2.shape)
    nx = jnp.where(safe, dx / dist, fallback_x)
    ny = jnp.where(safe, dy / dist, fallback_y)
    dist = jnp.where(safe, dist, 0.0)
    overlap = ri + rj - dist
    px = 0.5 * (pix + pjx) + 0.5 * nx * (rj - ri)
    py = 0.5 * (piy + pjy) + 0.5 * ny * (rj - ri)
    return SlotGeometry(live, overlap, nx, ny, px, py)


def segment_distance(bi: Body, bj: Body):
    """Distance between the two core segments (broadcasting), for neighbour lists."""
    g = slot_geometry(bi, bj)
    ri, rj = bi.r[..., None], bj.r[..., None]
    dist = ri + rj - g.overlap
    # closest pair of points of two disjoint segments always involves a vertex; dead
    # slots still give a valid (larger or equal) vertex-segment distance, so take all four.
    # Crossing cores are at distance 0, set slot by slot before the reduction: as a
    # select after it, XLA recomputed the crossing test in every fusion that reads the
    # distance (three in a list build). The same numbers either way.
    cross = segments_cross(bi, bj)[..., None]
    return jnp.min(jnp.where(cross, 0.0, dist), axis=-1)


CROSS_TOLERANCE = 1e-3  # [w] endpoints this close to the other line do not count as crossing


def segments_cross(bi: Body, bj: Body):
    """True where the two core segments properly intersect (deep overlap).

    Each segment's endpoints must lie on opposite sides of the other's line by
    more than ``CROSS_TOLERANCE``: nearly collinear rods meeting end to end sit
    within round-off of each other's line and are not crossing (their overlap,
    if any, is seen by the vertex slots and the deep-overlap check).
    """
    i0x, i0y = bi.x - bi.a * bi.ux, bi.y - bi.a * bi.uy
    j0x, j0y = bj.x - bj.a * bj.ux, bj.y - bj.a * bj.uy
    j1x, j1y = bj.x + bj.a * bj.ux, bj.y + bj.a * bj.uy
    i1x, i1y = bi.x + bi.a * bi.ux, bi.y + bi.a * bi.uy

    def side(ox, oy, ux, uy, px, py):
        return ux * (py - oy) - uy * (px - ox)

    def opposite(a, b):
        return (a * b < 0) & (jnp.minimum(jnp.abs(a), jnp.abs(b)) > CROSS_TOLERANCE)

    c1 = opposite(side(i0x, i0y, bi.ux, bi.uy, j0x, j0y), side(i0x, i0y, bi.ux, bi.uy, j1x, j1y))
    c2 = opposite(side(j0x, j0y, bj.ux, bj.uy, i0x, i0y), side(j0x, j0y, bj.ux, bj.uy, i1x, i1y))
    return c1 & c2 & (bi.a > 0) & (bj.a > 0)


TIE_WIDTH = 0.1  # relative overlap difference over which "weaker" ramps from 0 to 1


def pair_weights(g: SlotGeometry, reach, lobe_length):
    """Weight of each slot so that coincident slots of one pair count once.

    A slot where a vertex of i touches j and a slot where a vertex of j touches
    i can describe one overlap lobe (as a support point of a rod lying on a rod
    runs into the other, the overlap interval shrinking to nothing). For each
    such cross pair (slots 0/1 against 2/3; two vertices of one rod are always
    distinct points) the weaker slot is scaled by ``s = (separation /
    lobe_length)^2`` clipped to 1, which keeps the total force continuous.

    "Weaker" is a ramp, not a comparison: with ``x = (delta_m - delta_k) /
    (TIE_WIDTH max(|delta_k|, |delta_m|))`` slot ``k`` is scaled by
    ``1 - (1 - s) h``, ``h = clip(1/2 + x/2, 0, 1)`` (and slot ``m`` by
    ``1 - (1 - s)(1 - h)``). So a clearly weaker slot gets ``s``, a clearly
    stronger one 1, and two equal ones ``(1 + s) / 2`` each: the split is
    symmetric (no torque from round-off on stacked rods) and force and torque
    stay continuous as the overlaps of the two supports cross.

    Args:
        g: slot geometry, fields ``batch + (4,)``.
        reach: engaged when ``overlap > -reach`` (the cohesion range, or 0).
        lobe_length: ``batch`` shaped, typically ``R_i + R_j``.
    Returns:
        weights in [0, 1], ``batch + (4,)``.
    """
    engaged = g.live & (g.overlap > -reach)
    inv_lobe2 = 1.0 / (lobe_length * lobe_length)
    w = [jnp.ones_like(g.overlap[..., 0]) for _ in range(N_SLOTS)]
    for k in (0, 1):
        for m in (2, 3):
            dx, dy = g.px[..., k] - g.px[..., m], g.py[..., k] - g.py[..., m]
            s = jnp.minimum((dx * dx + dy * dy) * inv_lobe2, 1.0)
            dk, dm = g.overlap[..., k], g.overlap[..., m]
            scale = TIE_WIDTH * jnp.maximum(jnp.abs(dk), jnp.abs(dm))
            scale = jnp.where(scale > 0, scale, 1.0)
            m_stronger = jnp.clip(0.5 + 0.5 * (dm - dk) / scale, 0.0, 1.0)
            both = engaged[..., k] & engaged[..., m]
            w[k] = w[k] * jnp.where(both, 1.0 - (1.0 - s) * m_stronger, 1.0)
            w[m] = w[m] * jnp.where(both, 1.0 - (1.0 - s) * (1.0 - m_stronger), 1.0)
    return jnp.stack(w, axis=-1)
