"""One time step of one scene, and the batched step with a real rebuild branch.

``step`` reads top to bottom: integrate (forces inside) -> cohesion switch
impulses -> checks -> bookkeeping. Its contact pass evaluates the occupied
entries of the neighbour list only (:mod:`jaxdem.engine.pairs`).
``batched_step`` wraps it: insert grains -> rebuild lists -> step. Insertion and
rebuilds are decided outside ``vmap`` on predicates reduced over the batch, so
``lax.cond`` stays a branch instead of turning into a select that runs the
expensive side every step for every scene.
"""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp

from . import deposition, errors, integrators, pairs
from .cohesion import switch_impulse
from .forces import system_forces
from .neighbors import build, needs_rebuild
from .state import Model, Params, SimState


TRACES = collections.Counter()  # model -> times its step was traced (tests: once per run)


def _checks(params: Params, state: SimState, f) -> SimState:
    """Record the first blow-up: non-finite values, deep overlap, crossing cores
    (``f``: the step's :class:`~jaxdem.engine.forces.SystemForces`)."""
    g = state.grains
    finite = jnp.all(jnp.isfinite(g.position), axis=1) & jnp.all(jnp.isfinite(g.velocity), axis=1)
    bad_finite = g.active & ~finite
    overlap = jnp.where(g.active, f.deepest, -jnp.inf)
    crossing = f.crossing
    codes = jnp.array([errors.NON_FINITE, errors.DEEP_OVERLAP, errors.CROSSING], jnp.int32)
    flags = jnp.stack([bad_finite, overlap > params.overlap_limit, crossing & g.active])
    any_flag = jnp.any(flags, axis=1)
    kind = jnp.argmax(any_flag)
    grain = jnp.argmax(flags[kind])
    value = jnp.where(kind == 1, overlap[grain], 0.0).astype(state.error_value.dtype)
    new = (state.error == 0) & jnp.any(any_flag)
    return state.replace(
        error=jnp.where(new, codes[kind], state.error),
        error_step=jnp.where(new, state.step, state.error_step),
        error_grain=jnp.where(new, grain.astype(jnp.int32), state.error_grain),
        error_value=jnp.where(new, value, state.error_value),
    )


def force_residual(model: Model, params: Params, grains, force):
    """Largest ``|net force| / (m g)`` over the active grains (``|F| / m`` without gravity).

    The step passes the force without the dashpots (``SystemForces.static_force``):
    what holds a grain at rest, so that a grain held up by its damping forces while
    it creeps is not counted as balanced."""
    g = params.gravity if model.gravity else jnp.ones_like(params.gravity)
    ratio = jnp.hypot(force[:, 0], force[:, 1]) / (grains.mass * g)
    return jnp.max(jnp.where(grains.active, ratio, 0.0), initial=0.0)


def make_step(model: Model):
    """``step(params, state) -> state`` for one scene (neighbour list assumed valid)."""
    advance = integrators.get(model.integrator)

    def step(params: Params, state: SimState) -> SimState:
        TRACES[model] += 1
        start = state
        contacts = state.contacts
        if model.quench:
            params = deposition.quenched(params, state)

        entries = pairs.occupied(model, contacts)

        def force_fn(grains):
            f = system_forces(model, params, grains, contacts, entries)
            force, torque = deposition.locally_damped(model, params, state, grains, f.force,
                                                      f.torque)
            return force, torque, f

        grains, f = advance(force_fn, params, state.grains)
        contacts = contacts.replace(pair_spring=entries.put(contacts.pair_spring,
                                                            f.contacts.spring))
        if model.cohesion:
            terms = f.contacts.cohesion
            grains, booked = switch_impulse(model, params, start.grains, grains, entries,
                                            entries.take(contacts.pair_energy),
                                            entries.take(contacts.pair_load), terms)
            contacts = contacts.replace(pair_energy=entries.put(contacts.pair_energy, booked),
                                        pair_load=entries.put(contacts.pair_load, terms.load))
        state = state.replace(
            grains=grains,
            contacts=contacts,
            step=state.step + 1,
            touching=f.touching,
            force_residual=force_residual(model, params, grains, f.static_force),
        )
        state = _checks(params, state, f)
        state = state.replace(kinetic_energy=deposition.kinetic_energy(state))
        if model.deposition:
            state = deposition.progress(params, state)
            # a finished scene waits, frozen, while the rest of the batch runs on
            state = jax.tree_util.tree_map(
                lambda new, old: jnp.where(start.feed.done, old, new), state, start)
        return state

    return step


def make_rebuild(model: Model):
    def rebuild(params: Params, state: SimState) -> SimState:
        return state.replace(contacts=build(model, params, state.grains, state.contacts))

    return rebuild


def make_batched_step(model: Model):
    """``batched_step(params, state)`` over a leading batch axis ``B``."""
    step = jax.vmap(make_step(model))
    insert = jax.vmap(lambda p, s: deposition.insert(model, p, s))
    keep = lambda p, s: s  # noqa: E731

    def need(params, state):
        return needs_rebuild(state.grains, state.contacts, params.skin)

    def rebuild_own(params, state):
        # every scene keeps its own rebuild schedule (the one it has alone), so a
        # scene's trajectory does not depend on the rest of the batch, bit for bit
        fresh = build(model, params, state.grains, state.contacts)
        stale = need(params, state)
        contacts = jax.tree_util.tree_map(lambda new, old: jnp.where(stale, new, old), fresh,
                                          state.contacts)
        return state.replace(contacts=contacts)

    rebuild = jax.vmap(rebuild_own)

    def batched_step(params: Params, state: SimState) -> SimState:
        if model.deposition:
            due = jnp.any(jax.vmap(deposition.due)(params, state))
            state = jax.lax.cond(due, insert, keep, params, state)
        # a grain just inserted has its reference endpoints far away, so it
        # triggers this rebuild before it can touch anything
        stale = jnp.any(jax.vmap(need)(params, state))
        state = jax.lax.cond(stale, rebuild, keep, params, state)
        return step(params, state)

    return batched_step
