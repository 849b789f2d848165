"""The host side: chunks of ``lax.scan``, flag checks, re-allocation, checkpoints.

This is the only module that crosses the host/device boundary during a run.
State always carries a leading batch axis ``B`` (``B = 1`` for a single scene).
After each chunk the host reads a handful of scalars: neighbour overflow (the
lists are re-allocated larger and the chunk re-run from its start), blow-ups
(raised as :class:`~jaxdem.engine.errors.SimulationError` with step, grain and cause)
and, for depositions, whether every scene has finished. A
:class:`~jaxdem.io.frames.Recorder` given as ``frames`` takes its snapshots at
chunk boundaries (chunks are never shortened for it) and the final state when a
run ends.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..engine import pairs
from ..engine.errors import CapacityError, SimulationError
from ..engine.host_arrays import host_stack
from ..protocol.model import Simulation
from ..engine.neighbors import build
from ..engine.state import Model, Params, SimState
from ..engine.step import make_batched_loop
from .sharding import batch_mesh, over_batch

MAX_CAPACITY = 512


def stack(sims) -> Simulation:
    """Stack single-scene simulations (same static model) along a new batch axis.

    Pair capacities may differ (each is measured from its scene): the batch takes
    the largest.
    """
    p = max(pairs.capacity(s.model) for s in sims)
    if len({s.model for s in sims}) > 1:
        sims = [Simulation(s.model.with_capacity(pair_capacity=p), s.params, s.state.replace(
            contacts=pairs.padded(s.state.contacts, p))) for s in sims]
    models = {s.model for s in sims}
    if len(models) != 1:
        raise ValueError("stack: scenes need one static model (capacities, physics terms)")
    params = jax.tree_util.tree_map(host_stack, *[s.params for s in sims])
    state = jax.tree_util.tree_map(host_stack, *[s.state for s in sims])
    return Simulation(sims[0].model, params, state)


def batched(sim: Simulation) -> Simulation:
    """A single-scene simulation as a batch of one."""
    return stack([sim])


def index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


_CHUNKS: dict = {}
_COMPILED: dict = {}


def chunk_fn(model: Model, mesh=None):
    """Jitted ``(params, state, n_steps) -> state`` advancing ``n_steps`` batched steps.

    The step count is an argument (an int32 scalar), not a constant of the program,
    so chunks of every length run one compiled program per model and shapes. With
    ``mesh`` (the batch split over its devices: :func:`~jaxdem.run.sharding.batch_mesh`)
    the chunk runs device by device (:func:`~jaxdem.run.sharding.over_batch`)."""
    if (model, mesh) not in _CHUNKS:
        begin, step, end = make_batched_loop(model)

        def chunk(params, state, n_steps):
            carry = jax.lax.fori_loop(0, n_steps, lambda _, c: step(params, c), begin(state))
            return end(carry)

        _CHUNKS[model, mesh] = jax.jit(over_batch(chunk, mesh, batched=2, replicated=1))
    return _CHUNKS[model, mesh]


def _replicated_like(x):
    """The sharding that puts a scalar on every device ``x`` lives on (None: default)."""
    sharding = getattr(x, "sharding", None)
    if isinstance(sharding, jax.sharding.NamedSharding):
        return jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
    if sharding is not None and len(sharding.device_set) == 1:
        return jax.sharding.SingleDeviceSharding(next(iter(sharding.device_set)))
    return None


def steps_spec(state):
    """The chunk's step-count argument (int32 scalar) for lowering, placed with ``state``."""
    placed = _replicated_like(jax.tree_util.tree_leaves(state)[0])
    return jax.ShapeDtypeStruct((), jnp.int32, sharding=placed)


def steps_arg(state, n_steps: int):
    """The chunk's step-count argument, placed with ``state``."""
    placed = _replicated_like(jax.tree_util.tree_leaves(state)[0])
    value = np.int32(n_steps)
    return value if placed is None else jax.device_put(value, placed)


def reallocate(model: Model, params: Params, state: SimState):
    """Grow neighbour, cell and pair capacity to the sizes seen, rebuild the lists."""
    c = state.contacts
    need_k = int(np.max(np.asarray(c.max_neighbors)))
    need_c = int(np.max(np.asarray(c.max_cell)))
    need_p = int(np.max(np.asarray(c.max_pairs)))
    capacity = max(model.capacity, int(math.ceil(need_k * 1.25)) + 2)
    cell_capacity = max(model.cell_capacity, int(math.ceil(need_c * 1.25)) + 2)
    if capacity > MAX_CAPACITY:
        raise CapacityError(
            f"neighbour list needs {need_k} neighbours per grain (limit {MAX_CAPACITY}): "
            "grains are interpenetrating or the skin is far too large")
    # an unset pair capacity (the whole list) follows K
    grown_k = model.with_capacity(capacity, cell_capacity)
    pair_capacity = model.pair_capacity and max(model.pair_capacity, pairs.grown(grown_k, need_p))
    new_model = grown_k.with_capacity(pair_capacity=pair_capacity)
    return new_model, rebuild_lists(new_model, params, state)


def rebuild_lists(model: Model, params: Params, state: SimState) -> SimState:
    """Rebuild lists at ``model``'s capacity, springs carried over (batched)."""
    def one(p, s):
        old = s.contacts.replace(overflow=jnp.array(False))
        fresh = build(model, p, s.grains, old)
        return s.replace(contacts=fresh)

    return jax.jit(over_batch(jax.vmap(one), batch_mesh(state), batched=2))(params, state)


@dataclasses.dataclass
class Runner:
    """Advance a batch of scenes in chunks.

    Attributes:
        model, params, state: the batched simulation (leading axis ``B``).
        chunk_steps: steps per compiled chunk.
        hint: appended to blow-up messages (e.g. the time-step limit).
        progress: ``callable(runner)`` called after each chunk, or None.
        checkpoint: ``callable(runner)`` called every ``checkpoint_seconds``.
        frames: a :class:`~jaxdem.io.frames.Recorder` (snapshots between chunks), or None.
    """

    model: Model
    params: Params
    state: SimState
    chunk_steps: int = 2000
    hint: str = ""
    progress: Optional[Callable] = None
    checkpoint: Optional[Callable] = None
    checkpoint_seconds: float = 300.0
    wall_seconds: float = 0.0  # time spent integrating (compilation excluded)
    compile_seconds: float = 0.0  # time spent compiling chunks
    reallocations: int = 0
    frames: Optional[object] = None

    @classmethod
    def from_simulation(cls, sim: Simulation, **kwargs) -> "Runner":
        if np.ndim(sim.state.step) == 0:
            sim = batched(sim)
        return cls(sim.model, sim.params, sim.state, **kwargs)

    @property
    def steps(self) -> np.ndarray:
        return np.asarray(self.state.step)

    def _compiled(self, model: Model, state: SimState):
        """The chunk executable for these shapes; compile time is counted apart."""
        args = (self.params, state)
        leaves = jax.tree_util.tree_leaves(args)
        # a program is compiled for its arguments' devices: sweep workers run
        # the same model on several
        placement = str(getattr(leaves[0], "sharding", "")) if leaves else ""
        key = (model, jax.tree_util.tree_structure(args),
               tuple((x.shape, str(x.dtype)) for x in leaves), placement)
        if key not in _COMPILED:
            t0 = time.perf_counter()
            _COMPILED[key] = chunk_fn(model, batch_mesh(state)).lower(
                self.params, state, steps_spec(state)).compile()
            self.compile_seconds += time.perf_counter() - t0
        return _COMPILED[key]

    def _chunk(self, length: int):
        model, start = self.model, self.state
        while True:
            fn = self._compiled(model, start)
            t0 = time.perf_counter()
            out = fn(self.params, start, steps_arg(start, length))
            overflow = bool(np.any(np.asarray(out.contacts.overflow)))
            self.wall_seconds += time.perf_counter() - t0
            if not overflow:
                break
            # re-run the chunk from its start with larger lists: no contact is lost
            model, start = reallocate(model, self.params, start.replace(
                contacts=start.contacts.replace(max_neighbors=out.contacts.max_neighbors,
                                                max_cell=out.contacts.max_cell,
                                                max_pairs=out.contacts.max_pairs)))
            self.reallocations += 1
        # model and state change together, only once the chunk has succeeded
        self.model, self.state = model, out
        self._raise_errors()
        if self.frames is not None:
            self.frames.after_chunk(self)

    def _raise_errors(self):
        err = np.asarray(self.state.error)
        if np.any(err != 0):
            b = int(np.argmax(err != 0))
            raise SimulationError(
                int(err[b]), int(np.asarray(self.state.error_step)[b]),
                int(np.asarray(self.state.error_grain)[b]),
                float(np.asarray(self.state.error_value)[b]), self.hint,
                batch_index=b if err.shape[0] > 1 else None)

    def advance(self, n_steps: int) -> SimState:
        """Integrate exactly ``n_steps`` steps (all scenes)."""
        last_ckpt = time.perf_counter()
        done = 0
        while done < n_steps:
            length = min(self.chunk_steps, n_steps - done)
            self._chunk(length)
            done += length
            last_ckpt = self._after_chunk(last_ckpt)
        self._finish_frames()
        return self.state

    def run_deposition(self, max_steps: int | None = None) -> SimState:
        """Run until every scene has relaxed or used its relaxation time."""
        last_ckpt = time.perf_counter()
        while not bool(np.all(np.asarray(self.state.feed.done))):
            if max_steps is not None and int(np.min(self.steps)) >= max_steps:
                break
            self._chunk(self.chunk_steps)
            last_ckpt = self._after_chunk(last_ckpt)
        self._finish_frames()
        return self.state

    def _finish_frames(self):
        """The final state as every scene's last frame."""
        if self.frames is not None:
            self.frames.finish(self)

    def _after_chunk(self, last_ckpt: float) -> float:
        if self.progress is not None:
            self.progress(self)
        now = time.perf_counter()
        if self.checkpoint is not None and now - last_ckpt >= self.checkpoint_seconds:
            self.checkpoint(self)
            return now
        return last_ckpt


def progress_bar(total_grains: int, dt: float, stream=sys.stderr):
    """A one-line terminal progress display (grains, simulated time, KE, speed)."""
    first = {}

    def show(runner: Runner):
        s = runner.state
        steps = int(np.min(np.asarray(s.step)))
        first.setdefault("steps", 0)
        first.setdefault("wall", 0.0)
        inserted = int(np.sum(np.asarray(s.feed.inserted)))
        ke = float(np.mean(np.asarray(s.kinetic_energy)))
        # steps per second of integration (compilation excluded)
        rate = (steps - first["steps"]) / max(runner.wall_seconds - first["wall"], 1e-9)
        done = int(np.sum(np.asarray(s.feed.done)))
        n_b = np.asarray(s.step).shape[0]
        frac = min(1.0, inserted / max(total_grains, 1))
        bar = "#" * int(20 * frac) + "-" * (20 - int(20 * frac))
        stream.write(f"\r[{bar}] grains {inserted}/{total_grains}  t={steps * dt:.4f} s  "
                     f"KE={ke:.3e}  {rate:,.0f} steps/s  done {done}/{n_b}   ")
        stream.flush()

    return show
