"""Throughput of the full step against the bare contact-force pass.

For each (N, d): a dense brick-stacked packing of horizontal rods resting on the
bottom wall of a box (see ``packings.py``), float32, paper stiffness. Reports
particle-steps per second of

- the full batched step (insertion off; forces, walls, checks, Verlet,
  neighbour rebuild decision, rebuilds amortised), through ``Runner.advance``;
- the bare contact pass: pair and wall forces summed per grain, nothing else;

their ratio, compile time of the full step, the neighbour capacity used and the
peak resident memory of the process. Each configuration runs in its own
subprocess so peak memory is its own.

    python benchmarks/step.py                 # N in {1000, 6000}, d in {2, 10}
    python benchmarks/step.py --n 1000 --d 2 --steps 400
    python benchmarks/step.py --n 1000 --d 2 --dtype float32 float64 --cores 1 2

``--dtype`` and ``--cores`` add rows: each configuration runs once per dtype and
per core count (the subprocess is pinned to the first ``cores`` CPUs before JAX
starts), one right after the other, so the ratios compare runs of one command.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def run_one(n: int, d: float, steps: int, repeats: int, dtype: str = "float32",
            cores: int = 0) -> dict:
    if cores:
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[:cores]))
    sys.path.insert(0, HERE)
    import jax
    import jax.numpy as jnp

    import jaxdem as jd
    from jaxdem.engine.forces import system_forces
    from jaxdem.protocol.model import box_walls
    from jaxdem.run.runner import index
    from packings import brick_packing

    pos, angle, width = brick_packing(n, d)
    scene = jd.Scene(aspect_ratio=d, n_grains=n, dtype=dtype)
    top = float(pos[:, 1].max()) + d + 5.0
    walls = box_walls(scene, top)
    sim = jd.prepare_configuration(scene, pos, angle, walls=walls, extent=max(top, width) + 2)
    runner = jd.Runner.from_simulation(sim, chunk_steps=steps)

    t0 = time.perf_counter()
    runner.advance(steps)  # compile + first chunk (also grows capacity if needed)
    compile_s = time.perf_counter() - t0
    best_full = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        runner.advance(steps)
        jax.block_until_ready(runner.state.grains.position)
        best_full = min(best_full, time.perf_counter() - t0)

    model = runner.model
    params = index(runner.params, 0)
    state = index(runner.state, 0)

    @jax.jit
    def bare(grains):
        def body(g, _):
            f = system_forces(model, params, g, state.contacts)
            # feed the result back (a negligible nudge) so the pass cannot be hoisted
            return g.replace(position=g.position + 1e-30 * f.force), None

        return jax.lax.scan(body, grains, None, length=steps)[0]

    jax.block_until_ready(bare(state.grains).position)
    best_bare = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(bare(state.grains).position)
        best_bare = min(best_bare, time.perf_counter() - t0)

    rebuilds = int(jnp.asarray(runner.state.contacts.rebuilds)[0])
    return {
        "n": n, "d": d, "steps": steps, "dtype": dtype, "cores": len(os.sched_getaffinity(0)),
        "full_rate": n * steps / best_full, "bare_rate": n * steps / best_bare,
        "ratio": best_bare / best_full, "compile_s": compile_s,
        "capacity": model.capacity, "max_neighbors": int(state.contacts.max_neighbors),
        "rebuilds": rebuilds,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="*", default=[1000, 6000])
    ap.add_argument("--d", type=float, nargs="*", default=[2.0, 10.0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dtype", nargs="*", default=["float32"], choices=("float32", "float64"))
    ap.add_argument("--cores", type=int, nargs="*", default=[0],
                    help="pin each run to this many CPUs (0: all)")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(args.n[0], args.d[0], args.steps, args.repeats, args.dtype[0],
                                 args.cores[0])))
        return
    rows = []
    for n in args.n:
        for d in args.d:
            for dtype in args.dtype:
                for cores in args.cores:
                    out = subprocess.run(
                        [sys.executable, __file__, "--one", "--n", str(n), "--d", str(d),
                         "--steps", str(args.steps), "--repeats", str(args.repeats),
                         "--dtype", dtype, "--cores", str(cores)],
                        capture_output=True, text=True, check=True)
                    rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
                    r = rows[-1]
                    print(f"done N={n} d={d} {dtype} cores={r['cores']}: full "
                          f"{r['full_rate']:.3g}/s", file=sys.stderr)
    print("| N | d | dtype | cores | full step (rod-steps/s) | bare force pass (rod-steps/s) | "
          "full / bare | compile (s) | K | peak RSS (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['d']:g} | {r['dtype']} | {r['cores']} | {r['full_rate']:,.0f} | "
              f"{r['bare_rate']:,.0f} | {r['ratio']:.2f} | {r['compile_s']:.1f} | {r['capacity']} | "
              f"{r['peak_mb']:.0f} |")


if __name__ == "__main__":
    main()
