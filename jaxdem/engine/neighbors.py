"""Fixed-capacity Verlet neighbour lists built from a cell grid.

A grain pair ``(i, j)`` is listed once, in row ``i < j`` (a half list: the
force is computed once and applied to both, :mod:`jaxdem.engine.forces`), when the distance between the two core segments is below
``R_i + R_j + skin``. Walls are bodies ``N .. N + n_w - 1`` of the same list, so
a grain pays for a wall only while it is near it; empty entries hold the
sentinel ``N + n_w``. The list stays valid while every core endpoint has moved
less than ``skin / 2`` since the build: every point of a segment is a convex
combination of its endpoints, so no segment distance can then have shrunk by
more than ``skin``.

Each build also compacts the occupied entries into the flat pair list the step
evaluates (:mod:`jaxdem.engine.pairs`). Capacities are static
(:class:`jaxdem.engine.state.Model`). An overflowing list, pair list or cell sets
``Contacts.overflow``; the runner re-allocates on the host and re-runs the
chunk, so a contact is never silently missing. Tangential springs are carried
across a rebuild by matching neighbour indices, never list slots.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp

from . import pairs
from .host_arrays import host_full
from .geometry import Body, N_SLOTS, segment_distance
from .state import Contacts, Grains, Model, Params

_FAR = 1e9  # reference endpoint that forces a rebuild


def grain_bodies(grains: Grains) -> Body:
    return Body(
        grains.position[:, 0], grains.position[:, 1],
        jnp.cos(grains.angle), jnp.sin(grains.angle),
        grains.half_length, grains.radius,
    )


def wall_bodies(params: Params) -> Body:
    return Body(params.wall_x, params.wall_y, params.wall_ux, params.wall_uy, params.wall_a,
                params.wall_r)


def all_bodies(grains: Grains, params: Params) -> Body:
    """Grains then walls, shape (N + n_w,) per field: what list indices refer to."""
    g, w = grain_bodies(grains), wall_bodies(params)
    return Body(*(jnp.concatenate([a, b.astype(a.dtype)]) for a, b in zip(g, w)))


def core_ends(grains: Grains):
    """Core endpoints ``(x0, y0, x1, y1)`` per grain, shape (N, 4) [w]."""
    c, s = jnp.cos(grains.angle), jnp.sin(grains.angle)
    a = grains.half_length
    x, y = grains.position[:, 0], grains.position[:, 1]
    return jnp.stack([x - a * c, y - a * s, x + a * c, y + a * s], axis=-1)


def sentinel(model: Model) -> int:
    return model.n_slots + model.n_walls


def empty_contacts(model: Model, dtype) -> Contacts:
    n, k = model.n_slots, model.capacity
    return Contacts(
        neighbors=host_full((n, k), sentinel(model), np.int32),
        mirror=host_full((n, k), n * k, np.int32),
        pair_spring=host_full((n, k, N_SLOTS), 0, dtype),
        pair_energy=host_full((n, k), np.nan, dtype),
        pair_load=host_full((n, k, 4), 0, dtype),
        pairs=host_full((pairs.capacity(model),), n * k, np.int32),
        reference_ends=host_full((n, 4), _FAR, dtype),
        overflow=jnp.array(False),
        max_neighbors=jnp.array(0, jnp.int32),
        max_cell=jnp.array(0, jnp.int32),
        max_pairs=jnp.array(0, jnp.int32),
        rebuilds=jnp.array(0, jnp.int32),
    )


def needs_rebuild(grains: Grains, contacts: Contacts, skin) -> jnp.ndarray:
    """True when some active core endpoint moved more than ``skin / 2``."""
    d = core_ends(grains) - contacts.reference_ends
    d0 = d[:, 0] ** 2 + d[:, 1] ** 2
    d1 = d[:, 2] ** 2 + d[:, 3] ** 2
    moved = jnp.maximum(d0, d1) > (0.5 * skin) ** 2
    return jnp.any(moved & grains.active)


def stable_order(keys, bound: int):
    """``jnp.argsort(keys, stable=True)`` for integer ``keys`` in ``[0, bound]`` (1-D).

    Sorted as one array of unique keys ``key * size + index`` where they fit the
    integer width: XLA's CPU sort of a single array runs about 7x faster than its sort
    of keys and indices together (7,000 entries: 0.24 against 1.7 ms). The same
    permutation either way.
    """
    size = keys.shape[0]
    index = jnp.arange(size, dtype=jnp.int32)
    if (bound + 1) * size < 2 ** 31:
        return jnp.sort(keys.astype(jnp.int32) * size + index) % size
    if jax.config.jax_enable_x64:
        return (jnp.sort(keys.astype(jnp.int64) * size + index) % size).astype(jnp.int32)
    return jnp.argsort(keys, stable=True).astype(jnp.int32)


def _cell_table(model: Model, cell_id, n_cells):
    """(n_cells + 1, C) table of grain slots per cell, padded with N; and max occupancy."""
    n, cap = model.n_slots, model.cell_capacity
    order = stable_order(cell_id, n_cells)
    sorted_ids = cell_id[order]
    first = jnp.searchsorted(sorted_ids, jnp.arange(n_cells + 1), side="left")
    rank = jnp.arange(n) - first[sorted_ids]
    table = jnp.full((n_cells + 1, cap), n, jnp.int32)
    rows = jnp.where(sorted_ids < n_cells, sorted_ids, n_cells)
    cols = jnp.where((rank < cap) & (sorted_ids < n_cells), rank, cap)
    table = table.at[rows, cols].set(order.astype(jnp.int32), mode="drop")
    table = table.at[n_cells].set(n)
    counts = first[1:] - first[:-1]
    return table, jnp.max(counts[:n_cells])


def mirror_table(model: Model, neighbors):
    """For each grain ``j`` the flat entries ``i * K + k`` of the rows that list it.

    The half list holds each pair in the row of its lower index; the partner's
    share of the pair's force is gathered through this table (no scatter: the
    sums are in a fixed order, the same in every batch and sharding). Returns
    ``(mirror (N, K) int32, N K where empty; largest count)``.
    """
    n, k = model.n_slots, model.capacity
    target = neighbors.reshape(-1)
    target = jnp.where(target < n, target, n)  # walls and empty entries: no partner
    order = stable_order(target, n)
    sorted_target = target[order]
    first = jnp.searchsorted(sorted_target, jnp.arange(n + 1), side="left")
    rank = jnp.arange(n * k) - first[sorted_target]
    rows = jnp.where(sorted_target < n, sorted_target, n)
    cols = jnp.where((rank < k) & (sorted_target < n), rank, k)
    mirror = jnp.full((n + 1, k + 1), n * k, jnp.int32)
    mirror = mirror.at[rows, cols].set(order.astype(jnp.int32), mode="drop")[:n, :k]
    counts = first[1:] - first[:-1]
    return mirror, jnp.max(counts[:n])


def build(model: Model, params: Params, grains: Grains, old: Contacts) -> Contacts:
    """Rebuild the list from the grid and carry springs over by neighbour identity."""
    n, k, nw = model.n_slots, model.capacity, model.n_walls
    empty = sentinel(model)
    nx, ny = model.grid_shape
    n_cells = nx * ny
    x, y = grains.position[:, 0], grains.position[:, 1]
    cs = params.cell_size
    cx = jnp.clip(jnp.floor(x / cs), 0, nx - 1).astype(jnp.int32)
    cy = jnp.clip(jnp.floor(y / cs), 0, ny - 1).astype(jnp.int32)
    cell_id = jnp.where(grains.active, cy * nx + cx, n_cells)
    table, max_cell = _cell_table(model, cell_id, n_cells)

    offsets = jnp.array([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], jnp.int32)
    ncx = cx[:, None] + offsets[None, :, 0]
    ncy = cy[:, None] + offsets[None, :, 1]
    inside = (ncx >= 0) & (ncx < nx) & (ncy >= 0) & (ncy < ny)
    neighbour_cells = jnp.where(inside, ncy * nx + ncx, n_cells)  # (N, 9)
    candidates = table[neighbour_cells].reshape(n, -1)  # (N, 9C), N where empty
    candidates = jnp.where(candidates < n, candidates, empty)
    walls = jnp.broadcast_to(n + jnp.arange(nw, dtype=jnp.int32), (n, nw))
    candidates = jnp.concatenate([candidates, walls], axis=1)

    bodies = all_bodies(grains, params)
    safe = jnp.minimum(candidates, n + nw - 1)
    bj = Body(*(f[safe] for f in bodies))
    bi = Body(*(f[:n, None] for f in bodies))
    dist = segment_distance(bi, bj)
    cutoff = grains.radius[:, None] + bodies.r[safe] + params.skin
    keep = (candidates < empty) & (candidates > jnp.arange(n)[:, None]) & (dist < cutoff)
    keep = keep & grains.active[:, None]
    count = jnp.sum(keep, axis=1)
    column = jnp.cumsum(keep, axis=1) - 1
    column = jnp.where(keep & (column < k), column, k)
    rows = jnp.broadcast_to(jnp.arange(n)[:, None], column.shape)
    neighbors = jnp.full((n, k + 1), empty, jnp.int32)
    neighbors = neighbors.at[rows, column].set(candidates.astype(jnp.int32), mode="drop")[:, :k]

    # history follows the neighbour, not the list slot: each new entry takes the old
    # entry of its row that lists the same partner (rows list a partner at most once)
    same = (old.neighbors[:, None, :] == neighbors[:, :, None]) & (neighbors[:, :, None] < empty)
    known = jnp.any(same, axis=2)
    source = jnp.argmax(same, axis=2)[..., None]  # (N, K, 1): the old entry's column
    pair_spring = jnp.where(known[..., None],
                            jnp.take_along_axis(old.pair_spring, source, axis=1), 0.0)
    pair_load = jnp.where(known[..., None], jnp.take_along_axis(old.pair_load, source, axis=1),
                          0.0)
    pair_energy = jnp.where(known, jnp.take_along_axis(old.pair_energy, source[..., 0], axis=1),
                            jnp.nan)
    mirror, max_mirrored = mirror_table(model, neighbors)
    max_count = jnp.maximum(jnp.max(count), max_mirrored)
    total = jnp.sum(count)  # occupied entries a list without row limit would hold
    overflow = (old.overflow | (max_count > k) | (max_cell > model.cell_capacity)
                | (total > pairs.capacity(model)))
    return Contacts(
        neighbors=neighbors,
        mirror=mirror,
        pair_spring=pair_spring,
        pair_energy=pair_energy,
        pair_load=pair_load,
        pairs=pairs.compact(model, neighbors),
        reference_ends=core_ends(grains),
        overflow=overflow,
        max_neighbors=jnp.maximum(old.max_neighbors, max_count.astype(jnp.int32)),
        max_cell=jnp.maximum(old.max_cell, max_cell.astype(jnp.int32)),
        max_pairs=jnp.maximum(old.max_pairs, total.astype(jnp.int32)),
        rebuilds=old.rebuilds + 1,
    )


def resized(model: Model, built: Contacts, new: Model) -> Contacts:
    """The list ``build`` gives at ``new``'s capacities, from one ``built`` at ``model``'s
    (host side, no compilation): the same arrays, bit for bit.

    Only for a first build (no history yet) and for a list width ``K`` that still holds
    every row and partner (``new.capacity >= max_neighbors``, or ``K`` unchanged).
    Rows and the pair list are filled from their first place in row-major order, and
    a flat entry ``i K + k`` keeps its rank when ``K`` changes, so the smaller list is
    the larger one cut and its flat indices re-counted.
    """
    n, k_old, k_new = model.n_slots, model.capacity, new.capacity
    if k_new != k_old and k_new < int(built.max_neighbors):
        raise ValueError("resized: the new list width drops neighbours")
    if k_new > k_old or new.cell_capacity != model.cell_capacity:
        raise ValueError("resized: only a narrower or equal list width, the same cells")
    if int(built.max_pairs) > built.pairs.shape[-1]:
        raise ValueError("resized: the built pair list itself overflowed")

    def reindexed(flat):
        flat = np.asarray(flat)
        i, k = np.divmod(flat, k_old)
        return np.where(flat >= n * k_old, n * k_new, i * k_new + k).astype(np.int32)

    p_new = pairs.capacity(new)
    flat = reindexed(built.pairs)
    listed = np.full((p_new,), n * k_new, np.int32)
    keep = min(p_new, flat.shape[0])
    listed[:keep] = flat[:keep]
    overflow = (int(built.max_neighbors) > k_new or int(built.max_cell) > new.cell_capacity
                or int(built.max_pairs) > p_new)
    return built.replace(
        neighbors=jnp.asarray(np.asarray(built.neighbors)[:, :k_new]),
        mirror=jnp.asarray(reindexed(np.asarray(built.mirror)[:, :k_new])),
        pair_spring=built.pair_spring[:, :k_new],
        pair_energy=built.pair_energy[:, :k_new],
        pair_load=built.pair_load[:, :k_new],
        pairs=jnp.asarray(listed),
        overflow=jnp.array(overflow),
    )


def brute_force_pairs(grains: Grains, skin) -> jnp.ndarray:
    """(N, N) bool, symmetric: pairs within ``R_i + R_j + skin`` by all-pairs search (tests)."""
    b = grain_bodies(grains)
    bi = Body(*(f[:, None] for f in b))
    bj = Body(*(f[None, :] for f in b))
    dist = segment_distance(bi, bj)
    cutoff = grains.radius[:, None] + grains.radius[None, :] + skin
    n = grains.active.shape[0]
    both = grains.active[:, None] & grains.active[None, :]
    return (dist < cutoff) & both & ~jnp.eye(n, dtype=bool)
