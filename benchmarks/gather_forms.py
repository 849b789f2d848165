"""Per-grain sums of per-entry values on XLA's CPU back end: which form of the gather is fast.

The step sums per-entry quantities ``(P, c)`` (forces, torques, contact counts) onto
the grains through the ``(N, K)`` layout of the neighbour list: a gather of each
grain's entries and a sum over them, in a fixed order (``jaxdem.engine.pairs``). This
times the forms of that sum on random data of a small pile's size (P = 1,000 entries,
N = 300 grains, K = 7, c = 6 channels, float64), each in a ``fori_loop`` of 200 calls,
best of 7:

- ``table``: one gather of the ``(P + 1, c)`` table (a fill row appended), then the sum;
- ``columns``: one gather per channel of a ``(P + 1,)`` column, then the sums (the same
  values in the same order: the step's form since 2026-12-21);
- ``transposed``: the ``(c, P + 1)`` table gathered along its last axis;
- ``fill``: ``jnp.take(..., mode="fill")`` of the table, no fill row;
- ``segment_sum``, ``scatter``: sums by scatter from the entries (another order);
- ``one_hot``: a dense ``(N, P)`` matrix product.

    python benchmarks/gather_forms.py [--p 1000] [--n 300] [--k 7] [--c 6]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--p", type=int, default=1000)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--k", type=int, default=7)
    ap.add_argument("--c", type=int, default=6)
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    p, n, k, c = args.p, args.n, args.k, args.c
    rng = np.random.default_rng(0)
    values = jnp.asarray(rng.normal(size=(p, c)))
    slot = np.full((n, k), p, np.int32)  # the place of each list entry, p where empty
    for t, place in enumerate(rng.permutation(p)[: n * k]):
        slot[t % n, t // n] = place
    slot = jnp.asarray(slot)
    row = jnp.asarray(np.sort(rng.integers(0, n, p)).astype(np.int32))

    def table(v):
        return jnp.sum(jnp.concatenate([v, jnp.zeros((1, c), v.dtype)])[slot], axis=1)

    def columns(v):
        pad = jnp.zeros((1,), v.dtype)
        return jnp.stack([jnp.sum(jnp.concatenate([v[:, i], pad])[slot], axis=1)
                          for i in range(c)], -1)

    def transposed(v):
        vt = jnp.concatenate([v.T, jnp.zeros((c, 1), v.dtype)], axis=1)
        return jnp.sum(vt[:, slot], axis=2).T

    def fill(v):
        return jnp.sum(jnp.take(v, slot, axis=0, mode="fill", fill_value=0.0), axis=1)

    def segment_sum(v):
        return jax.ops.segment_sum(v, row, num_segments=n, indices_are_sorted=True)

    def scatter(v):
        return jnp.zeros((n, c), v.dtype).at[row].add(v)

    def one_hot(v):
        listed = (slot[:, :, None] == jnp.arange(p)[None, None, :]).any(1).astype(v.dtype)
        return listed @ v

    same = np.array_equal(np.asarray(table(values)), np.asarray(columns(values)))
    print(f"P = {p}, N = {n}, K = {k}, c = {c}, float64; table and columns give the same "
          f"sums bit for bit: {same}")
    print("| form | us per call |")
    print("|---|---|")
    for name, fn in dict(table=table, columns=columns, transposed=transposed, fill=fill,
                         segment_sum=segment_sum, scatter=scatter, one_hot=one_hot).items():
        @jax.jit
        def loop(v, fn=fn):
            return jax.lax.fori_loop(0, 200, lambda i, acc: acc + fn(v * (1.0 + 1e-9 * i)),
                                     jnp.zeros((n, c), v.dtype))

        jax.block_until_ready(loop(values))
        best = np.inf
        for _ in range(7):
            t0 = time.perf_counter()
            jax.block_until_ready(loop(values))
            best = min(best, time.perf_counter() - t0)
        print(f"| {name} | {best / 200 * 1e6:.1f} |")


if __name__ == "__main__":
    main()
