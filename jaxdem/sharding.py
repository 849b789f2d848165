"""The batch axis across devices, and the batch size that fits in memory.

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
process 0 writes files.

Batch size: :func:`fit_batch` takes the compiled chunk's
``memory_analysis()`` (arguments + outputs + temporaries, per device) divided
by the scenes each device holds, and the memory available per device (the
device's ``memory_stats()`` limit, or the host's ``MemAvailable`` shared among
its CPU devices).
"""

from __future__ import annotations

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
