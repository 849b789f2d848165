"""From a :class:`~jaxdem.protocol.scene.Scene` (SI units) to the compiled world.

Internal unit system: length = grain width ``w``, time = second, mass = kg.
Hence forces are in ``kg w / s^2`` (``w`` newtons), Hertz stiffness becomes
``k_n sqrt(w)``, gravity ``g / w`` widths per second squared. 2D stresses in
``kg / s^2`` are the same number in SI (N/m), whatever ``w`` is.

The scene's derived scales (grain constants, box geometry, time step, what
float32 resolves) live in :mod:`jaxdem.protocol.scales` and are re-exported here.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..engine import integrators, pairs
from ..engine.deposition import empty_feed, locally_damped
from ..engine.errors import MAX_OVERLAP
from ..engine.forces import system_forces
from ..engine.host_arrays import host_full, host_stack
from ..engine.neighbors import build, empty_contacts, resized
from .scales import (OVERLAP_RULE, TimeStep, box_geometry,  # noqa: F401 (re-exported)
                     check_precision, dynamic_overlap, fall_steps, feed_rate, float32_spacing,
                     grain_constants, relax_force, release_height, resting_overlap,
                     time_step, warn_unstable)
from .presets import projection
from .scene import ConfigError, Scene
from .shapes import stadium_area, stadium_inertia
from ..engine.state import Grains, Model, Params, SimState

PARK = -10.0  # [w] where empty slots wait


@dataclasses.dataclass(frozen=True)
class Wall:
    """A fixed spherocylinder wall between two core endpoints [w]."""

    start: tuple
    end: tuple
    radius: float = 0.5
    cohesive: bool = True


class Simulation(NamedTuple):
    model: Model
    params: Params
    state: SimState


STALL_TIME = 0.5  # [s] a feed with no room for this long (and 20 intervals) stops the run


def dtype_of(scene: Scene):
    if scene.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


def default_capacity(scene: Scene) -> int:
    """Neighbours per grain before anything is measured (the list grows on overflow)."""
    return scene.neighbor_capacity or (10 if scene.aspect_ratio < 4 else 12)


def _cell_capacity(cell, area):
    return int(math.ceil(1.5 * cell * cell / area)) + 4


def box_walls(scene: Scene, top: float) -> list:
    """Bottom and side walls: long fixed spherocylinders, inner faces at y=0, x=0, x=W."""
    W, r = scene.box_width, 0.5
    reach = W + top + 10.0
    cohesive = scene.wall_cohesion
    return [
        Wall((-reach, -r), (W + reach, -r), r, cohesive),
        Wall((-r, -reach), (-r, 2.0 * top + 10.0), r, cohesive),
        Wall((W + r, -reach), (W + r, 2.0 * top + 10.0), r, cohesive),
    ]


def make_params(scene: Scene, walls: Sequence[Wall], dt: float, cell_size: float,
                band: float) -> Params:
    dtype = dtype_of(scene)
    w = scene.width
    k = scene.k_n * math.sqrt(w)
    mass, inertia, _ = grain_constants(scene)
    start = np.array([wl.start for wl in walls], float).reshape(-1, 2)
    end = np.array([wl.end for wl in walls], float).reshape(-1, 2)
    axis = end - start
    length = np.linalg.norm(axis, axis=1)
    unit = axis / np.where(length > 0, length, 1.0)[:, None]
    centre = 0.5 * (start + end)
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    interval = max(1, int(round(1.0 / (feed_rate(scene) * dt))))
    return Params(
        k_n=f(k), k_t=f(scene.kt_over_kn * k), gamma_n=f(scene.gamma_n_over_gamma_t * scene.gamma_t),
        gamma_t=f(scene.gamma_t), mu=f(scene.mu),
        cohesion_acceleration=f(scene.bond_number * scene.gravity / w),
        cohesion_range=f(scene.cohesion_range), gravity=f(scene.gravity / w), dt=f(dt),
        skin=f(scene.skin), cell_size=f(cell_size),
        overlap_limit=f(max(MAX_OVERLAP, 2.0 * time_step(scene).max_overlap)),
        wall_x=f(centre[:, 0]), wall_y=f(centre[:, 1]), wall_ux=f(unit[:, 0]), wall_uy=f(unit[:, 1]),
        wall_a=f(0.5 * length), wall_r=f([wl.radius for wl in walls]),
        wall_cohesion=f([1.0 if wl.cohesive else 0.0 for wl in walls]),
        grain_half_length=f(scene.half_length), grain_radius=f(scene.radius), grain_mass=f(mass),
        grain_inertia=f(inertia), box_width=f(scene.box_width), insert_height=f(band),
        release_height=f(release_height(scene)),
        feed_interval=jnp.asarray(interval, jnp.int32), insert_speed=f(scene.insert_speed / w),
        release_speed=f(scene.release_speed / w),
        stall_steps=jnp.asarray(max(20 * interval, int(math.ceil(STALL_TIME / dt))), jnp.int32),
        n_target=jnp.asarray(scene.n_grains, jnp.int32), relax_threshold=f(scene.relax_threshold),
        relax_force=f(relax_force(scene, box_geometry(scene)[1])),
        relax_steps=jnp.asarray(max(1, int(math.ceil(scene.max_relax_time / dt))), jnp.int32),
        fall_steps=jnp.asarray(fall_steps(scene, dt), jnp.int32),
        quench_damping=f(scene.quench_damping), quench_threshold=f(scene.quench_threshold),
        quench_steps=jnp.asarray(
            int(math.ceil(scene.quench_after / dt))
            if scene.quench_after > 0 else -1, jnp.int32),
        local_damping=f(scene.quench_local_damping),
    )


def _empty_grains(n: int, dtype, gear: bool) -> Grains:
    z = lambda shape, dtype: host_full(shape, 0, dtype)  # noqa: E731
    grains = Grains(
        position=host_full((n, 2), PARK, dtype), angle=z((n,), dtype), velocity=z((n, 2), dtype),
        angular_velocity=z((n,), dtype), acceleration=z((n, 2), dtype),
        angular_acceleration=z((n,), dtype), half_length=z((n,), dtype), radius=z((n,), dtype),
        mass=host_full((n,), 1, dtype), inertia=host_full((n,), 1, dtype), active=z((n,), bool),
    )
    return integrators.gear_init(grains) if gear else grains


def _initial_state(model: Model, grains: Grains, seed: int, dtype) -> SimState:
    feed = empty_feed(seed, grains.active.shape[0])
    feed = feed.replace(ke_reference=jnp.asarray(0.0, dtype))
    return SimState(
        grains=grains, contacts=empty_contacts(model, dtype), feed=feed,
        step=jnp.array(0, jnp.int32), kinetic_energy=jnp.asarray(0.0, dtype),
        touching=host_full((model.n_slots,), 0, jnp.int32),
        force_residual=jnp.asarray(jnp.inf, dtype),
        error=jnp.array(0, jnp.int32), error_step=jnp.array(-1, jnp.int32),
        error_grain=jnp.array(-1, jnp.int32), error_value=jnp.asarray(0.0, dtype),
    )


def _static_model(scene: Scene, n_slots, n_walls, cell_size, top, deposition, gravity=True):
    nx = int(math.ceil(scene.box_width / cell_size)) + 1
    ny = int(math.ceil(top / cell_size)) + 1
    return Model(
        n_slots=n_slots, capacity=default_capacity(scene),
        cell_capacity=_cell_capacity(cell_size, scene.grain_area), grid_shape=(nx, ny),
        n_walls=n_walls, integrator=scene.integrator, cohesion=scene.bond_number > 0,
        cohesion_sharing=scene.cohesion_sharing,
        tangential_spring=scene.tangential_spring,
        friction=scene.mu > 0 and scene.kt_over_kn > 0,
        damping=scene.gamma_t > 0 and scene.gamma_n_over_gamma_t > 0,
        gravity=gravity and scene.gravity > 0, deposition=deposition, insertion=scene.insertion,
        quench=deposition and scene.quench_damping != 1.0 and scene.gamma_t > 0,
        local_damping=scene.quench_local_damping > 0,
    )


def prepare_deposition(scene: Scene) -> Simulation:
    """The paper's deposition: empty box, grains fed inside the compiled loop."""
    model, params = _deposition_parts(scene)
    return _deposition_state(scene, model, params)


QUENCH_STABILITY = 0.5  # largest gamma_n dt of the quenched dashpot (explicit steps: < 2)


def check_quench(scene: Scene, dt: float = 0.0):
    """Refuse a quench whose dashpot the explicit step (``dt``, else the scene's) cannot
    integrate."""
    dt = dt or time_step(scene).dt
    rate = scene.quench_damping * scene.gamma_n_over_gamma_t * scene.gamma_t * dt
    if scene.quench_damping > 1.0 and rate > QUENCH_STABILITY:
        raise ConfigError(
            f"quench_damping: the quenched normal damping rate times the time step is "
            f"{rate:.2g} (> {QUENCH_STABILITY}): the step would be unstable; lower it to at "
            f"most {scene.quench_damping * QUENCH_STABILITY / rate:.3g}")


def _deposition_parts(scene: Scene):
    ts = time_step(scene)
    warn_unstable(scene, ts)
    check_quench(scene, ts.dt)
    band, top = box_geometry(scene)
    check_precision(scene, top)
    cell = scene.aspect_ratio + scene.skin
    walls = box_walls(scene, top)
    model = _static_model(scene, scene.n_grains, len(walls), cell, top, deposition=True)
    # a long run's pair list starts at one entry per slot and grows with the pile
    steps = projection(scene).steps
    model = model.with_capacity(pair_capacity=pairs.feed_start(model, steps))
    return model, make_params(scene, walls, ts.dt, cell, band)


def _deposition_state(scene: Scene, model: Model, params: Params) -> Simulation:
    dtype = dtype_of(scene)
    grains = _empty_grains(model.n_slots, dtype, scene.integrator == "gear")
    return Simulation(model, params, _initial_state(model, grains, scene.seed, dtype))


STATIC_FIELDS = ("integrator", "dtype", "insertion", "cohesion_sharing", "tangential_spring")


def prepare_depositions(scenes: Sequence[Scene]) -> Simulation:
    """Several depositions as one batch (leading axis B): one compiled program.

    Shapes are sized for the largest point (grain slots, neighbour and cell
    capacity, grid); everything else (box width, shape, masses, force
    constants, cohesion, time step, feed) is per-point data. The points must
    agree on the static choices ``integrator``, ``dtype`` and ``insertion``; the
    physics terms traced are the union over the points (a point without
    cohesion has zero cohesive force).
    """
    scenes = list(scenes)
    if not scenes:
        raise ConfigError("grid: no scene to run")
    for name in STATIC_FIELDS:
        values = {getattr(sc, name) for sc in scenes}
        if len(values) > 1:
            raise ConfigError(f"{name}: every point of a batch needs the same value, got {sorted(values)}")
    parts = [_deposition_parts(sc) for sc in scenes]
    models = [m for m, _ in parts]
    model = dataclasses.replace(
        models[0],
        n_slots=max(m.n_slots for m in models),
        capacity=max(m.capacity for m in models),
        cell_capacity=max(m.cell_capacity for m in models),
        pair_capacity=max(m.pair_capacity for m in models),
        grid_shape=tuple(max(m.grid_shape[k] for m in models) for k in range(2)),
        cohesion=any(m.cohesion for m in models),
        friction=any(m.friction for m in models),
        damping=any(m.damping for m in models),
        gravity=any(m.gravity for m in models),
        quench=any(m.quench for m in models),
        local_damping=any(m.local_damping for m in models),
    )
    sims = [_deposition_state(sc, model, p) for sc, (_, p) in zip(scenes, parts)]
    params = jax.tree_util.tree_map(host_stack, *[s.params for s in sims])
    state = jax.tree_util.tree_map(host_stack, *[s.state for s in sims])
    return Simulation(model, params, state)


def prepare_configuration(scene: Scene, position, angle, velocity=None, angular_velocity=None,
                          walls: Sequence[Wall] = (), gravity: bool = True, dt: float = 0.0,
                          half_length=None, extent: float = 0.0) -> Simulation:
    """An explicit configuration of grains (tests, calibration, experiments).

    Args:
        scene: material, contact law and numerics (its box and feed are unused).
        position: (N, 2) centres [w]; angle: (N,) [rad].
        velocity: (N, 2) [m/s]; angular_velocity: (N,) [rad/s]; zero if omitted.
        walls: fixed walls; gravity: whether gravity acts.
        dt: time step [s]; 0 takes the scene's (``Scene.dt`` or ``t_c / dt_fraction``).
        half_length: (N,) per-grain core half-lengths [w]; the scene's by default.
        extent: size of the region the grains explore [w] (grid and precision).
    """
    position, angle, velocity, angular_velocity, half_length = _checked_arrays(
        position, angle, velocity, angular_velocity, half_length, walls, dt)
    n = position.shape[0]
    ts = time_step(scene)
    warn_unstable(scene, ts, dt)
    dt = dt or ts.dt
    dtype = dtype_of(scene)
    w = scene.width
    a = np.full(n, scene.half_length) if half_length is None else np.asarray(half_length, float)
    r = np.full(n, scene.radius)
    density_w = scene.density * w * w
    mass = density_w * stadium_area(a, r)
    inertia = np.array([stadium_inertia(ai, ri, density_w) for ai, ri in zip(a, r)])
    top = max(extent, float(np.max(np.abs(position))) + float(np.max(a)) + 2.0)
    check_precision(scene, top)
    cell = 2.0 * float(np.max(a) + np.max(r)) + scene.skin
    # the grid covers [0, top]^2; grains outside are clamped into the edge cells,
    # which never loses a pair (clamping only brings cells closer)
    model = _static_model(scene, n, len(walls), cell, top, deposition=False, gravity=gravity)
    model = dataclasses.replace(model, grid_shape=(int(math.ceil(top / cell)) + 1,) * 2)
    params = make_params(scene, walls, dt, cell, 0.0)
    v = np.zeros((n, 2)) if velocity is None else velocity / w
    om = np.zeros(n) if angular_velocity is None else angular_velocity
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    grains = Grains(
        position=f(position), angle=f(angle), velocity=f(v), angular_velocity=f(om),
        acceleration=host_full((n, 2), 0, dtype), angular_acceleration=host_full((n,), 0, dtype),
        half_length=f(a), radius=f(r), mass=f(mass), inertia=f(inertia),
        active=host_full((n,), True, bool))
    if scene.integrator == "gear":
        grains = integrators.gear_init(grains)
    state = _initial_state(model, grains, scene.seed, dtype)
    # compiled: op-by-op dispatch of these two costs ~20 s per new grain count
    contacts = _build_jit(model, params, grains, state.contacts)
    need = int(math.ceil(1.25 * int(contacts.max_neighbors))) + 2
    capacity = model.capacity if scene.neighbor_capacity else need
    pair_capacity = pairs.sized(int(contacts.max_pairs))
    if (capacity, pair_capacity) != (model.capacity, model.pair_capacity):
        # size the lists from the measured occupancy plus a margin (they grow on overflow)
        sized_model = model.with_capacity(capacity=capacity, pair_capacity=pair_capacity)
        state = _initial_state(sized_model, grains, scene.seed, dtype)
        if capacity <= model.capacity:
            # the measured list cut to size on the host: what a build at this size
            # gives, without compiling one
            contacts = resized(model, contacts, sized_model)
        else:
            contacts = _build_jit(sized_model, params, grains, state.contacts)
        model = sized_model
    state = state.replace(contacts=contacts)
    if bool(contacts.overflow):
        # an explicit capacity too small: the runner grows the list at its first chunk,
        # but the starting accelerations must already see every contact
        wide = model.with_capacity(capacity=need)
        full = _initial_state(wide, grains, scene.seed, dtype)
        full = full.replace(contacts=_build_jit(wide, params, grains, full.contacts))
        full = _start(wide, params, full, scene)
        return Simulation(model, params, state.replace(grains=full.grains))
    return Simulation(model, params, _start(model, params, state, scene))


def _start(model: Model, params: Params, state: SimState, scene: Scene) -> SimState:
    """Accelerations (and Gear's higher derivatives) from the forces at the start."""
    state = _with_accelerations_jit(model, params, state)
    if scene.integrator == "gear":
        state = _gear_start_jit(model, params, state)
    return state


def _checked_arrays(position, angle, velocity, angular_velocity, half_length, walls, dt):
    """Shapes and values of an explicit configuration; ConfigError naming the field."""
    def array(name, value, shape):
        try:
            out = np.asarray(value, float)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected numbers, got {value!r}") from None
        if out.size != int(np.prod(shape)):
            raise ConfigError(f"{name}: expected shape {shape}, got {out.shape}")
        out = out.reshape(shape)
        if not np.all(np.isfinite(out)):
            raise ConfigError(f"{name}: must be finite")
        return out

    position = np.asarray(position, float) if np.size(position) else np.zeros((0, 2))
    if position.ndim != 2 or position.shape[-1] != 2 or position.shape[0] < 1:
        raise ConfigError(f"position: expected shape (N, 2) with N >= 1, got {position.shape}")
    n = position.shape[0]
    position = array("position", position, (n, 2))
    angle = array("angle", angle, (n,))
    velocity = None if velocity is None else array("velocity", velocity, (n, 2))
    angular_velocity = (None if angular_velocity is None
                        else array("angular_velocity", angular_velocity, (n,)))
    if half_length is not None:
        half_length = array("half_length", half_length, (n,))
        if np.any(half_length < 0):
            raise ConfigError("half_length: must be >= 0")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt >= 0):
        raise ConfigError(f"dt: must be a finite number >= 0, got {dt!r}")
    for wall in walls:
        ends = np.asarray([wall.start, wall.end], float)
        if ends.shape != (2, 2) or not np.all(np.isfinite(ends)):
            raise ConfigError(f"walls: wall ends must be two finite points, got {wall}")
        if not (math.isfinite(wall.radius) and wall.radius >= 0):
            raise ConfigError(f"walls: wall radius must be >= 0, got {wall.radius}")
    return position, angle, velocity, angular_velocity, half_length


def with_accelerations(model: Model, params: Params, state: SimState) -> SimState:
    """Set accelerations from the forces at the current state (springs untouched)."""
    f = system_forces(model, params.replace(dt=jnp.zeros_like(params.dt)), state.grains,
                      state.contacts)
    g = state.grains
    force, torque = locally_damped(model, params, state, g, f.force, f.torque)
    act = g.active
    acc = jnp.where(act[:, None], force / g.mass[:, None], 0.0)
    ang = jnp.where(act, torque / g.inertia, 0.0)
    return state.replace(grains=g.replace(acceleration=acc, angular_acceleration=ang))


_build_jit = jax.jit(build, static_argnums=0)
_with_accelerations_jit = jax.jit(with_accelerations, static_argnums=0)


def gear_start(model: Model, params: Params, state: SimState) -> SimState:
    """Higher derivatives of the Gear integrator from the forces (after accelerations)."""
    def force_fn(grains, h):
        f = system_forces(model, params.replace(dt=jnp.asarray(h, params.dt.dtype)), grains,
                          state.contacts)
        return locally_damped(model, params, state, grains, f.force, f.torque)

    return state.replace(grains=integrators.gear_start(force_fn, params.dt, state.grains))


_gear_start_jit = jax.jit(gear_start, static_argnums=0)
