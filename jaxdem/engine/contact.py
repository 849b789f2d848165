"""Force laws for one contact point (elementwise, broadcasting).

Internal units: lengths in widths ``[w]``, time in seconds, mass in kilograms, so
forces are in ``kg w / s^2`` (one unit is ``w`` newtons) and stiffnesses are
converted once in :mod:`jaxdem.protocol.model`.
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


def spring_root(overlap, law: str = "conservative"):
    """The factor ``r(delta)`` of the tangential force ``F_t = -k_t r(delta) s`` on the
    stored spring ``s``: ``delta^(1/4)`` for ``"conservative"`` (``s = delta^(1/4) xi``
    [w^(5/4)]), ``sqrt(delta)`` for ``"elongation"`` (``s = xi`` [w]); 0 where
    ``delta <= 0``."""
    root = _safe_sqrt(overlap)
    return _safe_sqrt(root) if law == "conservative" else root


def tangential_force(spring, tangential_velocity, overlap, normal_force, m_eff,
                     k_t, gamma_t, mu, dt, law: str = "conservative"):
    """Elastic tangential spring with viscous damping and Coulomb cap.

    The tangential stiffness is ``k_t sqrt(delta)`` (``k_t / k_n`` fixed, so
    tangential and normal contact stiffnesses keep their ratio): the force is
    ``F_t = -k_t sqrt(delta) xi`` with ``xi`` the spring's elongation. The spring
    starts at 0 when the contact forms and is forgotten when the grains part. When
    the trial force exceeds ``mu F_n`` the force is capped and the spring reset to
    the value that gives the cap.

    How ``xi`` follows the motion is the ``law``:

    - ``"elongation"``: ``dxi/dt = v_t`` (the spring of the paper's text). With a
      stiffness that grows with the overlap this law is not conservative: loading
      the contact along the normal while the spring is stretched stores
      ``k_t xi^2 d(sqrt(delta)) / 2`` in it that no force paid for, and the spring
      gives it back to the grains. Measured in a strongly cohesive pile at the
      paper's contact (``benchmarks/ringing_probe.py``) this keeps the pile moving.
    - ``"conservative"`` (default): the stored variable is ``s = delta^(1/4) xi``
      and ``ds/dt = delta^(1/4) v_t``, the force ``-k_t delta^(1/4) s`` (the same
      force as ``"elongation"`` at constant overlap). The spring's energy is
      ``k_t s^2 / 2`` and changes only by the work of the tangential force,
      ``dE = -F_t v_t dt``: a change of overlap at a fixed ``s`` does no work and
      stores none, so no loop of normal and tangential motion gains energy.
      Equivalently ``dxi/dt = v_t - xi (d delta / dt) / (4 delta)``.

    Args:
        spring: ``s`` at the start of the step (``xi`` [w] for ``"elongation"``,
            ``delta^(1/4) xi`` [w^(5/4)] for ``"conservative"``).
        tangential_velocity: ``v_t`` [w/s] along the contact tangent.
        overlap: ``delta`` [w].
        normal_force: repulsive normal force magnitude.
        m_eff: reduced mass [kg].
        k_t, gamma_t, mu: tangential stiffness, damping rate [1/s], friction.
        dt: time step [s].
        law: ``"conservative"`` or ``"elongation"`` (static).
    Returns:
        ``(force, spring)``: tangential force along the tangent and the new ``s``.
    """
    touching = overlap > 0
    root = spring_root(overlap, law)
    stiffness = k_t * root
    rate = tangential_velocity * root if law == "conservative" else tangential_velocity
    xi = spring + rate * dt
    damping = gamma_t * m_eff * tangential_velocity
    trial = -stiffness * xi - damping
    cap = mu * normal_force
    sliding = jnp.abs(trial) > cap
    force = jnp.where(sliding, jnp.sign(trial) * cap, trial)
    safe_stiffness = jnp.where(stiffness > 0, stiffness, 1.0)
    xi = jnp.where(sliding & (stiffness > 0), -(force + damping) / safe_stiffness, xi)
    return jnp.where(touching, force, 0.0), jnp.where(touching, xi, 0.0)


def resting_force(overlap, spring, k_n, k_t, mu, law: str = "conservative"):
    """Normal and tangential force of a contact point without its dashpots.

    What the contact would push with at rest: the Hertz spring ``k_n delta^1.5``
    and the tangential spring ``-k_t r(delta) s`` (:func:`spring_root`, ``law``)
    within its Coulomb bound ``mu`` times that (``mu = 0``: no friction). Summed
    with cohesion and weight this is the force test of relaxation: with the
    dashpots counted, a grain creeping through a heavily damped (quenched) contact
    is held by its damping forces and looks balanced.

    Args:
        overlap: ``delta`` [w]; spring: ``s`` (after the step's update).
        k_n, k_t: normal and tangential stiffness; mu: friction coefficient.
        law: the tangential spring's law (:func:`tangential_force`).
    Returns:
        ``(normal, tangential)``, both 0 where the contact does not touch.
    """
    d = jnp.maximum(overlap, 0.0)
    root = _safe_sqrt(d)  # no infinite derivative at d = 0 in a gradient
    normal = jnp.where(overlap > 0, k_n * d * root, 0.0)
    cap = mu * normal
    tangential = jnp.clip(-k_t * spring_root(overlap, law) * spring, -cap, cap)
    return normal, jnp.where(overlap > 0, tangential, 0.0)


RAMP_FRACTION = 0.2  # the attraction falls linearly to zero over the last 20 % of d_c
SOFTMIN_FRACTION = 0.25  # softness of the pair gap, in units of d_c


def cohesion_fraction(gap, cohesion_range):
    """Attraction ``f(G) = F / F_c`` of a pair at gap ``G`` [w]: 1 up to
    ``(1 - RAMP_FRACTION) d_c`` (overlap included), linear to 0 at ``d_c``, 0 beyond."""
    ramp = RAMP_FRACTION * cohesion_range
    return jnp.clip((cohesion_range - gap) / ramp, 0.0, 1.0)


def cohesion_potential(gap, cohesion_range):
    """``U(G) / F_c`` [w], with ``f = -dU/dG / F_c``: 0 beyond ``d_c``.

    The work of separation from contact (``G = 0``) is ``F_c d_c (1 - RAMP_FRACTION / 2)``.
    """
    ramp = RAMP_FRACTION * cohesion_range
    inner = cohesion_range - ramp
    in_ramp = -0.5 * jnp.square(jnp.clip(cohesion_range - gap, 0.0, ramp)) / ramp
    return in_ramp - jnp.maximum(inner - gap, 0.0)


def pair_gap(gaps, cohesion_range):
    """One gap per pair from its slot gaps: a smooth minimum, and each slot's share.

    ``G = -eps log sum_k exp(-g_k / eps)`` with ``eps = SOFTMIN_FRACTION d_c``.
    ``G`` is a smooth function of the configuration (the four vertex-to-segment
    distances are, dead slots included), so the pair potential ``F_c U(G)`` is
    conservative; its force on slot ``k`` is ``F_c f(G) dG/dg_k`` with shares
    ``dG/dg_k = softmax(-g / eps)_k`` summing to 1: cohesion acts once per pair,
    at the closer contact points. ``G`` is at most the smallest ``g_k`` and at least
    that minus ``eps log n`` for ``n`` equal gaps (tip-to-tip contacts, where two
    slots see the same distance: their range is ``0.17 d_c`` longer).

    Args:
        gaps: slot gaps ``batch + (4,)`` [w]; masked slots hold a large finite value.
        cohesion_range: ``d_c`` [w].
    Returns:
        ``(G batch [w], shares batch + (4,))``.
    """
    eps = SOFTMIN_FRACTION * cohesion_range
    smallest = jnp.min(gaps, axis=-1, keepdims=True)
    e = jnp.exp(-(gaps - smallest) / eps)
    total = jnp.sum(e, axis=-1, keepdims=True)
    gap = smallest[..., 0] - eps * jnp.log(total[..., 0])
    return gap, e / total
