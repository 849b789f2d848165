"""Where the contact pass stores its intermediates: a materialisation point for XLA.

XLA's CPU backend fuses an elementwise chain into every consumer that reads it: the
per-slot contact chain (slot geometry, pair weights, Hertz and tangential laws) is
recomputed in each of the six sums over a pair's slots (force, torque on either
grain, the force at rest) and in the new springs, about 40 % of a settled pile's
step (``benchmarks/README.md``, sixth pass). ``lax.optimization_barrier`` does not
stop that on the CPU (it is expanded before fusion); an in-place update of one
element does: its operand must exist as a buffer, so the value is computed once,
stored, and read by its consumers. The value is the identity, in gradients too.

Where a store goes decides where the compiler's fusions begin and end, and XLA's CPU
code contracts a multiply and an add into one fused multiply-add where a fusion holds
both: the stores change results at round-off (``tests/test_trajectories.py`` bounds
it), the same program always gives the same numbers. The contact pass stores each
intermediate that several later stages read: the slot geometry, the weights, the slot
velocities, the tangential force with its new spring, the cohesive pull and energy, and
the final normal, tangential and at-rest forces (1.26-1.65x per step against storing
none, ``benchmarks/README.md``, sixth and seventh passes). A sweep sharded over devices
compiles each device's program as the unsharded batch of its rows
(:func:`jaxdem.run.sharding.over_batch`), so sharding does not move the round-off.
"""

from __future__ import annotations


def stored(*arrays):
    """The arrays, unchanged, each computed once into a buffer of its own (see above).

    Each array has at least one dimension (an empty one is returned as it is); returns a
    tuple (a single array for one)."""
    out = tuple(a if a.size == 0 else a.at[(0,) * a.ndim].set(a[(0,) * a.ndim])
                for a in arrays)
    return out[0] if len(out) == 1 else out


__all__ = ["stored"]
