"""Batches of a sweep grid: their static model, their size, their place on devices.

A sweep's batch (leading axis ``B`` of every ``params`` and ``state`` leaf) is
laid out on a one-dimensional :class:`jax.sharding.Mesh` over ``jax.devices()``
with the axis name ``"batch"``; every leaf gets ``NamedSharding(mesh,
P("batch"))``, so each device integrates ``B / n_devices`` scenes. The scenes of a
batch are independent, so a chunk runs device by device (:func:`over_batch`,
``jax.shard_map``): each device runs the program the unsharded batch of its own rows
compiles, reduces the batch predicates of :mod:`jaxdem.engine.step` (insert, rebuild)
over its own rows, and gives those rows' numbers bit for bit; the only traffic between
devices is the end-of-chunk flags. ``B`` is padded to a multiple of the device count
with copies of a point; the copies are dropped from the results.

Across hosts the same code runs under :func:`jax.distributed.initialize`:
``jax.devices()`` then lists every host's devices, every process builds the
same (deterministic) host arrays and :func:`put_batch` hands each device its
rows; :func:`to_host` gathers results back (``process_allgather``) and only
process 0 writes files. (Not yet run across hosts: the runner's end-of-chunk
flag reads, ``np.asarray`` of batch-sharded arrays, need replicated values there.)

What a batch holds (:class:`Layout`, :func:`choose_layout`): with
``batching = "grid"`` every batch has the grid's static model
(:func:`grid_model`, every capacity the largest over the points), so the grid
compiles one chunk program; with ``"shape"`` points of equal shapes are batched
together, each batch with its own points' model, so no point pays for another's
larger box or grain count. ``"auto"`` picks "shape" on CPU and "grid" on
accelerators (:func:`resolve_batching`).
Batch size: :func:`fit_batch` takes the compiled chunk's
``memory_analysis()`` (arguments + outputs + temporaries, per device) divided
by the scenes each device holds, and the memory available per device (the
device's ``memory_stats()`` limit, or the host's ``MemAvailable`` shared among
its CPU devices).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Optional

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def batch_sharding(devices=None) -> Optional[NamedSharding]:
    """``NamedSharding(Mesh(devices, ("batch",)), P("batch"))``, or None on one device."""
    devices = list(jax.devices() if devices is None else devices)
    if len(devices) <= 1:
        return None
    mesh = Mesh(np.array(devices), (BATCH_AXIS,))
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def batch_mesh(tree) -> Optional[Mesh]:
    """The mesh a batch pytree (every leaf batch-leading, placed by :func:`put_batch`) has
    its batch axis split over, or None (one device, or not split)."""
    leaves = jax.tree_util.tree_leaves(tree)
    sharding = getattr(leaves[0], "sharding", None) if leaves else None
    if (isinstance(sharding, NamedSharding) and sharding.mesh.size > 1
            and tuple(sharding.spec)[:1] == (BATCH_AXIS,)):
        return sharding.mesh
    return None


def over_batch(fn, mesh: Optional[Mesh], batched: int, replicated: int = 0):
    """``fn(*batched_args, *replicated_args)`` run device by device over ``mesh``'s batch
    axis (``fn`` itself for ``mesh`` None).

    The first ``batched`` arguments are pytrees whose every leaf has the leading batch
    axis, the last ``replicated`` ones are the same on every device (a step count); ``fn``
    returns batch-leading leaves. Each device traces ``fn`` at its own rows' shapes, so it
    compiles the program the unsharded batch of those rows compiles and gives its
    numbers bit for bit. Under automatic partitioning the partitioned program was fused
    differently, and XLA's CPU code contracts multiplies and adds into fused
    multiply-adds within a fusion, so its round-off was not the unsharded one's
    (``benchmarks/README.md``, seventh pass).
    """
    if mesh is None:
        return fn
    specs = (PartitionSpec(BATCH_AXIS),) * batched + (PartitionSpec(),) * replicated
    # the batch's rows never meet: no collective to check the varying axes for
    return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(BATCH_AXIS),
                         check_vma=False)


def n_devices(sharding: Optional[NamedSharding]) -> int:
    return 1 if sharding is None else int(sharding.mesh.devices.size)


def padded_size(n: int, multiple: int) -> int:
    """Smallest multiple of ``multiple`` that is >= ``n``."""
    return int(math.ceil(n / multiple)) * multiple


def pad_indices(indices, size: int) -> np.ndarray:
    """``indices`` padded to ``size`` entries with copies of the last one."""
    indices = np.asarray(indices, int)
    return np.concatenate([indices, np.full(size - len(indices), indices[-1], int)])


def put_batch(tree, sharding: Optional[NamedSharding]):
    """Place a pytree of host or device arrays (leading axis ``B``) on the mesh.

    Every process passes the same full arrays; each device receives its rows.
    With ``sharding=None`` the tree is returned unchanged (default device).
    """
    if sharding is None:
        return tree

    def put(x):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree)


def to_host(tree):
    """numpy copies of a pytree of (possibly multi-host sharded) arrays."""
    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree_util.tree_map(get, tree)


def is_writer() -> bool:
    """Only process 0 writes files and prints (all processes compute)."""
    return jax.process_index() == 0


# ---- memory --------------------------------------------------------------------------


def _host_available() -> int:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def available_bytes(device=None) -> int:
    """Memory one device can still use [bytes].

    Accelerators report ``bytes_limit - bytes_in_use``; CPU devices (no
    ``memory_stats``) share the host's ``MemAvailable`` equally.
    """
    device = jax.local_devices()[0] if device is None else device
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:  # backends without the call
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    sharing = sum(1 for d in jax.local_devices() if d.platform == device.platform)
    return _host_available() // max(sharing, 1)


def compiled_bytes(compiled) -> Optional[int]:
    """Arguments + outputs + temporaries - aliased, per device, of a compiled program."""
    try:
        ma = compiled.memory_analysis()
    except Exception:
        return None
    if isinstance(ma, (list, tuple)):
        ma = ma[0] if ma else None
    if ma is None:
        return None
    total = (ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
             - ma.alias_size_in_bytes)
    return int(max(total, 0))


def tree_bytes(tree) -> int:
    return int(sum(np.dtype(x.dtype).itemsize * math.prod(x.shape)
                   for x in jax.tree_util.tree_leaves(tree)))


def fit_batch(per_point_bytes: float, available: int, fraction: float, devices: int,
              n_points: int) -> int:
    """Largest batch (a multiple of ``devices``, at most the padded grid) whose
    per-device footprint stays below ``fraction`` of ``available`` bytes."""
    per_device = int(fraction * available // max(per_point_bytes, 1.0))
    full = padded_size(n_points, devices)
    return max(devices, min(full, per_device * devices))


# ---- batches of a grid -----------------------------------------------------------------


def grid_model(scenes):
    """The static model of a whole grid: each capacity the largest over the points,
    the physics terms their union (as :func:`jaxdem.protocol.model.prepare_depositions`)."""
    from ..protocol import model as engine

    models = [engine._deposition_parts(s)[0] for s in scenes]
    return dataclasses.replace(
        models[0],
        n_slots=max(m.n_slots for m in models), capacity=max(m.capacity for m in models),
        cell_capacity=max(m.cell_capacity for m in models),
        pair_capacity=max(m.pair_capacity for m in models),
        grid_shape=tuple(max(m.grid_shape[k] for m in models) for k in range(2)),
        cohesion=any(m.cohesion for m in models), friction=any(m.friction for m in models),
        damping=any(m.damping for m in models), gravity=any(m.gravity for m in models))


def batch_simulation(scenes, model):
    """One batched Simulation of ``scenes`` (leading axis B) with the shapes of
    ``model`` (the grid's), so every batch of a grid runs one compiled program."""
    import jax.numpy as jnp

    from ..protocol import model as engine

    sims = [engine._deposition_state(s, model, engine._deposition_parts(s)[1]) for s in scenes]
    stack = lambda *x: jnp.stack(x)  # noqa: E731
    return engine.Simulation(model, jax.tree_util.tree_map(stack, *[s.params for s in sims]),
                             jax.tree_util.tree_map(stack, *[s.state for s in sims]))


def placed_batch(scenes, points, size: int, model, sharding):
    """The batch of grid ``points`` (indices into ``scenes``), padded to ``size``
    with copies of its last point, placed on the mesh."""
    padded = pad_indices(points, size)
    sim = batch_simulation([scenes[i] for i in padded], model)
    return sim._replace(params=put_batch(sim.params, sharding),
                        state=put_batch(sim.state, sharding))


BATCHING = ("auto", "grid", "shape")


def resolve_batching(batching: str) -> str:
    """``"auto"`` is ``"shape"`` on CPU devices and ``"grid"`` on accelerators.

    A CPU's cost per step is proportional to the slots it integrates, so a
    small point padded to the largest point's shapes pays for the padding (a
    d = 2 point of the quick grid in the d = 10 point's shapes ran 2.3x
    slower); an accelerator integrates a wide batch in about the time of a
    narrow one, so one program for the whole grid is what fills it.
    """
    if batching not in BATCHING:
        raise ValueError(f"batching: one of {BATCHING}, got {batching!r}")
    if batching != "auto":
        return batching
    return "shape" if jax.default_backend() == "cpu" else "grid"


def resolve_workers(workers: int, n_points: int) -> int:
    """Batches integrated at once. 0 (auto): one per local device on the CPU
    backend (a CPU device is a thread: two of them integrate two batches on two
    cores, where one batch gains only ~1.3x from the second core), capped at the
    point count; 1 on accelerators (one wide batch fills one)."""
    from ..protocol.scene import ConfigError

    local = len(jax.local_devices())
    if workers == 0:
        return max(1, min(local, n_points)) if jax.default_backend() == "cpu" else 1
    if workers > local:
        raise ConfigError(f"workers: {workers} needs as many devices, {local} available "
                          "(on CPU: jax.config.update('jax_num_cpu_devices', N) before "
                          "jax starts)")
    return workers


def request_cpu_devices(count: int, n_points: int) -> None:
    """Ask for ``min(count, n_points)`` CPU devices before jax's backends start
    (the command line does, for ``workers``); a no-op once they run or where
    ``XLA_FLAGS`` already sets a host device count."""
    count = max(1, min(int(count), int(n_points)))
    if count == 1 or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except Exception:  # backends already initialised, or an older jax
        pass


def own_shapes(scene) -> tuple:
    """What sets the cost of ``scene``'s step: grain slots, neighbour capacity K
    and cell capacity of its own static model. (Its cell grid is left out: the
    grid's height follows the expected pile height, which differs with Bo_g at
    equal shapes; a group takes its tallest.)"""
    from ..protocol import model as engine

    m = engine._deposition_parts(scene)[0]
    return (m.n_slots, m.capacity, m.cell_capacity)


def shape_groups(scenes) -> list:
    """Point indices grouped by equal :func:`own_shapes`, in order of first appearance."""
    groups: dict = {}
    for i, scene in enumerate(scenes):
        groups.setdefault(own_shapes(scene), []).append(i)
    return list(groups.values())


@dataclasses.dataclass(frozen=True)
class Layout:
    """How a grid of ``P`` points is cut into batches.

    ``batching == "grid"``: every batch has the grid's static model
    (:func:`grid_model`), so the whole grid runs one compiled program;
    ``"shape"``: batches hold points of equal shapes (:func:`shape_groups`) and
    each has the static model of its own points (one program per group).
    """

    batches: tuple  # tuple of tuples of point indices (unpadded)
    sizes: tuple  # padded size of each batch, a multiple of the device count
    batching: str = "grid"
    per_point_bytes: float = 0.0  # measured footprint per point on one device (0: not measured)
    available_bytes: int = 0  # per device, when measured

    @property
    def batch_size(self) -> int:
        return max(self.sizes)

    def model(self, scenes, k: int, grid):
        """Static model of batch ``k``: ``grid`` (the grid's) or its own points'."""
        if self.batching == "grid":
            return grid
        return grid_model([scenes[i] for i in self.batches[k]])


def split(n_points: int, size: int) -> tuple:
    return tuple(tuple(range(i, min(i + size, n_points))) for i in range(0, n_points, size))


def cut(groups, cap: int, devices: int):
    """Batches of at most ``cap`` points inside each group, each padded to a
    multiple of ``devices``: (batches, sizes)."""
    batches, sizes = [], []
    for group in groups:
        size = min(padded_size(len(group), devices), cap)
        for part in split(len(group), size):
            batches.append(tuple(group[i] for i in part))
            sizes.append(size)
    return tuple(batches), tuple(sizes)


def choose_layout(scenes, model, chunk_steps: int, sharding, max_batch: int = 0,
                  memory_fraction: float = 0.5, batching: str = "auto") -> Layout:
    """Batches: ``max_batch`` points per device if given, else the most that fit.

    ``batching`` (:func:`resolve_batching`) decides what a batch may hold. The
    footprint is measured, not guessed: the chunk is compiled for the largest
    group's batch at its full size and its ``memory_analysis()`` divided by
    the points each device holds; when that batch fits, the compiled program
    is the one the run uses (jit cache).
    """
    from .runner import chunk_fn, steps_spec

    batching = resolve_batching(batching)
    devices = n_devices(sharding)
    groups = [list(range(len(scenes)))] if batching == "grid" else shape_groups(scenes)
    if max_batch:
        return Layout(*cut(groups, max_batch * devices, devices), batching)
    available = available_bytes()
    largest = max(groups, key=len)
    full = padded_size(len(largest), devices)
    group_model = model if batching == "grid" else grid_model([scenes[i] for i in largest])
    sim = placed_batch(scenes, largest, full, group_model, sharding)
    compiled = chunk_fn(group_model, batch_mesh(sim.state)).lower(
        sim.params, sim.state, steps_spec(sim.state)).compile()
    total = compiled_bytes(compiled)
    per_device = full // devices
    per_point = (total / per_device) if total else 3.0 * tree_bytes((sim.params, sim.state)) / full
    cap = fit_batch(per_point, available, memory_fraction, devices, len(largest))
    return Layout(*cut(groups, cap, devices), batching, per_point, available)
