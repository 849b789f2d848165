"""Where the contact pass stores its intermediates: a materialisation point for XLA.

XLA's CPU backend fuses an elementwise chain into every consumer that reads it: the
per-slot contact chain (slot geometry, pair weights, Hertz and tangential laws) was
recomputed in each of the six sums over a pair's slots (force, torque on either
grain, the force at rest) and in the new springs, about 40 % of a settled pile's
step (``benchmarks/README.md``, sixth pass). ``lax.optimization_barrier`` does not
stop that on the CPU (it is expanded before fusion); an in-place update of one
element does: its operand must exist as a buffer, so the chain is computed once,
stored, and read by its consumers. The value is the identity, in gradients too.

Fusion boundaries change how XLA contracts multiplies and adds into fused
multiply-adds, so moving one changes results at round-off (``tests/test_trajectories.py``).
"""

from __future__ import annotations



def stored(*arrays):
    """The arrays, unchanged, each computed once into a buffer of its own (see above).

    Each array has at least one dimension; returns a tuple (a single array for one)."""
    out = tuple(a.at[(0,) * a.ndim].set(a[(0,) * a.ndim]) for a in arrays)
    return out[0] if len(out) == 1 else out


__all__ = ["stored"]
