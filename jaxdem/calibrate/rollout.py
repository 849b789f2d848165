"""A pure, reverse-differentiable rollout of one scene.

``rollout(model, params, state, n_steps)`` advances ``n_steps`` steps of
:func:`jaxdem.engine.step.make_step` inside ``lax.scan`` and can be differentiated
with ``jax.grad`` with respect to any float leaf of :class:`~jaxdem.engine.state.Params`
(``params.replace(gamma_n=...)``) or of the initial state.

Neighbour lists are kept out of the gradient (SPEC 5, NOTES):

- by default the list built before the call is used for the whole horizon; the
  skin must cover every endpoint displacement of the horizon
  (:func:`required_skin`). Each step records whether some endpoint has moved
  more than ``skin / 2`` since the build (``Rollout.stale``): the forces may
  then miss a contact, and :func:`check` raises on the host.
- ``rebuild_every=R`` rebuilds the list every ``R`` steps on a fixed schedule
  (no ``lax.cond``, so it stays a straight line under ``vmap`` and ``grad``).
  The rebuild sees the grains through ``stop_gradient``: the list is integer
  bookkeeping, and the springs carried across it stay differentiable (they are
  moved by a 0/1 matching matrix, a linear map).

Memory: without checkpointing reverse mode stores the residuals of every step,
linear in ``n_steps``. ``checkpoint_every=C`` runs a nested scan: an outer scan
over ``n_steps / C`` segments, each segment (an inner scan of ``C`` steps)
wrapped in ``jax.checkpoint``. Only the segment boundaries are stored and one
segment is rematerialised at a time in the backward pass, so memory goes as
``n_steps / C + C`` (minimal, ``~2 sqrt(n_steps)``, at ``C = sqrt(n_steps)``,
which ``checkpoint_every="sqrt"`` picks) for about one extra forward pass.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from ..engine.errors import CapacityError, SimulationError
from ..engine.neighbors import build, needs_rebuild
from ..engine.state import Model, Params, SimState
from ..engine.step import make_step


class StaleNeighborListError(RuntimeError):
    """The fixed neighbour list of a differentiable rollout went stale."""


class Rollout(NamedTuple):
    """Result of :func:`rollout` (leaves gain a leading axis under ``vmap``)."""

    state: SimState  # final state
    stale: jnp.ndarray  # bool: an endpoint moved > skin/2 from its list reference at some step
    overflow: jnp.ndarray  # bool: a scheduled rebuild overflowed the list, pair or cell capacity


def _steps(step_fn, params: Params, carry, length: int):
    """``length`` steps in one ``lax.scan``; the stale flag is or-ed at every step."""

    def body(c, _):
        state, stale = c
        state = step_fn(params, state)
        stale = stale | needs_rebuild(state.grains, state.contacts, params.skin)
        return (state, stale), None

    return jax.lax.scan(body, carry, None, length=length)[0]


def _rebuild(model: Model, params: Params, state: SimState) -> SimState:
    """Rebuild the list with the gradient stopped on everything but the springs."""
    grains = jax.lax.stop_gradient(state.grains)
    fixed = jax.lax.stop_gradient(params)
    return state.replace(contacts=build(model, fixed, grains, state.contacts))


def _block_runner(model: Model, step_fn, rebuild_every: Optional[int]):
    """``run(params, carry, length)``: ``length`` steps, rebuilding every ``rebuild_every``."""

    def run(params, carry, length):
        if rebuild_every is None:
            return _steps(step_fn, params, carry, length)

        def block(c, n):
            state, stale = c
            return _steps(step_fn, params, (_rebuild(model, params, state), stale), n)

        n_blocks, rest = divmod(length, rebuild_every)
        if n_blocks:
            carry = jax.lax.scan(lambda c, _: (block(c, rebuild_every), None), carry, None,
                                 length=n_blocks)[0]
        if rest:
            carry = block(carry, rest)
        return carry

    return run


def segment_length(n_steps: int, checkpoint_every: Union[int, str, None],
                   rebuild_every: Optional[int] = None) -> Optional[int]:
    """Checkpoint segment length: ``"sqrt"`` picks ``ceil(sqrt(n_steps))``; rounded up
    to a multiple of ``rebuild_every`` so that rebuilds keep their global schedule."""
    if checkpoint_every is None:
        return None
    if checkpoint_every == "sqrt":
        c = max(1, int(math.ceil(math.sqrt(n_steps))))
    else:
        c = int(checkpoint_every)
        if c < 1:
            raise ValueError(f"checkpoint_every: must be >= 1, got {checkpoint_every}")
    if rebuild_every:
        c = rebuild_every * max(1, int(math.ceil(c / rebuild_every)))
    return c


def rollout(model: Model, params: Params, state: SimState, n_steps: int,
            checkpoint_every: Union[int, str, None] = None,
            rebuild_every: Optional[int] = None) -> Rollout:
    """Advance one scene ``n_steps`` steps, differentiably.

    Args:
        model: static configuration (no deposition: grains are not inserted).
        params: per-scene constants; float leaves may be traced.
        state: a state with a valid neighbour list (``prepare_configuration``
            builds one).
        n_steps: horizon (static Python int).
        checkpoint_every: ``None`` (store every step), an int ``C`` (segments of
            ``C`` steps rematerialised in the backward pass) or ``"sqrt"``.
        rebuild_every: ``None`` (one list for the horizon) or a rebuild period
            in steps (rebuilds out of the gradient, on a fixed schedule).
    Returns:
        :class:`Rollout` with the final state and the stale/overflow flags;
        pass it to :func:`check` on the host.
    """
    if model.deposition:
        raise ValueError("rollout: depositions insert grains inside the loop; prepare the "
                         "grains with prepare_configuration instead")
    n_steps = int(n_steps)
    if n_steps < 0:
        raise ValueError(f"n_steps: must be >= 0, got {n_steps}")
    if rebuild_every is not None and int(rebuild_every) < 1:
        raise ValueError(f"rebuild_every: must be >= 1, got {rebuild_every}")
    rebuild_every = None if rebuild_every is None else int(rebuild_every)
    run = _block_runner(model, make_step(model), rebuild_every)
    carry = (state, jnp.asarray(False))
    seg = segment_length(n_steps, checkpoint_every, rebuild_every)
    if seg is None or seg >= n_steps:
        carry = run(params, carry, n_steps)
    else:
        segment = jax.checkpoint(lambda p, c, n: run(p, c, n), static_argnums=(2,))
        n_seg, rest = divmod(n_steps, seg)
        carry = jax.lax.scan(lambda c, _: (segment(params, c, seg), None), carry, None,
                             length=n_seg)[0]
        if rest:
            carry = segment(params, carry, rest)
    final, stale = carry
    return Rollout(final, stale, final.contacts.overflow)


def check(result: Rollout, what: str = "rollout") -> Rollout:
    """Raise on the host if the rollout blew up, went stale or overflowed.

    Works on batched results (any leading axes). Returns ``result`` unchanged.
    """
    state = result.state
    err = np.asarray(state.error).reshape(-1)
    if np.any(err != 0):
        b = int(np.argmax(err != 0))
        pick = lambda x: np.asarray(x).reshape(-1)[b]  # noqa: E731
        raise SimulationError(int(err[b]), int(pick(state.error_step)),
                              int(pick(state.error_grain)), float(pick(state.error_value)),
                              f"{what}: differentiable rollout",
                              batch_index=b if err.size > 1 else None)
    if bool(np.any(np.asarray(result.overflow))):
        raise CapacityError(f"{what}: a scheduled rebuild overflowed the neighbour list, its "
                            "pair list or a cell; raise Scene.neighbor_capacity, or the "
                            "model's pair_capacity (Model.with_capacity)")
    if bool(np.any(np.asarray(result.stale))):
        raise StaleNeighborListError(
            f"{what}: a core endpoint moved more than skin/2 since the neighbour list was "
            "built, so contacts may be missing: raise Scene.skin (see required_skin), "
            "shorten the horizon or pass rebuild_every")
    return result


def required_skin(params: Params, state: SimState, n_steps: int, safety: float = 1.5) -> float:
    """A skin [w] for a list that must last ``n_steps`` steps (host-side estimate).

    Free-flight bound per grain ``(|v| + a |omega|) T + g T^2 / 2`` with ``T =
    n_steps dt``, at the largest speed of any grain (collisions can hand speed
    on), doubled (the list holds while endpoints move less than ``skin / 2``)
    and times ``safety``. Conservative for supported grains (it counts the
    free fall); :func:`check` catches whatever it underestimates.
    """
    g = state.grains
    t = float(n_steps) * float(params.dt)
    speed = np.sqrt(np.sum(np.asarray(g.velocity) ** 2, axis=1))
    spin = np.abs(np.asarray(g.angular_velocity)) * np.asarray(g.half_length)
    active = np.asarray(g.active)
    vmax = float(np.max(np.where(active, speed + spin, 0.0), initial=0.0))
    move = vmax * t + 0.5 * float(params.gravity) * t * t
    return 2.0 * safety * move
