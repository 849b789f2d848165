"""One time step of one scene, and the batched step with a real rebuild branch.

``step`` reads top to bottom: integrate (forces inside) -> cohesion switch
impulses -> checks -> bookkeeping. Its contact pass evaluates the occupied
entries of the neighbour list only (:mod:`jaxdem.engine.pairs`).
``batched_step`` wraps it: insert grains -> rebuild lists -> step. Insertion and
rebuilds are decided outside ``vmap`` on predicates reduced over the batch, so
``lax.cond`` stays a branch instead of turning into a select that runs the
expensive side every step for every scene.

Between two rebuilds the step's entries and their contact history (springs, cohesive
energies and loads) stay in the flat layout of the step (:class:`History`): a run of
steps (:func:`make_batched_loop`, the runner's chunks) takes them from the ``(N, K)``
list once, at its start and after each rebuild, and puts them back before each rebuild
and at its end. A step on its own (:func:`make_step`, :func:`make_batched_step`) takes
and puts them itself. Both compute the same numbers, bit for bit: the take and the put
are copies.
"""

from __future__ import annotations

import collections
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from . import deposition, errors, integrators, pairs
from .cohesion import switch_impulse
from .forces import system_forces
from .neighbors import build, needs_rebuild
from .state import Contacts, Model, Params, SimState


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


class History(NamedTuple):
    """The step's list entries and their contact history in the flat layout, ``(P, ...)``.

    Valid while the neighbour list is (from one rebuild to the next); the ``(N, K)``
    arrays of ``Contacts`` are stale meanwhile. ``energy`` and ``load`` are None
    without cohesion.
    """

    entries: pairs.Entries
    spring: jnp.ndarray  # (P, 4) tangential springs [w]
    energy: Optional[jnp.ndarray] = None  # (P,) cohesive energy + switch debt; NaN unknown
    load: Optional[jnp.ndarray] = None  # (P, 4) cohesive loads of the last step


def take_history(model: Model, contacts: Contacts) -> History:
    """The occupied entries of ``contacts`` and their history (one scene)."""
    e = pairs.occupied(model, contacts)
    if not model.cohesion:
        return History(e, e.take(contacts.pair_spring))
    return History(e, e.take(contacts.pair_spring), e.take(contacts.pair_energy),
                   e.take(contacts.pair_load))


def put_history(model: Model, contacts: Contacts, history: History) -> Contacts:
    """``contacts`` with the history of its occupied entries set from ``history``."""
    e = history.entries
    contacts = contacts.replace(pair_spring=e.put(contacts.pair_spring, history.spring))
    if model.cohesion:
        contacts = contacts.replace(pair_energy=e.put(contacts.pair_energy, history.energy),
                                    pair_load=e.put(contacts.pair_load, history.load))
    return contacts


def make_flat_step(model: Model):
    """``step(params, state, history) -> (state, history)`` for one scene: the step on the
    flat history (``state.contacts``' history arrays are neither read nor written)."""
    advance = integrators.get(model.integrator)

    def step(params: Params, state: SimState, history: History):
        TRACES[model] += 1
        start, start_history = state, history
        contacts = state.contacts
        if model.quench:
            params = deposition.quenched(params, state)

        entries = history.entries

        def force_fn(grains):
            f = system_forces(model, params, grains, contacts, entries, history.spring)
            force, torque = deposition.locally_damped(model, params, state, grains, f.force,
                                                      f.torque)
            return force, torque, f

        grains, f = advance(force_fn, params, state.grains)
        history = history._replace(spring=f.contacts.spring)
        if model.cohesion:
            terms = f.contacts.cohesion
            grains, booked = switch_impulse(model, params, start.grains, grains, entries,
                                            history.energy, history.load, terms)
            history = history._replace(energy=booked, load=terms.load)
        state = state.replace(
            grains=grains,
            step=state.step + 1,
            touching=f.touching,
            force_residual=force_residual(model, params, grains, f.static_force),
        )
        state = _checks(params, state, f)
        state = state.replace(kinetic_energy=deposition.kinetic_energy(state))
        if model.deposition:
            state = deposition.progress(params, state)
            # a finished scene waits, frozen, while the rest of the batch runs on
            state, history = jax.tree_util.tree_map(
                lambda new, old: jnp.where(start.feed.done, old, new), (state, history),
                (start, start_history))
        return state, history

    return step


def make_step(model: Model):
    """``step(params, state) -> state`` for one scene (neighbour list assumed valid)."""
    flat = make_flat_step(model)

    def step(params: Params, state: SimState) -> SimState:
        state, history = flat(params, state, take_history(model, state.contacts))
        return state.replace(contacts=put_history(model, state.contacts, history))

    return step


def make_rebuild(model: Model):
    def rebuild(params: Params, state: SimState) -> SimState:
        return state.replace(contacts=build(model, params, state.grains, state.contacts))

    return rebuild


def make_batched_loop(model: Model):
    """``(begin, step, end)`` for a run of batched steps over a leading batch axis ``B``.

    ``begin(state) -> carry`` takes the flat history, ``step(params, carry) -> carry``
    is one batched step (insertion, rebuild, step), ``end(carry) -> state`` puts the
    history back: ``end(step(params, begin(state)))`` is :func:`make_batched_step`'s
    step, and a loop of ``step`` between one ``begin`` and one ``end`` gives the same
    numbers as a loop of that step.
    """
    step = jax.vmap(make_flat_step(model))
    insert = jax.vmap(lambda p, s: deposition.insert(model, p, s))
    take = jax.vmap(lambda c: take_history(model, c))
    put = jax.vmap(lambda c, h: put_history(model, c, h))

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

    def rebuild_flat(params, carry):
        state, history = carry
        state = rebuild(params, state.replace(contacts=put(state.contacts, history)))
        return state, take(state.contacts)

    def begin(state: SimState):
        return state, take(state.contacts)

    def end(carry) -> SimState:
        state, history = carry
        return state.replace(contacts=put(state.contacts, history))

    def batched_step(params: Params, carry):
        state, history = carry
        if model.deposition:
            # insertion leaves the lists and their history alone
            due = jnp.any(jax.vmap(deposition.due)(params, state))
            state = jax.lax.cond(due, insert, lambda p, s: s, params, state)
        # a grain just inserted has its reference endpoints far away, so it
        # triggers this rebuild before it can touch anything
        stale = jnp.any(jax.vmap(need)(params, state))
        carry = jax.lax.cond(stale, rebuild_flat, lambda p, c: c, params, (state, history))
        return step(params, *carry)

    return begin, batched_step, end


def make_batched_step(model: Model):
    """``batched_step(params, state)`` over a leading batch axis ``B``."""
    begin, step, end = make_batched_loop(model)
    return lambda params, state: end(step(params, begin(state)))
