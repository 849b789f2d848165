"""Grain stresses, principal directions, mean stress in a volume element, contacts.

Sign convention: compression is positive. With ``l_c`` the vector from a grain's
centre to contact point ``c`` and ``F_c`` the force that grain ``i`` exerts on
its partner there (minus the force on ``i`` returned by
:func:`jaxdem.engine.forces.contact_forces`),

    sigma_i = (1 / A_i) sum_c l_c (x) F_c,      sigma_ab = (1 / A_i) sum_c l_a F_b,

walls included. This is the paper's eq. (2) with the sign that makes a pile under
gravity have a positive pressure and its major principal stress vertical
(Figs. 4, 5). Internal units: lengths in widths, forces in ``kg w / s^2``, so
stresses come out in ``kg / s^2``, which is their SI value in N/m.

``sigma_xy - sigma_yx = -T_i / A_i`` with ``T_i`` the contact torque on grain ``i``:
a grain's stress is symmetric exactly as far as its torques balance.

Functions act on one scene (no batch axis), jittable and vmappable.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..engine.forces import ContactForces, contact_forces, gather_mirrored, moments, on_grains
from .orientation import angle_histogram
from .packing import grain_length
from ..protocol.shapes import stadium_area
from ..engine.state import Contacts, Grains, Model, Params

RVE_LENGTHS = 5.0  # RVE side in grain lengths (paper: 5 d x 5 d)


class LoadBalance(NamedTuple):
    """Force balance of a packing (forces in ``kg w / s^2``)."""

    bottom_load: jnp.ndarray  # () upward force of the horizontal walls on the grains
    side_friction: jnp.ndarray  # () upward force of the vertical walls on the grains
    weight: jnp.ndarray  # () total weight of the active grains
    force_residual: jnp.ndarray  # (N,) |net force, no dashpots| / (m g), 0 if inactive
    torque_residual: jnp.ndarray  # (N,) |contact torque| / (m g L / 2), 0 if inactive


class PressureProfile(NamedTuple):
    pressure: jnp.ndarray  # (n,) tr(sigma_bar) [N/m], NaN where the RVE crosses the bottom
    inside: jnp.ndarray  # (n,) bool: RVE lies wholly inside the pile (below the surface)
    rve_size: jnp.ndarray  # () side of the RVE [w]


def forces_now(model: Model, params: Params, grains: Grains, contacts: Contacts):
    """Per-contact forces ``(pair, wall)`` at the state as stored (springs not advanced)."""
    return contact_forces(model, params.replace(dt=jnp.zeros_like(params.dt)), grains, contacts)


def contact_moment(position, *contact_sets: ContactForces):
    """``M_ab = sum_c l_a F_b`` with ``F`` the force ON the grain, shape (N, 2, 2).

    A grain pair sits once in the list (row of the lower index): its partner gets
    ``-F`` at the same point, with ``l`` from its own centre.

    Args:
        position: (N, 2) grain centres [w].
        contact_sets: :class:`~jaxdem.engine.forces.ContactForces` with fields
            ``(N, M, S)`` (any M, S), forces zero where there is no contact.
    """
    total = jnp.zeros(position.shape[:1] + (2, 2), position.dtype)
    for c in contact_sets:
        own, mirrored = moments(c, position)
        total = total + jnp.sum(own, axis=1)
        total = total + gather_mirrored(c.mirror, mirrored)
    return total


def stress_from_moment(moment, area, active):
    """``sigma_i = -M_i / A_i`` (compression positive), zero where inactive, (N, 2, 2)."""
    ok = active & (area > 0)
    sigma = -moment / jnp.where(ok, area, 1.0)[:, None, None]
    return jnp.where(ok[:, None, None], sigma, 0.0)


def grain_areas(grains: Grains):
    """Stadium area of every slot [w^2], (N,)."""
    return stadium_area(grains.half_length, grains.radius)


def grain_stress(grains: Grains, pair: ContactForces, wall: ContactForces):
    """Stress tensor of every grain, (N, 2, 2) [N/m], compression positive."""
    moment = contact_moment(grains.position, pair, wall)
    return stress_from_moment(moment, grain_areas(grains), grains.active)


def principal_direction(stress):
    """Direction of the larger eigenvalue of the symmetric part, (N,) in ``[0, pi)``."""
    sxx, syy = stress[:, 0, 0], stress[:, 1, 1]
    sxy = 0.5 * (stress[:, 0, 1] + stress[:, 1, 0])
    phi = 0.5 * jnp.arctan2(2.0 * sxy, sxx - syy)
    return jnp.mod(phi, jnp.pi)


def stressed(stress, active):
    """Grains that carry a stress (at least one contact force), (N,) bool."""
    return active & (jnp.sum(jnp.abs(stress), axis=(1, 2)) > 0)


def principal_histogram(stress, active, n_bins: int = 18):
    """``P(phi)`` of stressed grains on ``[0, pi)``, unit integral, (n_bins,) [1/rad]."""
    return angle_histogram(principal_direction(stress), stressed(stress, active), n_bins)


def mean_stress(stress, area, position, active, center, size):
    """``sigma_bar = (1 / A_RVE) sum_i w_i A_i sigma_i`` over a square RVE.

    Grains count by centre (``w_i = 1`` if the centre lies in the square of side
    ``size`` [w] centred at ``center`` (2,) [w]). Returns (2, 2) [N/m].
    """
    half = 0.5 * size
    inside = (active & (jnp.abs(position[:, 0] - center[0]) < half)
              & (jnp.abs(position[:, 1] - center[1]) < half))
    weighted = jnp.where(inside[:, None, None], area[:, None, None] * stress, 0.0)
    return jnp.sum(weighted, axis=0) / (size * size)


def pressure_profile(stress, grains: Grains, box_width, surface, depth, rve_lengths=RVE_LENGTHS):
    """Pressure ``tr(sigma_bar)`` against depth ``x = h / W`` in the middle of the box.

    The RVE (side ``rve_lengths`` grain lengths) is centred at ``x = W / 2`` and
    ``y = surface - depth W`` (``h`` measured down from the free surface).

    Args:
        stress: (N, 2, 2) grain stresses [N/m].
        grains: one scene.
        box_width: ``W`` [w].
        surface: free-surface height [w] (:func:`jaxdem.analysis.packing.surface_height`).
        depth: (n,) depths ``h / W`` of the RVE centres.
    """
    size = rve_lengths * grain_length(grains)
    area = grain_areas(grains)
    y_c = surface - depth * box_width  # (n,)
    half = 0.5 * size
    x, y = grains.position[:, 0], grains.position[:, 1]
    inside = (grains.active[None, :] & (jnp.abs(x - 0.5 * box_width) < half)[None, :]
              & (jnp.abs(y[None, :] - y_c[:, None]) < half))  # (n, N) counted by centre
    weight = jnp.where(inside, area[None, :], 0.0)
    sigma_bar = jnp.einsum("kn,nab->kab", weight, stress) / (size * size)
    trace = sigma_bar[:, 0, 0] + sigma_bar[:, 1, 1]
    above_bottom = y_c - 0.5 * size >= 0.0
    within = above_bottom & (y_c + 0.5 * size <= surface)
    return PressureProfile(jnp.where(above_bottom, trace, jnp.nan), within, size)


def contact_counts(pair: ContactForces, wall: ContactForces, active):
    """Contacts per grain, each touching body counted once however many slots touch.

    Returns ``(grain_contacts (N,), wall_contacts (N,))`` int32, 0 where inactive.
    """
    touch = jnp.any(pair.touching, axis=-1).astype(jnp.int32)
    grain = on_grains(pair, touch, touch)
    walls = jnp.sum(jnp.any(wall.touching, axis=-1), axis=1)
    return (jnp.where(active, grain, 0).astype(jnp.int32),
            jnp.where(active, walls, 0).astype(jnp.int32))


def coordination(contacts_per_grain, active, n_max: int = 12):
    """Mean contacts per active grain and the fraction of grains with 0..n_max-1.

    The last bin collects ``n_max - 1`` and more. Returns ``(mean, hist (n_max,))``.
    """
    n = jnp.sum(active)
    z = jnp.sum(jnp.where(active, contacts_per_grain, 0)) / jnp.maximum(n, 1)
    k = jnp.clip(contacts_per_grain, 0, n_max - 1)
    hist = jnp.zeros(n_max, z.dtype).at[k].add(active.astype(z.dtype)) / jnp.maximum(n, 1)
    return z, hist


def load_balance(model: Model, params: Params, grains: Grains, pair: ContactForces,
                 wall: ContactForces) -> LoadBalance:
    """Wall loads against the weight, and per-grain force and torque residuals.

    A wall is horizontal when its axis is closer to ``x`` than to ``y``. In a
    static pile ``bottom_load + side_friction = weight``.
    """
    active = grains.active
    dtype = grains.position.dtype
    g = params.gravity if model.gravity else jnp.zeros((), dtype)
    horizontal = jnp.abs(params.wall_ux) >= jnp.abs(params.wall_uy)  # (n_w,)
    fy_wall = jnp.sum(jnp.where(wall.touching, wall.fy, 0.0), axis=2)  # (N, n_w)
    fy_wall = jnp.where(active[:, None], fy_wall, 0.0)
    bottom = jnp.sum(jnp.where(horizontal[None, :], fy_wall, 0.0))
    side = jnp.sum(jnp.where(horizontal[None, :], 0.0, fy_wall))
    weight = jnp.sum(jnp.where(active, grains.mass, 0.0)) * g

    def total(c, f):
        per_entry = jnp.sum(jnp.where(c.touching, f, 0.0), axis=2)
        return on_grains(c, per_entry, -per_entry)

    # the residual is the relaxation's test (jaxdem.engine.step.force_residual): the
    # force without the dashpots, what holds the grain at rest
    fx = total(pair, pair.static_fx) + total(wall, wall.static_fx)
    fy = total(pair, pair.static_fy) + total(wall, wall.static_fy) - grains.mass * g
    moment = contact_moment(grains.position, pair, wall)
    torque = moment[:, 0, 1] - moment[:, 1, 0]
    mg = grains.mass * g
    safe_mg = jnp.where(mg > 0, mg, 1.0)
    lever = grains.half_length + grains.radius
    force_res = jnp.where(active, jnp.hypot(fx, fy) / safe_mg, 0.0)
    torque_res = jnp.where(active, jnp.abs(torque) / (safe_mg * lever), 0.0)
    return LoadBalance(bottom, side, weight, force_res, torque_res)
