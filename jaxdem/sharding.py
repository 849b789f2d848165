"""Batches of a sweep grid: their static model, their size, their place on devices.

A sweep's batch (leading axis ``B`` of every ``params`` and ``state`` leaf) is
laid out on a one-dimensional :class:`jax.sharding.Mesh` over ``jax.devices()``
with the axis name ``"batch"``; every leaf gets ``NamedSharding(mesh,
P("batch"))``, so each device integrates ``B / n_devices`` scenes and the only
traffic between devices is the batch-reduced predicates of
:mod:`jaxdem.step` (insert, rebuild) and the end-of-chunk flags. ``B`` is padded
to a multiple of the device count with copies of a point; the copies are
dropped from the results.

Across hosts the same code runs under :func:`jax.distributed.initialize`:
``jax.devices()`` then lists every host's devices, every process builds the
same (deterministic) host arrays and :func:`put_batch` hands each device its
rows; :func:`to_host` gathers results back (``process_allgather``) and only
process 0 writes files. (Not yet run across hosts: the runner's end-of-chunk
flag reads, ``np.asarray`` of batch-sharded arrays, need replicated values there.)

Every batch of a grid has the grid's static model (:func:`grid_model`) and the
same size ``B`` (:func:`choose_layout`), so the grid compiles one chunk program.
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
    the physics terms their union (as :func:`jaxdem.model.prepare_depositions`)."""
    from . import model as engine

    models = [engine._deposition_parts(s)[0] for s in scenes]
    return dataclasses.replace(
        models[0],
        n_slots=max(m.n_slots for m in models), capacity=max(m.capacity for m in models),
        cell_capacity=max(m.cell_capacity for m in models),
        grid_shape=tuple(max(m.grid_shape[k] for m in models) for k in range(2)),
        cohesion=any(m.cohesion for m in models), friction=any(m.friction for m in models),
        damping=any(m.damping for m in models), gravity=any(m.gravity for m in models))


def batch_simulation(scenes, model):
    """One batched Simulation of ``scenes`` (leading axis B) with the shapes of
    ``model`` (the grid's), so every batch of a grid runs one compiled program."""
    import jax.numpy as jnp

    from . import model as engine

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


@dataclasses.dataclass(frozen=True)
class Layout:
    """How a grid of ``P`` points is cut into batches."""

    batch_size: int  # B, a multiple of the device count; every batch is padded to it
    batches: tuple  # tuple of tuples of point indices (unpadded), grid order
    per_point_bytes: float = 0.0  # measured footprint per point on one device (0: not measured)
    available_bytes: int = 0  # per device, when measured


def split(n_points: int, size: int) -> tuple:
    return tuple(tuple(range(i, min(i + size, n_points))) for i in range(0, n_points, size))


def choose_layout(scenes, model, chunk_steps: int, sharding, max_batch: int = 0,
                  memory_fraction: float = 0.5) -> Layout:
    """Batch size: ``max_batch`` points per device if given, else the largest that fits.

    The footprint is measured, not guessed: the chunk is compiled for the first
    batch at the largest candidate size (the whole grid) and its
    ``memory_analysis()`` divided by the points each device holds; when that
    batch fits, the compiled program is the one the run uses (jit cache).
    """
    from .runner import chunk_fn

    devices = n_devices(sharding)
    n_points = len(scenes)
    full = padded_size(n_points, devices)
    if max_batch:
        size = min(full, max_batch * devices)
        return Layout(size, split(n_points, size))
    available = available_bytes()
    sim = placed_batch(scenes, list(range(min(full, n_points))), full, model, sharding)
    compiled = chunk_fn(model, chunk_steps).lower(sim.params, sim.state).compile()
    total = compiled_bytes(compiled)
    per_device = full // devices
    per_point = (total / per_device) if total else 3.0 * tree_bytes((sim.params, sim.state)) / full
    size = min(full, fit_batch(per_point, available, memory_fraction, devices, n_points))
    return Layout(size, split(n_points, size), per_point, available)
