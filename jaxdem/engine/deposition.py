"""Feeding grains into the box inside the compiled loop, and the relaxation test.

Grains are written into the next free slot (slots are filled in order) at a
random free horizontal position of the insertion band, with a random
orientation in [0, pi) and a random velocity, from a PRNG key folded with the
step number, so a seed reproduces a run exactly. Room is checked against every
active grain: insertion runs only on the steps where some scene of the batch is
due (a batch-reduced ``lax.cond`` in :mod:`jaxdem.engine.step`), so the check costs
nothing on the other steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import errors
from .geometry import Body, segment_distance
from .state import Feed, Model, Params, SimState

_ROOM = 0.1  # [w] clearance required at insertion
_ROOM_CHUNK = 64  # grain slots per pass of the room check
_SETTLED_SPEED = 0.5  # [sqrt(g w)] grains slower than this define the surface
RELAX_FORCE = 1e-2  # relaxed: no grain's net force above this fraction of its weight


def surface_height(params: Params, state: SimState):
    """Top of the settled part of the deposit [w] (0 on an empty box).

    Settled grains touch something and move slower than ``0.5 sqrt(g w)``;
    grains still falling never raise the surface.
    """
    g = state.grains
    top = g.position[:, 1] + g.half_length * jnp.abs(jnp.sin(g.angle)) + g.radius
    speed2 = jnp.sum(g.velocity**2, axis=1)
    settled = g.active & (state.touching > 0) & (speed2 < (_SETTLED_SPEED**2) * params.gravity)
    return jnp.maximum(jnp.max(jnp.where(settled, top, 0.0)), 0.0)


def due(params: Params, state: SimState):
    """True when the scene should try to insert a grain this step."""
    return (state.feed.inserted < params.n_target) & (state.step >= state.feed.next_insert)


def insert(model: Model, params: Params, state: SimState) -> SimState:
    """Insert one grain if it is time and there is room (a no-op otherwise)."""
    feed, grains = state.feed, state.grains
    n, m = model.n_slots, model.insert_candidates
    dtype = grains.position.dtype
    is_due = due(params, state)

    key = jax.random.fold_in(feed.key, state.step)
    k_x, k_angle, k_v = jax.random.split(key, 3)
    angle = jax.random.uniform(k_angle, (m,), dtype, 0.0, jnp.pi)
    a, r = params.grain_half_length, params.grain_radius
    reach = a * jnp.abs(jnp.cos(angle)) + r + _ROOM
    u = jax.random.uniform(k_x, (m,), dtype)
    x = reach + u * (params.box_width - 2.0 * reach)
    if model.insertion == "top":
        y0 = params.insert_height
    else:
        y0 = surface_height(params, state) + params.insert_height
    if model.insertion == "fall":  # where a grain released at the top band passes
        y0 = jnp.minimum(y0, params.release_height)
    # the lowest point of the grain sits at the band height, whatever its tilt
    y = y0 + a * jnp.abs(jnp.sin(angle)) + r
    velocity = jax.random.uniform(k_v, (2,), dtype, -1.0, 1.0) * params.insert_speed
    v0 = params.release_speed
    if model.insertion == "fall":  # ... and the speed it has there
        drop = jnp.maximum(params.release_height - y0, 0.0)
        v0 = jnp.sqrt(v0 * v0 + 2.0 * params.gravity * drop)
    velocity = velocity.at[1].add(-v0)

    cand = Body(x[:, None], y[:, None], jnp.cos(angle)[:, None], jnp.sin(angle)[:, None],
                jnp.full((m, 1), a, dtype), jnp.full((m, 1), r, dtype))
    clear = _room(cand, grains, r)
    choice = jnp.argmax(clear)
    go = is_due & jnp.any(clear)

    slot = jnp.minimum(feed.inserted, n - 1)
    put = lambda arr, value: arr.at[slot].set(jnp.where(go, value, arr[slot]))  # noqa: E731
    grains = grains.replace(
        position=put(grains.position, jnp.stack([x[choice], y[choice]])),
        angle=put(grains.angle, angle[choice]),
        velocity=put(grains.velocity, velocity),
        angular_velocity=put(grains.angular_velocity, 0.0),
        acceleration=put(grains.acceleration, jnp.zeros(2, dtype)),
        angular_acceleration=put(grains.angular_acceleration, 0.0),
        half_length=put(grains.half_length, a),
        radius=put(grains.radius, r),
        mass=put(grains.mass, params.grain_mass),
        inertia=put(grains.inertia, params.grain_inertia),
        active=put(grains.active, True),
    )
    if grains.higher is not None:
        grains = grains.replace(higher=put(grains.higher, jnp.zeros((3, 3), dtype)))
    next_insert = jnp.where(go, state.step + params.feed_interval,
                            jnp.where(is_due, state.step + 1, feed.next_insert))
    feed = feed.replace(inserted=feed.inserted + go.astype(jnp.int32), next_insert=next_insert,
                        last_insert=jnp.where(go, state.step, feed.last_insert),
                        has_landed=put(feed.has_landed, False))
    return state.replace(grains=grains, feed=feed)


def _room(cand: Body, grains, r):
    """(m,) bool: no active grain closer than ``r + R_j + _ROOM`` to each candidate.

    Grains are visited in chunks of ``_ROOM_CHUNK`` slots up to the last active
    one: slots fill in order, so early in a feed, where a crowded band makes the
    insertion retry at every step, only the first chunks are checked (the test
    itself is the same for every grain).
    """
    n = grains.active.shape[0]
    size = min(_ROOM_CHUNK, n)
    pad = -n % size
    fields = [jnp.pad(f, (0, pad)) for f in (
        grains.position[:, 0], grains.position[:, 1], jnp.cos(grains.angle),
        jnp.sin(grains.angle), grains.half_length, grains.radius, grains.active)]
    last = jnp.max(jnp.where(grains.active, jnp.arange(n) + 1, 0))
    chunks = (last + size - 1) // size

    def body(carry):
        k, clear = carry
        part = [jax.lax.dynamic_slice_in_dim(f, k * size, size) for f in fields]
        other = Body(*(f[None, :] for f in part[:6]))
        dist = segment_distance(cand, other)
        ok = jnp.all((dist > r + part[5][None, :] + _ROOM) | ~part[6][None, :], axis=1)
        return k + 1, clear & ok

    start = (jnp.zeros((), chunks.dtype), jnp.ones(cand.x.shape[:1], bool))
    return jax.lax.while_loop(lambda c: c[0] < chunks, body, start)[1]


def kinetic_energy(state: SimState):
    """Mean kinetic energy per active grain, translation plus rotation [kg w^2/s^2]."""
    g = state.grains
    e = 0.5 * g.mass * jnp.sum(g.velocity**2, axis=1) + 0.5 * g.inertia * g.angular_velocity**2
    count = jnp.maximum(jnp.sum(g.active), 1)
    return jnp.sum(jnp.where(g.active, e, 0.0)) / count


def progress(params: Params, state: SimState) -> SimState:
    """Track the feeding kinetic energy and decide relaxation (after a step).

    The reference is the largest mean kinetic energy seen so far: the value
    while grains rain onto the pile, the fall of the last ones included (a mean
    over the feeding steps alone would be dominated by the first, slow grains
    when the feed is fast). Relaxed means static: fed, every grain touching
    something (the last one has landed), the mean kinetic energy below
    ``relax_threshold`` times that reference (the paper's criterion), and no
    grain with a net force above ``relax_force`` of its weight (``RELAX_FORCE``,
    or what float32 can resolve: :func:`jaxdem.protocol.scales.relax_force`), the net
    force taken without the dashpots (springs, friction within its bound,
    cohesion and weight: what holds the grain at rest). Settled is
    the same with ``quench_threshold`` for the kinetic energy and no force
    test, or ``quench_steps`` after every grain has landed whatever the kinetic
    energy (when set; counted from :attr:`Feed.landed_step`, the first step at which
    the feed has ended and every grain has touched something since its insertion,
    so no grain is quenched before its first impact); it stays set once met and
    switches the quench on (:func:`quenched`). Done is relaxed, or out of time:
    ``relax_steps`` after every grain has landed (:attr:`Feed.landed_step`), or at the
    latest ``relax_steps + fall_steps`` after the feed's end (a grain that never lands).
    """
    feed = state.feed
    ke = state.kinetic_energy
    feeding = feed.inserted < params.n_target
    just_fed = (~feeding) & (feed.feed_end_step < 0)
    feed_end = jnp.where(just_fed, state.step, feed.feed_end_step)
    reference = jnp.maximum(feed.ke_reference, ke)
    g = state.grains
    landed = jnp.all(~g.active | (state.touching > 0))
    balanced = state.force_residual < params.relax_force
    has_landed = feed.has_landed | (state.touching > 0)
    all_landed = jnp.all(~g.active | has_landed)
    landed_step = jnp.where((feed.landed_step < 0) & (~feeding) & all_landed, state.step,
                            feed.landed_step)
    late = ((params.quench_steps >= 0) & (landed_step >= 0)
            & (state.step - landed_step >= params.quench_steps))
    settled = ((~feeding) & landed & (ke < params.quench_threshold * reference)) | late
    relaxed = (~feeding) & landed & balanced & (ke < params.relax_threshold * reference)
    # the allowance runs from the landing of the last grain (the fall from the top of a
    # tall box is not relaxation time), at the latest from the feed's end plus the fall
    relaxing = (landed_step >= 0) & (state.step - landed_step >= params.relax_steps)
    backstop = state.step - feed_end >= params.relax_steps + params.fall_steps
    out_of_time = (~feeding) & (relaxing | backstop)
    state = _stalled(params, state, feeding)
    first = settled & ~feed.settled
    feed = feed.replace(ke_reference=reference, feed_end_step=feed_end, has_landed=has_landed,
                        landed_step=landed_step,
                        settled=feed.settled | settled,
                        settle_step=jnp.where(first, state.step, feed.settle_step),
                        relaxed=feed.relaxed | relaxed,
                        done=feed.done | relaxed | out_of_time)
    return state.replace(feed=feed)


def _stalled(params: Params, state: SimState, feeding) -> SimState:
    """Record a feed that has found no room for ``stall_steps`` (the pile has grown into
    the insertion band): the runner stops with this error instead of waiting forever."""
    stalled = feeding & (state.step - state.feed.last_insert > params.stall_steps)
    new = (state.error == 0) & stalled
    value = ((state.step - state.feed.last_insert) * params.dt).astype(state.error_value.dtype)
    return state.replace(
        error=jnp.where(new, errors.FEED_STALLED, state.error),
        error_step=jnp.where(new, state.step, state.error_step),
        error_grain=jnp.where(new, state.feed.inserted, state.error_grain),
        error_value=jnp.where(new, value, state.error_value))


def quenched(params: Params, state: SimState) -> Params:
    """The contact damping of this step: ``quench_damping`` times the scene's once
    the deposit has settled (:attr:`Feed.settled`), the scene's before."""
    boost = jnp.where(state.feed.settled, params.quench_damping, 1.0)
    return params.replace(gamma_n=params.gamma_n * boost, gamma_t=params.gamma_t * boost)


def locally_damped(model: Model, params: Params, state: SimState, grains, force, torque):
    """Cundall's local non-viscous damping (``Scene.quench_local_damping``, ``alpha``):
    each component of the net force ``(N, 2)`` and the torque ``(N,)`` scaled by ``1 -
    alpha sign(F v)``, ``v`` the velocity (angular velocity) of ``grains`` (Verlet: the
    half-step one). In a deposition it acts once settled, with the quench; in an
    explicit configuration from the start. Over an oscillation in any potential it
    keeps ``(1 - alpha) / (1 + alpha)`` of the kinetic energy per half cycle, whatever
    the frequency or the mode (a bonded cluster rocking as a rigid body included);
    under a steady force it scales the acceleration by ``1 - alpha`` without imposing
    a terminal speed (a toppling rod topples, slower). Without it in the model
    (``Model.local_damping``) the forces come back untouched and nothing is compiled."""
    if not model.local_damping:
        return force, torque
    alpha = params.local_damping
    if model.deposition:
        alpha = jnp.where(state.feed.settled, alpha, 0.0)

    def damp(f, v):
        return f * (1.0 - alpha * jnp.sign(f * v))

    return damp(force, grains.velocity), damp(torque, grains.angular_velocity)


def empty_feed(seed: int, n_slots: int) -> Feed:
    return Feed(
        key=jax.random.PRNGKey(seed),
        inserted=jnp.array(0, jnp.int32),
        next_insert=jnp.array(0, jnp.int32),
        last_insert=jnp.array(0, jnp.int32),
        ke_reference=jnp.array(0.0),
        feed_end_step=jnp.array(-1, jnp.int32),
        has_landed=jnp.zeros((n_slots,), bool),
        landed_step=jnp.array(-1, jnp.int32),
        settled=jnp.array(False),
        settle_step=jnp.array(-1, jnp.int32),
        relaxed=jnp.array(False),
        done=jnp.array(False),
    )
