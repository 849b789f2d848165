"""Orientation of the grains: histogram ``f(theta)`` and nematic order ``S``.

``theta`` is a rod's axis against the horizontal, wrapped into ``[0, pi)``
(a rod is the same at ``theta`` and ``theta + pi``). ``f`` is normalised to unit
integral over ``[0, pi)``, so a uniform distribution gives ``f = 1 / pi``.
``S = <cos 2 theta>`` is 1 for horizontal rods, -1 for upright rods and near 0
for an isotropic packing. Inactive slots are masked out; a scene without active
grains gives ``f = 0`` and ``S = NaN``. One scene per call, jittable and vmappable;
bin counts are static.
"""

from __future__ import annotations

import math

import jax.numpy as jnp


def wrap_angle(angle):
    """Angle folded into ``[0, pi)`` [rad]."""
    theta = jnp.mod(angle, jnp.pi)
    return jnp.where(theta >= jnp.pi, 0.0, theta)  # mod can round up to pi


def angle_bins(n_bins: int, dtype=jnp.float32):
    """Bin edges ``(n_bins + 1,)`` on ``[0, pi]`` [rad]."""
    return jnp.linspace(0.0, math.pi, n_bins + 1, dtype=dtype)


def angle_histogram(angle, weight, n_bins: int):
    """Histogram of angles on ``[0, pi)`` normalised to unit integral.

    Args:
        angle: (N,) [rad], wrapped here.
        weight: (N,) float or bool, 0 for entries to leave out.
        n_bins: static bin count.
    Returns:
        (n_bins,) density [1/rad]; zeros if the total weight is 0.
    """
    theta = wrap_angle(angle)
    k = jnp.clip(jnp.floor(theta / jnp.pi * n_bins), 0, n_bins - 1).astype(jnp.int32)
    w = jnp.asarray(weight, theta.dtype)
    counts = jnp.zeros(n_bins, theta.dtype).at[k].add(w)
    total = jnp.sum(w)
    width = jnp.pi / n_bins
    return jnp.where(total > 0, counts / (jnp.where(total > 0, total, 1.0) * width), 0.0)


def orientation_histogram(angle, active, n_bins: int = 18):
    """``f(theta)`` of the active grains, (n_bins,) [1/rad], unit integral on ``[0, pi)``."""
    return angle_histogram(angle, active, n_bins)


def order_parameter(angle, active):
    """``S = <cos 2 theta>`` over active grains (NaN if none)."""
    w = jnp.asarray(active, angle.dtype)
    n = jnp.sum(w)
    s = jnp.sum(w * jnp.cos(2.0 * angle))
    return jnp.where(n > 0, s / jnp.where(n > 0, n, 1.0), jnp.nan)
