"""Time integrators behind one interface.

An integrator is ``advance(force_fn, params, grains) -> (grains, aux)`` where
``force_fn(grains) -> (force (N, 2), torque (N,), aux)`` evaluates the forces
at the given positions and velocities (and updates contact history, returned
in ``aux``). Inactive slots have zero force and stay where they are.

- ``verlet``: velocity Verlet (kick-drift-kick). Forces that depend on velocity
  (damping, tangential springs) see the half-step velocity.
- ``gear``: Gear fifth-order predictor-corrector for second-order equations
  (Allen & Tildesley), the paper's scheme, with the coefficient ``3/20`` for
  velocity-dependent forces. ``Grains.higher`` holds the scaled third to fifth
  derivatives ``dt^k/k! d^k q/dt^k`` of ``q = (x, y, angle)``; :func:`gear_start`
  sets them from the forces at a fresh start (zeros cost the method its order).
"""

from __future__ import annotations

import jax.numpy as jnp

from .host_arrays import host_full
from .state import Grains

INTEGRATORS = ("verlet", "gear")

GEAR_CORRECTOR = (3.0 / 20.0, 251.0 / 360.0, 1.0, 11.0 / 18.0, 1.0 / 6.0, 1.0 / 60.0)


def _safe(x):
    return jnp.where(x > 0, x, 1.0)


def _accelerations(grains: Grains, force, torque):
    lin = force / _safe(grains.mass)[:, None]
    ang = torque / _safe(grains.inertia)
    act = grains.active
    return jnp.where(act[:, None], lin, 0.0), jnp.where(act, ang, 0.0)


def verlet(force_fn, params, grains: Grains):
    dt = params.dt
    act = grains.active
    v_half = grains.velocity + 0.5 * dt * grains.acceleration
    w_half = grains.angular_velocity + 0.5 * dt * grains.angular_acceleration
    moved = grains.replace(
        position=jnp.where(act[:, None], grains.position + dt * v_half, grains.position),
        angle=jnp.where(act, grains.angle + dt * w_half, grains.angle),
        velocity=v_half,
        angular_velocity=w_half,
    )
    force, torque, aux = force_fn(moved)
    acc, ang = _accelerations(moved, force, torque)
    return moved.replace(
        velocity=jnp.where(act[:, None], v_half + 0.5 * dt * acc, 0.0),
        angular_velocity=jnp.where(act, w_half + 0.5 * dt * ang, 0.0),
        acceleration=acc,
        angular_acceleration=ang,
    ), aux


def gear_init(grains: Grains) -> Grains:
    """Zero higher derivatives (a fresh start of the predictor-corrector)."""
    n = grains.angle.shape[0]
    return grains.replace(higher=host_full((n, 3, 3), 0, grains.position.dtype))


def gear_start(force_fn, dt, grains: Grains) -> Grains:
    """Higher derivatives for a fresh Gear start, from two extra force evaluations.

    Zero third to fifth derivatives (:func:`gear_init`) are a start-up error of
    order ``dt^4`` in the scaled fourth derivative, which caps the global order
    of the method at about 3.5. Here ``q^(3) = (a_+ - a_-) / 2h`` and ``q^(4) =
    (a_+ - 2 a_0 + a_-) / h^2`` with ``h = dt``, ``a_0`` the current acceleration
    (``grains.acceleration``, set beforehand) and ``a_+-`` the accelerations at
    the Taylor states ``q +- h v + h^2 a_0 / 2``, ``v +- h a_0``; ``q^(5)`` is
    left at 0. The start-up error is then ``O(dt^5)`` and the method keeps its
    order (a contact opening or closing within ``dt`` of the start spoils the
    estimate for a few steps, as any non-smooth force does).

    Args:
        force_fn: ``(grains, h) -> (force (N, 2), torque (N,))`` at a state ``h``
            seconds away (tangential springs advanced by ``v_t h``).
        dt: the time step [s].
        grains: with accelerations at the current state.
    Returns:
        ``grains`` with ``higher`` set.
    """
    act = grains.active
    q = jnp.concatenate([grains.position, grains.angle[:, None]], axis=1)
    v = jnp.concatenate([grains.velocity, grains.angular_velocity[:, None]], axis=1)
    a0 = jnp.concatenate([grains.acceleration, grains.angular_acceleration[:, None]], axis=1)

    def acceleration_at(h):
        qh, vh = q + h * v + 0.5 * h * h * a0, v + h * a0
        moved = grains.replace(position=qh[:, :2], angle=qh[:, 2], velocity=vh[:, :2],
                               angular_velocity=vh[:, 2])
        lin, ang = _accelerations(moved, *force_fn(moved, h))
        return jnp.concatenate([lin, ang[:, None]], axis=1)

    a_plus, a_minus = acceleration_at(dt), acceleration_at(-dt)
    r3 = dt**2 / 12.0 * (a_plus - a_minus)  # dt^3/3! q^(3)
    r4 = dt**2 / 24.0 * (a_plus - 2.0 * a0 + a_minus)  # dt^4/4! q^(4)
    higher = jnp.stack([r3, r4, jnp.zeros_like(r3)], axis=1)
    return grains.replace(higher=jnp.where(act[:, None, None], higher, 0.0))


def gear(force_fn, params, grains: Grains):
    dt = params.dt
    act = grains.active
    q = jnp.concatenate([grains.position, grains.angle[:, None]], axis=1)  # (N, 3)
    r1 = dt * jnp.concatenate([grains.velocity, grains.angular_velocity[:, None]], axis=1)
    r2 = 0.5 * dt**2 * jnp.concatenate(
        [grains.acceleration, grains.angular_acceleration[:, None]], axis=1)
    r3, r4, r5 = grains.higher[:, 0], grains.higher[:, 1], grains.higher[:, 2]
    # predictor: Taylor series (Pascal's triangle)
    p0 = q + r1 + r2 + r3 + r4 + r5
    p1 = r1 + 2 * r2 + 3 * r3 + 4 * r4 + 5 * r5
    p2 = r2 + 3 * r3 + 6 * r4 + 10 * r5
    p3 = r3 + 4 * r4 + 10 * r5
    p4 = r4 + 5 * r5
    p5 = r5
    predicted = grains.replace(
        position=p0[:, :2], angle=p0[:, 2], velocity=p1[:, :2] / dt, angular_velocity=p1[:, 2] / dt)
    force, torque, aux = force_fn(predicted)
    acc, ang = _accelerations(grains, force, torque)
    correction = 0.5 * dt**2 * jnp.concatenate([acc, ang[:, None]], axis=1) - p2
    c = GEAR_CORRECTOR
    out = [p + ci * correction for p, ci in zip((p0, p1, p2, p3, p4, p5), c)]
    keep = act[:, None]
    out = [jnp.where(keep, o, 0.0 if k else q) for k, o in enumerate(out)]
    return grains.replace(
        position=out[0][:, :2],
        angle=out[0][:, 2],
        velocity=out[1][:, :2] / dt,
        angular_velocity=out[1][:, 2] / dt,
        acceleration=out[2][:, :2] / (0.5 * dt**2),
        angular_acceleration=out[2][:, 2] / (0.5 * dt**2),
        higher=jnp.stack(out[3:], axis=1),
    ), aux


def get(name: str):
    return {"verlet": verlet, "gear": gear}[name]
