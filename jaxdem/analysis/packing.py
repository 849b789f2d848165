"""Volume fraction of a packing: bulk value and profile against height.

Covered area is sampled per grain: each stadium is cut into a midpoint grid of
``n_along x n_across`` cells in its own frame (``n_across = 10`` across the
width ``2R = w``, ``n_along`` chosen by the caller so that the step along the
axis is ``w / 10`` or finer); the cells whose centre lies inside the stadium
are kept and rescaled so that every grain's samples add up to its exact area
``A = 4 a R + pi R^2``. The area a grain puts into a region is then the weight
of its samples inside the region, exact up to one sample spacing at the region's
edges. Overlapping grains count their common area twice: a contact of overlap
``delta`` adds at most ``delta * 2a`` (face to face), a fraction ``delta / w`` of
a rod's area, so below 1e-3 at the overlaps of a settled packing (< 1e-3 w).

Regions (all lengths in widths ``[w]``, ``L`` the largest grain length
``2 (a + R)`` among active grains, ``W`` the box width, walls' inner faces at
``x = 0``, ``x = W``, ``y = 0``):

- bulk: ``L <= x <= W - L`` (one grain length off each side wall) and
  ``2 L <= y <= y_surface - 2 L`` (two lengths off the bottom and below the
  lowest point of the free surface). Reported in :class:`Packing.region`.
- profile: the same ``x`` range, the whole height ``0 <= y <= y_max`` cut into
  ``n_bins`` equal bands of ``y / y_max`` (``y_max`` the highest grain top).

The free surface is read column by column: the box width is cut into
``n_columns`` columns, each column's top is the highest grain top among grains
whose horizontal extent reaches into it, and ``y_surface`` is the lowest top
of a non-empty column inside the bulk's ``x`` range (``surface_mean`` their
mean, the reference for depths).

All functions act on one scene (no batch axis), are jittable and vmappable;
``n_*`` arguments are static.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..engine.state import Grains

N_ACROSS = 10  # samples across the width: w / 10
BOTTOM_LAYERS = 2.0  # [L] excluded above the bottom
TOP_LAYERS = 2.0  # [L] excluded below the free surface
SIDE_LAYERS = 1.0  # [L] excluded next to each side wall


class Packing(NamedTuple):
    """Volume fraction of one scene."""

    bulk: jnp.ndarray  # () covered fraction of the bulk region, NaN if the region is empty
    profile: jnp.ndarray  # (n_bins,) covered fraction per band of y / y_max
    height: jnp.ndarray  # (n_bins,) band centres in y / y_max
    y_max: jnp.ndarray  # () highest grain top [w]
    surface: jnp.ndarray  # () lowest column top [w]
    surface_mean: jnp.ndarray  # () mean column top [w]
    region: jnp.ndarray  # (4,) bulk region x0, x1, y0, y1 [w]


def samples_along(half_length, active, per_width: int = 10, multiple: int = 16) -> int:
    """Static sample count along the axis giving ``w / per_width`` or finer (host side).

    Args:
        half_length: concrete core half-lengths [w], any shape.
        active: concrete mask of the same shape.
        per_width: samples per width along the axis.
        multiple: round up to a multiple of this (fewer recompilations).
    """
    a = np.asarray(half_length)[np.asarray(active, bool)]
    longest = 2.0 * float(a.max()) + 1.0 if a.size else 1.0
    n = int(math.ceil(per_width * longest))
    return max(multiple, multiple * int(math.ceil(n / multiple)))


def grain_length(grains: Grains):
    """Largest grain length ``2 (a + R)`` among active grains [w] (0 if none)."""
    length = 2.0 * (grains.half_length + grains.radius)
    return jnp.max(jnp.where(grains.active, length, 0.0))


def grain_tops(grains: Grains):
    """Highest point of each grain ``y + a |sin theta| + R`` [w], shape (N,)."""
    lift = grains.half_length * jnp.abs(jnp.sin(grains.angle)) + grains.radius
    return grains.position[:, 1] + lift


def column_tops(grains: Grains, box_width, n_columns: int = 20):
    """Top of the packing in ``n_columns`` columns of the box.

    A grain counts in every column its horizontal extent ``x +- (a |cos| + R)``
    overlaps: a column narrower than a grain then cannot read the top of a
    grain lying deep under a rod that bridges it.

    Returns:
        ``(tops, filled)``: (n_columns,) highest grain top [w] among the grains
        reaching into the column, and whether the column holds any grain.
    """
    x = grains.position[:, 0]
    reach = grains.half_length * jnp.abs(jnp.cos(grains.angle)) + grains.radius
    width = box_width / n_columns
    lo = jnp.floor((x - reach) / width)
    hi = jnp.floor((x + reach) / width)
    c = jnp.arange(n_columns, dtype=x.dtype)
    spans = (c[None, :] >= lo[:, None]) & (c[None, :] <= hi[:, None]) & grains.active[:, None]
    top = grain_tops(grains)
    tops = jnp.max(jnp.where(spans, top[:, None], -jnp.inf), axis=0)
    filled = jnp.isfinite(tops)
    return jnp.where(filled, tops, 0.0), filled


def surface_height(grains: Grains, box_width, n_columns: int = 20, margin=0.0):
    """``(lowest, mean)`` top of the non-empty columns [w]: the free surface.

    ``margin`` [w]: columns whose centre lies closer than this to a side wall
    are left out (the bulk's side layers: a grain leaning on a wall leaves a
    dip there that is not the bulk's surface).
    """
    tops, filled = column_tops(grains, box_width, n_columns)
    centre = (jnp.arange(n_columns, dtype=tops.dtype) + 0.5) * (box_width / n_columns)
    inner = (centre >= margin) & (centre <= box_width - margin)
    use = filled & jnp.where(jnp.any(filled & inner), inner, True)
    lowest = jnp.min(jnp.where(use, tops, jnp.inf))
    mean = jnp.sum(jnp.where(use, tops, 0.0)) / jnp.maximum(jnp.sum(use), 1)
    any_filled = jnp.any(filled)
    return jnp.where(any_filled, lowest, 0.0), jnp.where(any_filled, mean, 0.0)


def _sample_row(grains: Grains, i, n_along: int, n_across: int):
    """Row ``i`` of every grain's body-frame sample grid.

    Returns ``(x, y, weight)``, each (N, n_across): sample centres [w] and the
    cell area [w^2] (0 outside the stadium or for inactive slots).
    """
    a, r = grains.half_length[:, None], grains.radius[:, None]
    dtype = grains.position.dtype
    s = (-1.0 + (2.0 * i + 1.0) / n_along) * (a + r)
    t = (-1.0 + (2.0 * jnp.arange(n_across, dtype=dtype) + 1.0) / n_across)[None, :] * r
    cap = jnp.abs(s) - a
    inside = (cap <= 0.0) | (cap * cap + t * t <= r * r)
    inside = inside & grains.active[:, None]
    c, sn = jnp.cos(grains.angle)[:, None], jnp.sin(grains.angle)[:, None]
    x = grains.position[:, 0:1] + s * c - t * sn
    y = grains.position[:, 1:2] + s * sn + t * c
    cell = (2.0 * (a + r) / n_along) * (2.0 * r / n_across)
    return x, y, jnp.where(inside, cell, 0.0)


def _area_scale(grains: Grains, n_along: int, n_across: int):
    """Per-grain factor that makes the samples add up to the exact stadium area."""
    def row(total, i):
        _, _, w = _sample_row(grains, i, n_along, n_across)
        return total + jnp.sum(w, axis=1), None

    zero = jnp.zeros_like(grains.half_length)
    sampled, _ = jax.lax.scan(row, zero, jnp.arange(n_along))
    exact = 4.0 * grains.half_length * grains.radius + jnp.pi * grains.radius**2
    return jnp.where(sampled > 0, exact / jnp.where(sampled > 0, sampled, 1.0), 0.0)


def covered_areas(grains: Grains, rectangles, band_x, band_y, n_bins: int, n_along: int,
                  n_across: int = N_ACROSS):
    """Area covered by grains in rectangles and in equal horizontal bands.

    Args:
        grains: one scene.
        rectangles: (M, 4) ``x0, x1, y0, y1`` [w].
        band_x: (2,) ``x0, x1`` of the bands [w].
        band_y: (2,) ``y0, y1``: the bands cut ``[y0, y1)`` into ``n_bins`` [w].
        n_bins, n_along, n_across: static sample and bin counts.
    Returns:
        ``(rect_area (M,), band_area (n_bins,))`` [w^2].
    """
    scale = _area_scale(grains, n_along, n_across)[:, None]
    rect = jnp.asarray(rectangles, grains.position.dtype)
    span = jnp.maximum(band_y[1] - band_y[0], 1e-30)
    bins = jnp.arange(n_bins)

    # accumulate per grain, then reduce over grains once: a float32 sum of ~1e5 small
    # samples into one cell would drift by ~1e-3
    def row(carry, i):
        rect_area, band_area = carry
        x, y, w = _sample_row(grains, i, n_along, n_across)
        w = w * scale
        inside = ((x[None] >= rect[:, 0, None, None]) & (x[None] < rect[:, 1, None, None])
                  & (y[None] >= rect[:, 2, None, None]) & (y[None] < rect[:, 3, None, None]))
        rect_area = rect_area + jnp.sum(jnp.where(inside, w[None], 0.0), axis=2).T
        k = jnp.floor((y - band_y[0]) / span * n_bins).astype(jnp.int32)
        k = jnp.where((x >= band_x[0]) & (x < band_x[1]), k, -1)
        one_hot = k[..., None] == bins  # (N, n_across, n_bins)
        band_area = band_area + jnp.sum(jnp.where(one_hot, w[..., None], 0.0), axis=1)
        return (rect_area, band_area), None

    n = grains.half_length.shape[0]
    zero = (jnp.zeros((n, rect.shape[0]), rect.dtype), jnp.zeros((n, n_bins), rect.dtype))
    (rect_area, band_area), _ = jax.lax.scan(row, zero, jnp.arange(n_along))
    return jnp.sum(rect_area, axis=0), jnp.sum(band_area, axis=0)


def packing(grains: Grains, box_width, n_bins: int = 20, n_along: int = 32,
            n_columns: int = 20, bottom_layers: float = BOTTOM_LAYERS,
            top_layers: float = TOP_LAYERS, side_layers: float = SIDE_LAYERS) -> Packing:
    """Bulk volume fraction and its profile against ``y / y_max`` (module docstring).

    Args:
        grains: one scene (positions in widths, walls' inner faces at 0 and W).
        box_width: ``W`` [w].
        n_bins: bands of the profile (static).
        n_along: samples along each grain's axis (static; :func:`samples_along`).
        n_columns: columns used to read the free surface (static).
        bottom_layers, top_layers, side_layers: excluded layers in grain lengths.
    """
    dtype = grains.position.dtype
    length = grain_length(grains)
    y_max = jnp.max(jnp.where(grains.active, grain_tops(grains), 0.0))
    x0, x1 = side_layers * length, box_width - side_layers * length
    surface, surface_mean = surface_height(grains, box_width, n_columns, x0)
    y0, y1 = bottom_layers * length, surface - top_layers * length
    region = jnp.stack([x0, x1, y0, y1]).astype(dtype)
    band_x = jnp.stack([x0, x1])
    band_y = jnp.stack([jnp.zeros_like(y_max), y_max])
    (bulk_area,), band_area = covered_areas(grains, region[None], band_x, band_y, n_bins,
                                            n_along)
    region_area = (x1 - x0) * (y1 - y0)
    ok = (x1 > x0) & (y1 > y0)
    bulk = jnp.where(ok, bulk_area / jnp.where(ok, region_area, 1.0), jnp.nan)
    band_area_total = (x1 - x0) * y_max / n_bins
    has_bands = (x1 > x0) & (y_max > 0)
    profile = jnp.where(has_bands, band_area / jnp.where(has_bands, band_area_total, 1.0), jnp.nan)
    height = (jnp.arange(n_bins, dtype=dtype) + 0.5) / n_bins
    return Packing(bulk, profile, height, y_max, surface, surface_mean, region)
