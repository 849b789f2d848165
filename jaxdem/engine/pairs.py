"""The occupied entries of the neighbour list, as one flat pair list for the step.

The ``(N, K)`` list (:mod:`jaxdem.engine.neighbors`) is sized by its fullest row, so
most of its entries are empty; the step's contact pass evaluates only the
occupied ones. At each rebuild the flat indices ``i * K + k`` of the occupied
entries are compacted, in row-major order, into ``Contacts.pairs`` of static
capacity ``P`` (:func:`capacity`; ``N K`` marks an unused place). An overflow
of ``P`` sets ``Contacts.overflow`` like a full row: the runner re-allocates and
re-runs the chunk, so no contact is ever left out.

An :class:`Entries` names a set of list entries: the flat ones of the step
(shape ``(P,)``) or the whole ``(N, K)`` list (the measurements). Per-entry
quantities go back to the grains through the ``(N, K)`` layout (:meth:`Entries.sums`):
an entry's share is summed over its row for the row's grain and gathered
through the mirror table for the partner, in a fixed order whatever ``P`` is.
The ``(N, K)`` storage (springs, cohesive energies and loads) stays the
contact history between runs of steps; a run takes its entries (:meth:`Entries.take`)
once per rebuild and writes them back (:meth:`Entries.put`) before the next rebuild
and at its end (:class:`jaxdem.engine.step.History`).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax.numpy as jnp

from .state import Model

GROWTH = 1.25  # capacity over the largest occupancy seen
MARGIN = 16  # entries added to it


def capacity(model: Model) -> int:
    """``P``: places in the flat pair list (``N K``, the whole list, when unset)."""
    return model.pair_capacity or model.n_slots * model.capacity


OVERFLOW_GROWTH = 1.5  # at least this factor on the capacity that overflowed
FEED_START = 1  # a long deposition's first capacity: entries per grain slot (plus MARGIN)
# entry-steps a small start must save to be worth its growths: one place costs ~0.8 us
# per step (a settled 120-rod pile on one core), one growth ~8 s of compilation
LONG_RUN = 1e8


def sized(max_pairs: int) -> int:
    """A pair capacity for ``max_pairs`` occupied entries, with room to grow."""
    return int(math.ceil(GROWTH * max_pairs)) + MARGIN


def grown(model: Model, max_pairs: int) -> int:
    """The capacity after an overflow with ``max_pairs`` entries seen: unchanged when the
    pair list did not overflow (the neighbour list or a cell did), else :func:`sized`
    and at least ``OVERFLOW_GROWTH`` times the old one (a deposition's pile grows on,
    and each new capacity is one more compilation), at most the whole list."""
    if max_pairs <= capacity(model):
        return capacity(model)
    grow = max(sized(max_pairs), math.ceil(OVERFLOW_GROWTH * capacity(model)))
    return min(grow, model.n_slots * model.capacity)


def feed_start(model: Model, steps: int) -> int:
    """A deposition's first pair capacity, for a run of about ``steps`` steps.

    The step's cost is proportional to ``P``, unused places included (a settled
    120-rod pile steps 2.0x slower at 2 P, 3.5x at 4 P: ``benchmarks/README.md``),
    and a box being fed holds few grains for most of the feed. A long run starts at
    ``FEED_START`` places per grain slot and grows with the pile (:func:`grown`, one
    compilation per growth); a short one (fewer than ``LONG_RUN`` entry-steps saved)
    starts at half the ``(N, K)`` list, more than a settled pile of rods fills, and
    rarely grows at all.
    """
    n, k = model.n_slots, model.capacity
    half = n * k // 2
    small = min(FEED_START * n + MARGIN, half)
    return small if (half - small) * steps > LONG_RUN else half


def compact(model: Model, neighbors):
    """Flat indices ``i * K + k`` of the occupied entries of ``neighbors`` (N, K), in
    row-major order, padded with ``N K``: ``(P,) int32``."""
    n, k = neighbors.shape
    p = capacity(model)
    occupied = neighbors.reshape(-1) < model.n_slots + model.n_walls
    place = jnp.cumsum(occupied) - 1
    place = jnp.where(occupied & (place < p), place, p)
    pairs = jnp.full((p + 1,), n * k, jnp.int32)
    return pairs.at[place].set(jnp.arange(n * k, dtype=jnp.int32), mode="drop")[:p]


def padded(contacts, p: int):
    """``contacts`` with its pair list widened to ``p`` places (unused: ``N K``)."""
    n, k = contacts.neighbors.shape[-2:]
    extra = p - contacts.pairs.shape[-1]
    if extra == 0:
        return contacts
    widths = [(0, 0)] * (contacts.pairs.ndim - 1) + [(0, extra)]
    return contacts.replace(pairs=jnp.pad(contacts.pairs, widths, constant_values=n * k))


def gather_mirrored(mirror, mirrored):
    """``sum`` over the entries naming each grain of ``mirrored`` (N, K, ...), (N, ...)."""
    flat = mirrored.reshape((-1,) + mirrored.shape[2:])
    flat = jnp.concatenate([flat, jnp.zeros((1,) + flat.shape[1:], flat.dtype)])
    return jnp.sum(flat[mirror], axis=1)


class Entries(NamedTuple):
    """A set of list entries: flat ``(P,)`` or the whole list ``(N, K)`` (``batch``).

    ``row`` is the row's grain ``i`` (``(N, 1)`` for the whole list), ``other``
    the listed body (grain ``j > i``, wall ``N + w``, ``N + n_w`` empty),
    ``index`` the flat entry ``i * K + k`` (``N K`` for an unused place). For a
    flat set, ``slot`` (N, K) is the place of each list entry in it (``P`` where
    not listed) and ``mirror_slot`` the same for the mirror table's entries: every
    way back to the ``(N, K)`` layout is a gather through them.
    """

    row: jnp.ndarray  # batch, int32
    other: jnp.ndarray  # batch, int32
    index: jnp.ndarray  # batch, int32
    mirror: jnp.ndarray  # (N, K) int32, the list's mirror table
    slot: Optional[jnp.ndarray] = None  # (N, K) int32, None for the whole list
    mirror_slot: Optional[jnp.ndarray] = None  # (N, K) int32

    @property
    def dense(self) -> bool:
        return self.slot is None

    @staticmethod
    def _channels(values, fill, slot, reduce=None):
        """Each channel of ``values`` (P, ...) at the list entries ``slot`` (N, K) names,
        ``fill`` elsewhere, reduced over the entries by ``reduce`` (None: kept).

        One gather per channel of a 1-D array: XLA's CPU gather of a ``(P, c)`` table
        runs three to four times slower than ``c`` gathers of ``(P,)`` columns, for the
        same values in the same order (``benchmarks/README.md``)."""
        rest = values.shape[1:]
        flat = values.reshape(values.shape[:1] + (-1,))
        pad = jnp.full((1,), fill, values.dtype)
        out = []
        for c in range(flat.shape[1]):
            column = jnp.concatenate([flat[:, c], pad])[slot]
            out.append(column if reduce is None else reduce(column, axis=1))
        if not rest:
            return out[0]
        return jnp.stack(out, axis=-1).reshape(out[0].shape + rest)

    def _spread(self, values, fill, slot):
        """``values`` (P, ...) at the list entries ``slot`` (N, K) names, ``fill`` elsewhere."""
        return self._channels(values, fill, slot)

    def sums(self, own, mirrored):
        """Per-grain sums ``(N, c)`` of entry quantities ``(batch, c)``: ``own`` over the
        entries of each grain's row, ``mirrored`` over the entries naming it."""
        if self.dense:
            return jnp.sum(own, axis=1), gather_mirrored(self.mirror, mirrored)
        return (self._channels(own, 0, self.slot, jnp.sum),
                self._channels(mirrored, 0, self.mirror_slot, jnp.sum))

    def row_max(self, values, initial):
        """Largest of ``values`` (batch) over the entries of each grain's row, (N,)."""
        if not self.dense:
            values = self._spread(values, initial, self.slot)
        return jnp.max(values, axis=1, initial=initial)

    def take(self, stored):
        """The entries of an ``(N, K, ...)`` history array, (batch, ...)."""
        if self.dense:
            return stored
        n, k = self.mirror.shape
        flat = stored.reshape((n * k,) + stored.shape[2:])
        return flat[jnp.minimum(self.index, n * k - 1)]

    def put(self, stored, values):
        """``stored`` (N, K, ...) with the entries set to ``values`` (batch, ...)."""
        if self.dense:
            return values
        listed = self.slot < self.index.shape[0]
        listed = listed.reshape(listed.shape + (1,) * (stored.ndim - 2))
        return jnp.where(listed, self._spread(values, 0, self.slot), stored)


def whole_list(model: Model, contacts) -> Entries:
    """Every entry of the ``(N, K)`` list."""
    n, k = contacts.neighbors.shape
    return Entries(jnp.arange(n, dtype=jnp.int32)[:, None], contacts.neighbors,
                   jnp.arange(n * k, dtype=jnp.int32).reshape(n, k), contacts.mirror)


def occupied(model: Model, contacts) -> Entries:
    """The occupied entries, from ``contacts.pairs``: shape ``(P,)``."""
    n, k = contacts.neighbors.shape
    index = contacts.pairs
    p = index.shape[0]
    safe = jnp.minimum(index, n * k - 1)
    empty = model.n_slots + model.n_walls
    other = jnp.where(index < n * k, contacts.neighbors.reshape(-1)[safe], empty)
    # the place of each entry, as :func:`compact` gave it
    used = contacts.neighbors < empty
    place = jnp.cumsum(used.reshape(-1)).reshape(n, k) - 1
    slot = jnp.where(used & (place < p), place, p).astype(jnp.int32)
    mirror_slot = jnp.concatenate([slot.reshape(-1), jnp.full((1,), p, jnp.int32)])[
        contacts.mirror]
    return Entries((safe // k).astype(jnp.int32), other.astype(jnp.int32), index,
                   contacts.mirror, slot, mirror_slot)
