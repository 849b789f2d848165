"""The conservative cohesion switch: an impulse wherever a step's cohesive work is off.

The cohesive pair force ``F_c f(G)`` derives from the potential ``F_c U(G)``
(:mod:`jaxdem.engine.contact`), but a step integrates it by the trapezoid rule: the
work done on a pair over a step of velocity Verlet is ``(Q_0 + Q_1) . dq / 2``
with ``Q`` the pair's cohesive load (force on ``i``, torques on ``i`` and ``j``)
at the two ends of the step and ``dq`` the displacement of the two bodies. That
is exact while ``U`` is linear along the step, and off by ``O(F_c v dt)`` where
the step crosses the ramp of the range (a falling grain crosses several ``d_c``
per step) or where the pull passes from one contact point to another (a rod
rocking on its two ends). After each step the difference

    dE = E_0 - E_1 - (Q_0 + Q_1) . dq / 2       (E: the pair's cohesive energy)

is put into the pair's kinetic energy by an impulse ``J`` along the normal of its
main contact point:

    J^2 / (2 m*) + J v_n = dE,   1/m* = 1/m_i + 1/m_j + (l_i x n)^2 / I_i + (l_j x n)^2 / I_j,

with the root that vanishes with ``dE``. Where the normal motion has less than
``-dE`` to give, the relative normal velocity is stopped (``J = -m* v_n``) and the
part not taken, ``dE + m* v_n^2 / 2 < 0``, is owed: it is booked with the pair's
energy (``E_1`` plus the debt is stored), so the next step's ``dE`` asks for it
again until the pair's motion pays it. Without the debt the correction is a
ratchet: a gain is always given, a loss only as far as ``v_n`` allows, so a grain
vibrating in a contact whose ``dE`` swings both ways each period (``contact``
sharing: slot weights that change with the configuration) is driven at the
contact frequency, and no damping brings the pile to rest. ``+J`` on ``i`` and
``-J`` on ``j`` at one point: momentum and angular momentum are kept. What
remains is velocity Verlet's bounded energy oscillation (``dt^2 F^2 / 8 m``).
"""

from __future__ import annotations

import jax.numpy as jnp

from .forces import CohesionTerms
from .pairs import Entries, whole_list
from .state import Contacts, Grains, Model, Params

ROUNDOFF = 64.0  # corrections below this many ulps of the pair's energy scale are dropped


def _pair_work(model: Model, start: Grains, end: Grains, row, other, old_load, new_load):
    """Trapezoid work of the cohesive loads over the step, per entry [kg w^2/s^2]."""
    n = model.n_slots
    is_grain = other < n
    j = jnp.minimum(other, n - 1)
    dx = end.position - start.position
    dth = end.angle - start.angle
    ddx = dx[row, 0] - jnp.where(is_grain, dx[j, 0], 0.0)
    ddy = dx[row, 1] - jnp.where(is_grain, dx[j, 1], 0.0)
    dthj = jnp.where(is_grain, dth[j], 0.0)
    q = 0.5 * (old_load + new_load)
    return q[..., 0] * ddx + q[..., 1] * ddy + q[..., 2] * dth[row] + q[..., 3] * dthj


def cohesion_impulse(model: Model, params: Params, start: Grains, grains: Grains,
                     contacts: Contacts, terms: CohesionTerms) -> Grains:
    """Velocities after the switch impulses of one step, over the whole ``(N, K)`` list.

    Args:
        start, grains: the grains at the start and at the end of the step.
        contacts: the list with the pairs' cohesive energies and loads of the start of
            the step (``pair_energy`` NaN: a pair new to the list, left alone).
        terms: the cohesion terms of the forces at the end of the step, (N, K).
    Returns:
        ``(grains, booked)``: ``grains`` with velocities and angular velocities
        corrected, and the energy to store for the next step, (N, K) [kg w^2/s^2]:
        the pair's cohesive energy plus what the impulse could not take (<= 0).
    """
    return switch_impulse(model, params, start, grains, whole_list(model, contacts),
                          contacts.pair_energy, contacts.pair_load, terms)


def switch_impulse(model: Model, params: Params, start: Grains, grains: Grains, e: Entries,
                   old, old_load, terms: CohesionTerms) -> Grains:
    """:func:`cohesion_impulse` over the list entries ``e`` (batch shape of ``e.other``).

    ``old`` and ``old_load`` (batch, batch + (4,)) are the entries' stored energies
    and loads of the start of the step, ``terms`` the cohesion terms (batch) at its
    end. Returns the corrected grains and the entries' energies to store (batch).
    """
    n = model.n_slots
    row, other = e.row, e.other
    is_grain = other < n
    j = jnp.minimum(other, n - 1)
    pos, vel, omega = grains.position, grains.velocity, grains.angular_velocity
    inv_m = 1.0 / grains.mass
    inv_i = 1.0 / grains.inertia
    nx, ny = terms.nx, terms.ny
    lix, liy = terms.px - pos[row, 0], terms.py - pos[row, 1]
    ljx, ljy = terms.px - pos[j, 0], terms.py - pos[j, 1]
    arm_i = lix * ny - liy * nx  # l x n
    arm_j = ljx * ny - ljy * nx
    inv_mass = (inv_m[row] + inv_i[row] * arm_i**2
                + jnp.where(is_grain, inv_m[j] + inv_i[j] * arm_j**2, 0.0))
    vix = vel[row, 0] - omega[row] * liy
    viy = vel[row, 1] + omega[row] * lix
    vjx = jnp.where(is_grain, vel[j, 0] - omega[j] * ljy, 0.0)
    vjy = jnp.where(is_grain, vel[j, 1] + omega[j] * ljx, 0.0)
    v_n = (vix - vjx) * nx + (viy - vjy) * ny  # > 0 separating

    known = jnp.isfinite(old)
    exact = jnp.where(known, old, terms.energy) - terms.energy
    work = _pair_work(model, start, grains, row, other, old_load, terms.load)
    energy = jnp.where(known & (terms.force > 0), exact - work, 0.0)
    # below the round-off of the energies and of the work (F_c times the coordinate
    # spacing: float32 at rest) a correction would only feed noise in; a real
    # crossing is O(F_c v dt), far above it
    eps = jnp.finfo(energy.dtype).eps
    extent = jnp.maximum(jnp.max(jnp.abs(pos), axis=1), 1.0)[row]
    resolution = ROUNDOFF * eps * (jnp.abs(terms.energy) + jnp.abs(jnp.where(known, old, 0.0))
                                   + terms.force * extent)
    energy = jnp.where(jnp.abs(energy) > resolution, energy, 0.0)

    m_star = 1.0 / inv_mass
    disc = v_n * v_n + 2.0 * energy * inv_mass
    positive = disc > 0  # double where: no sqrt(0) in a gradient
    root = jnp.where(positive, jnp.sqrt(jnp.where(positive, disc, 1.0)), 0.0)
    # J = m* (-v_n + sign(v_n) root): the root that vanishes with the energy
    sign = jnp.where(v_n >= 0, 1.0, -1.0)
    impulse = jnp.where(disc >= 0, m_star * (sign * root - v_n), -m_star * v_n)
    impulse = jnp.where((energy != 0) & grains.active[row], impulse, 0.0)
    # kinetic energy the impulse puts in: all of ``energy`` where the root exists,
    # -m* v_n^2 / 2 where the normal motion has less to give
    given = jnp.where(disc >= 0, energy, -0.5 * m_star * v_n * v_n)
    given = jnp.where(impulse != 0, given, 0.0)
    owed = energy - given  # <= 0: what the pair still has to give back

    jx, jy = impulse * nx, impulse * ny
    # the partner's share, gathered in a fixed order (no scatter)
    back = jnp.stack([-jx, -jy, -impulse * arm_j], axis=-1)
    own, back = e.sums(jnp.stack([jx, jy, impulse * arm_i], axis=-1),
                       jnp.where(is_grain[..., None], back, 0.0))
    dvx = own[:, 0] * inv_m
    dvy = own[:, 1] * inv_m
    dw = own[:, 2] * inv_i
    dvx = dvx + back[:, 0] * inv_m
    dvy = dvy + back[:, 1] * inv_m
    dw = dw + back[:, 2] * inv_i
    act = grains.active
    corrected = grains.replace(
        velocity=jnp.where(act[:, None], vel + jnp.stack([dvx, dvy], axis=-1), vel),
        angular_velocity=jnp.where(act, omega + dw, omega))
    return corrected, terms.energy + owed
