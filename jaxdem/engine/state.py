"""Simulation state and parameters as pytrees.

``N`` is the number of grain slots (capacity), ``K`` the neighbour capacity,
``P`` the capacity of the flat list of occupied entries (:mod:`jaxdem.engine.pairs`),
``n_w`` the number of walls. Lengths in widths ``[w]``, time in seconds, mass in
kg; forces in ``kg w / s^2``. Everything that may differ between the points of
a sweep is an array leaf; shapes and the set of force terms are static
(:class:`Model`).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax.numpy as jnp

from .pytree import pytree_dataclass


@dataclasses.dataclass(frozen=True)
class Model:
    """Static configuration: shapes and which physics is traced."""

    n_slots: int  # N, grain slots
    capacity: int  # K, neighbours per grain
    cell_capacity: int  # grains per grid cell
    grid_shape: tuple  # (nx, ny) cells
    n_walls: int
    pair_capacity: int = 0  # P, occupied list entries (0: N K, the whole list)
    integrator: str = "verlet"  # "verlet" | "gear"
    cohesion: bool = False  # Bo_g > 0 somewhere
    cohesion_sharing: str = "pair"  # "pair" | "contact" (jaxdem.engine.contact)
    friction: bool = True  # mu > 0: tangential springs with history
    tangential_spring: str = "conservative"  # "conservative" | "elongation" (engine.contact)
    damping: bool = True
    gravity: bool = True
    deposition: bool = False  # grains are inserted during the run
    insertion: str = "top"
    insert_candidates: int = 8  # random x tried per insertion
    quench: bool = False  # contact damping raised once settled (Scene.quench_damping)
    local_damping: bool = False  # Cundall damping (Scene.quench_local_damping): once settled
    # in a deposition, from the start in a configuration

    def with_capacity(self, capacity=None, cell_capacity=None, pair_capacity=None) -> "Model":
        return dataclasses.replace(
            self,
            capacity=self.capacity if capacity is None else capacity,
            cell_capacity=self.cell_capacity if cell_capacity is None else cell_capacity,
            pair_capacity=self.pair_capacity if pair_capacity is None else pair_capacity,
        )


@pytree_dataclass
class Params:
    """Per-scene constants (batchable). Scalars unless noted."""

    k_n: jnp.ndarray  # Hertz stiffness [kg w^-0.5 s^-2]
    k_t: jnp.ndarray  # tangential stiffness, times sqrt(delta) [kg w^-0.5 s^-2]
    gamma_n: jnp.ndarray  # [1/s]
    gamma_t: jnp.ndarray  # [1/s]
    mu: jnp.ndarray
    cohesion_acceleration: jnp.ndarray  # Bo_g g [w/s^2]: F_c = m_pair * this
    cohesion_range: jnp.ndarray  # d_c [w]
    gravity: jnp.ndarray  # g [w/s^2]
    dt: jnp.ndarray  # [s]
    skin: jnp.ndarray  # [w]
    overlap_limit: jnp.ndarray  # [w] a blow-up beyond: max(0.1, 2 x the deepest expected overlap)
    cell_size: jnp.ndarray  # [w]
    wall_x: jnp.ndarray  # (n_w,) wall core centre [w]
    wall_y: jnp.ndarray  # (n_w,)
    wall_ux: jnp.ndarray  # (n_w,) wall axis
    wall_uy: jnp.ndarray  # (n_w,)
    wall_a: jnp.ndarray  # (n_w,) wall core half-length [w]
    wall_r: jnp.ndarray  # (n_w,) wall radius [w]
    wall_cohesion: jnp.ndarray  # (n_w,) 1.0 where the wall is cohesive
    grain_half_length: jnp.ndarray  # inserted grains' a [w]
    grain_radius: jnp.ndarray  # [w]
    grain_mass: jnp.ndarray  # [kg]
    grain_inertia: jnp.ndarray  # [kg w^2]
    box_width: jnp.ndarray  # W [w]
    insert_height: jnp.ndarray  # band (top) or drop height above the surface [w]
    release_height: jnp.ndarray  # top band a "fall" insertion reproduces the fall from [w]
    feed_interval: jnp.ndarray  # int32, steps between insertions
    stall_steps: jnp.ndarray  # int32, steps without room to insert that stop the run
    insert_speed: jnp.ndarray  # largest initial speed [w/s]
    release_speed: jnp.ndarray  # downward speed added at insertion [w/s]
    n_target: jnp.ndarray  # int32, grains to deposit
    relax_threshold: jnp.ndarray  # fraction of the feeding kinetic energy
    relax_force: jnp.ndarray  # largest net force of a relaxed grain, in its weight
    relax_steps: jnp.ndarray  # int32, steps allowed for relaxation once every grain has landed
    fall_steps: jnp.ndarray  # int32, longest fall from the grid's top to the floor, doubled:
    # the allowance ends at the latest relax_steps + fall_steps after the feed's end
    quench_damping: jnp.ndarray  # factor on gamma_n, gamma_t once settled (1: none)
    quench_threshold: jnp.ndarray  # settled below this fraction of the peak kinetic energy
    quench_steps: jnp.ndarray  # int32, settled this many steps after every grain landed (-1: never)
    local_damping: jnp.ndarray  # Cundall's alpha once settled (0: none)


@pytree_dataclass
class Grains:
    """Per-slot grain data, leading axis N."""

    position: jnp.ndarray  # (N, 2) centre of mass [w]
    angle: jnp.ndarray  # (N,) axis against the horizontal [rad]
    velocity: jnp.ndarray  # (N, 2) [w/s]
    angular_velocity: jnp.ndarray  # (N,) [rad/s]
    acceleration: jnp.ndarray  # (N, 2) [w/s^2], at the current positions
    angular_acceleration: jnp.ndarray  # (N,) [rad/s^2]
    half_length: jnp.ndarray  # (N,) [w]
    radius: jnp.ndarray  # (N,) [w]
    mass: jnp.ndarray  # (N,) [kg]
    inertia: jnp.ndarray  # (N,) [kg w^2]
    active: jnp.ndarray  # (N,) bool
    higher: Optional[jnp.ndarray] = None  # (N, 3, 3) Gear: d^3..d^5 of (x, y, angle), scaled


@pytree_dataclass
class Contacts:
    """Neighbour list and contact history."""

    neighbors: jnp.ndarray  # (N, K) int32: grain j > i (half list), wall N + w, N + n_w empty
    mirror: jnp.ndarray  # (N, K) int32: flat entries i * K + k naming grain j as partner, N K empty
    pair_spring: jnp.ndarray  # (N, K, 4) tangential spring s per slot (contact.tangential_force)
    pair_energy: jnp.ndarray  # (N, K) cohesive energy + switch debt, last step [kg w^2/s^2]; NaN unknown
    pair_load: jnp.ndarray  # (N, K, 4) cohesive force on i (x, y), torques on i and j, last step
    pairs: jnp.ndarray  # (P,) int32: flat entries i * K + k in use, row-major, N K unused
    reference_ends: jnp.ndarray  # (N, 4) core endpoints at the last build [w]
    overflow: jnp.ndarray  # bool, some list or cell overflowed since the last check
    max_neighbors: jnp.ndarray  # int32, largest neighbour count seen
    max_cell: jnp.ndarray  # int32, largest cell occupancy seen
    max_pairs: jnp.ndarray  # int32, largest count of occupied entries seen
    rebuilds: jnp.ndarray  # int32, rebuild count


@pytree_dataclass
class Feed:
    """Deposition bookkeeping."""

    key: jnp.ndarray  # PRNG key
    inserted: jnp.ndarray  # int32, grains inserted so far
    next_insert: jnp.ndarray  # int32, step of the next insertion attempt
    last_insert: jnp.ndarray  # int32, step of the last insertion (0 before the first)
    ke_reference: jnp.ndarray  # largest mean kinetic energy seen [kg w^2/s^2]
    feed_end_step: jnp.ndarray  # int32, step at which feeding finished (-1 before)
    has_landed: jnp.ndarray  # (N,) bool, the slot's grain has touched something since inserted
    landed_step: jnp.ndarray  # int32, first step fed with every grain landed (-1 before)
    settled: jnp.ndarray  # bool, fed, landed, kinetic energy below quench_threshold (the quench is on)
    settle_step: jnp.ndarray  # int32, step at which it was first settled (-1 before)
    relaxed: jnp.ndarray  # bool, fed, landed, kinetic energy below relax_threshold, static
    done: jnp.ndarray  # bool, relaxed or out of relaxation steps


@pytree_dataclass
class SimState:
    grains: Grains
    contacts: Contacts
    feed: Feed
    step: jnp.ndarray  # int32, steps integrated
    kinetic_energy: jnp.ndarray  # mean kinetic energy per active grain [kg w^2/s^2]
    touching: jnp.ndarray  # (N,) int32, bodies in contact with each grain after the step
    force_residual: jnp.ndarray  # largest |net force without dashpots| / (m g) over active grains
    error: jnp.ndarray  # int32 error code (jaxdem.engine.errors), 0 = fine
    error_step: jnp.ndarray  # int32
    error_grain: jnp.ndarray  # int32
    error_value: jnp.ndarray  # float, the offending value (overlap, ...)
