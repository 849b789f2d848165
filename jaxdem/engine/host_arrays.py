"""Set-up arrays made on the host.

``jnp.full``, ``jnp.zeros`` and ``jnp.stack`` called outside ``jit`` each compile a
small program per shape (a test suite of many small scenes paid about 950 of
them). These build the array with numpy and hand it to JAX: nothing compiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def host_full(shape, value, dtype):
    """``jnp.full(shape, value, dtype)`` made on the host (uncommitted, default device)."""
    return jnp.asarray(np.full(shape, value, dtype))


def host_stack(*arrays):
    """``jnp.stack(arrays)`` done on the host. The result lives where the inputs do:
    on their one device if they are committed to it, else uncommitted; inputs spread
    over several devices are stacked by ``jnp.stack``."""
    first = arrays[0]
    devices = getattr(getattr(first, "sharding", None), "device_set", ())
    if len(devices) > 1:
        return jnp.stack(arrays)
    stacked = np.stack([np.asarray(a) for a in arrays])
    if getattr(first, "committed", False):
        return jax.device_put(stacked, next(iter(devices)))
    return jnp.asarray(stacked)
