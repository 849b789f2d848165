"""Force laws for one contact point (elementwise, broadcasting).

Internal units: lengths in widths ``[w]``, time in seconds, mass in kilograms, so
forces are in ``kg w / s^2`` (one unit is ``w`` newtons) and stiffnesses are
converted once in :mod:`jaxdem.model`.
"""

from __future__ import annotations

import jax.numpy as jnp


def _safe_sqrt(x):
    """sqrt that is 0 (with zero gradient) for x <= 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def hertz_normal_force(overlap, normal_velocity, m_eff, k_n, gamma_n):
    """Hertz spring plus viscous dashpot along the normal, never attractive.

    Args:
        overlap: ``delta`` [w]; no force where ``delta <= 0``.
        normal_velocity: relative velocity along the normal, positive when the
            grains separate [w/s].
        m_eff: reduced mass [kg].
        k_n: Hertz stiffness [kg w^-0.5 s^-2].
        gamma_n: damping rate [1/s].
    Returns:
        Repulsive normal force magnitude ``>= 0``.
    """
    d = jnp.maximum(overlap, 0.0)
    force = k_n * d * _safe_sqrt(d) - gamma_n * m_eff * normal_velocity
    return jnp.where(overlap > 0, jnp.maximum(force, 0.0), 0.0)


def tangential_force(spring, tangential_velocity, overlap, normal_force, m_eff,
                     k_t, gamma_t, mu, dt):
    """Elastic tangential spring with viscous damping and Coulomb cap.

    The spring elongation ``xi`` grows as ``dxi/dt = v_t`` while the contact
    touches and is forgotten when it opens. The spring stiffness is
    ``k_t sqrt(delta)`` (``k_t / k_n`` fixed, so tangential and normal contact
    stiffnesses keep their ratio). When the trial force exceeds ``mu F_n`` the
    force is capped and the spring reset to the value that gives the cap.

    Args:
        spring: ``xi`` at the start of the step [w].
        tangential_velocity: ``v_t`` [w/s] along the contact tangent.
        overlap: ``delta`` [w].
        normal_force: repulsive normal force magnitude.
        m_eff: reduced mass [kg].
        k_t, gamma_t, mu: tangential stiffness, damping rate [1/s], friction.
        dt: time step [s].
    Returns:
        ``(force, spring)``: tangential force along the tangent and the new ``xi``.
    """
    touching = overlap > 0
    stiffness = k_t * _safe_sqrt(overlap)
    xi = spring + tangential_velocity * dt
    damping = gamma_t * m_eff * tangential_velocity
    trial = -stiffness * xi - damping
    cap = mu * normal_force
    sliding = jnp.abs(trial) > cap
    force = jnp.where(sliding, jnp.sign(trial) * cap, trial)
    safe_stiffness = jnp.where(stiffness > 0, stiffness, 1.0)
    xi = jnp.where(sliding & (stiffness > 0), -(force + damping) / safe_stiffness, xi)
    return jnp.where(touching, force, 0.0), jnp.where(touching, xi, 0.0)


def cohesion_share(gap, live, weights, cohesion_range):
    """Fraction of the pair's cohesive force carried by each slot.

    Cohesion ``F_c`` acts once per pair of bodies while the surface gap of a slot
    is below ``d_c``; it is shared among the cohesive slots by their weights.

    Args:
        gap: surface gap ``-delta`` per slot [w], ``batch + (4,)``.
        live, weights: slot liveness and weights from :mod:`jaxdem.geometry`.
        cohesion_range: ``d_c`` [w].
    Returns:
        Shares summing to 1 over a cohesive pair (0 elsewhere), ``batch + (4,)``.
    """
    cohesive = live & (gap < cohesion_range)
    w = jnp.where(cohesive, weights, 0.0)
    total = jnp.sum(w, axis=-1, keepdims=True)
    return jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), 0.0)
