"""Spherocylinder (2D stadium) shape: area, mass and moment of inertia.

A grain of width ``w`` and aspect ratio ``d`` is a core segment of half-length
``a = (d - 1) w / 2`` swept by a disk of radius ``R = w / 2``. Lengths here are in
whatever unit the caller uses (jaxdem uses widths); areal density in mass per
length squared of that unit.
"""

from __future__ import annotations

import math

import jax.numpy as jnp


def half_length(aspect_ratio, width=1.0):
    """Core half-length ``a = (d - 1) w / 2``."""
    return 0.5 * (aspect_ratio - 1.0) * width


def stadium_area(half_length, radius):
    """Area of a stadium: rectangle ``2a x 2R`` plus a disk of radius ``R``."""
    return 4.0 * half_length * radius + math.pi * radius**2


def stadium_inertia(half_length, radius, density):
    """Moment of inertia about the centre of mass, perpendicular to the plane.

    Rectangle ``2a x 2R`` plus two half-disks whose centres sit at ``+-a``.
    A half-disk of radius R has its centroid at ``4R / (3 pi)`` from the flat side;
    the parallel-axis theorem moves its polar moment ``m R^2 / 2`` (about the
    disk centre) out to distance ``a``, with the centroid offset handled exactly.

    Args:
        half_length: ``a``, core half-length.
        radius: ``R``.
        density: areal density (mass per unit area).
    Returns:
        ``I`` in mass x length^2.
    """
    a, r = half_length, radius
    m_rect = density * 4.0 * a * r
    i_rect = m_rect * ((2.0 * a) ** 2 + (2.0 * r) ** 2) / 12.0
    m_half = density * 0.5 * math.pi * r**2
    c = 4.0 * r / (3.0 * math.pi)
    # polar moment of a half-disk about its own centroid: m R^2/2 - m c^2
    i_half_cm = m_half * (0.5 * r**2 - c**2)
    i_halves = 2.0 * (i_half_cm + m_half * (a + c) ** 2)
    return i_rect + i_halves


def stadium_mass(half_length, radius, density):
    return density * stadium_area(half_length, radius)


def contains_point(px, py, cx, cy, angle, half_length, radius):
    """True where point ``(px, py)`` lies inside the stadium (broadcasting)."""
    ux, uy = jnp.cos(angle), jnp.sin(angle)
    rx, ry = px - cx, py - cy
    tau = jnp.clip(rx * ux + ry * uy, -half_length, half_length)
    dx, dy = rx - tau * ux, ry - tau * uy
    return dx * dx + dy * dy <= radius * radius
