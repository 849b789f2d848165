"""How many compiled kernels one step runs, and how long they take: a profiler trace
of the step on a settled pile, summed per kernel name.

XLA's CPU backend runs the step as a sequence of thunks (fusions, copies,
concatenates, ...). On a small pile each is short, so the step's time is set by
how many there are rather than by the arithmetic. This traces ``--steps`` steps of
``profile_step.pile`` (a brick-stacked settled pile, float64) with
``jax.profiler`` and prints the wall time per step, the kernels per step, the sum
of their durations, and the largest kinds (the name before the first dot).
Tracing itself slows the step; compare kernel counts, not wall times, with
untraced runs (``profile_step.py``).

    python benchmarks/kernel_trace.py [--n 120] [--d 2] [--bond 1e4] [--steps 200]
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=120)
    ap.add_argument("--d", type=float, default=2.0)
    ap.add_argument("--bond", type=float, default=1e4)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from profile_step import pile

    runner = pile(args.n, args.d, args.bond)
    runner.advance(args.steps)  # compile, and the same chunk length as the traced one
    jax.block_until_ready(runner.state.grains.position)
    with tempfile.TemporaryDirectory() as out:
        jax.profiler.start_trace(out)
        t0 = time.perf_counter()
        runner.advance(args.steps)
        jax.block_until_ready(runner.state.grains.position)
        wall = time.perf_counter() - t0
        jax.profiler.stop_trace()
        data = jax.profiler.ProfileData.from_file(
            glob.glob(os.path.join(out, "**", "*.xplane.pb"), recursive=True)[0])
        kinds, count, total = collections.Counter(), 0, 0
        for plane in data.planes:
            for line in plane.lines:
                if "Eigen" not in line.name:  # XLA's CPU worker threads
                    continue
                for ev in line.events:
                    if ev.name.startswith("ThunkExecutor"):
                        continue
                    count += 1
                    total += ev.duration_ns
                    kinds[ev.name.split(".")[0]] += ev.duration_ns
    per = 1e-3 / args.steps  # ns per run -> us per step
    print(f"N = {args.n}, d = {args.d:g}, Bo_g = {args.bond:g}: traced step {wall / args.steps * 1e6:.0f} us; "
          f"{count / args.steps:.0f} kernels per step, {total * per:.0f} us of kernel time "
          f"({total / max(count, 1) / 1e3:.2f} us each)")
    print("| kernel kind | us / step |")
    print("|---|---|")
    for name, ns in kinds.most_common(args.top):
        print(f"| {name} | {ns * per:.1f} |")


if __name__ == "__main__":
    main()
