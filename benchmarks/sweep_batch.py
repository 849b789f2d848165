"""Batch efficiency: a sweep grid as one vmapped batch against its scenes one by one.

    python benchmarks/sweep_batch.py [--sweep sweeps/quick.toml] [--steps 2000]

Same process, same horizon (``--steps`` steps of every scene, feeding included;
a fixed horizon, not whole depositions, so both sides do the same work):

- batch: the grid as one batch (the grid's static model, one compiled chunk);
- one by one: every scene through ``prepare_deposition`` (its own static model,
  as ``jaxdem deposit`` runs it), one after another.

Compile time (first chunk) and run time (the rest) are reported separately.
Work is counted in slot-steps (grain slots x steps, masked slots included).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from jaxdem.model import prepare_deposition  # noqa: E402
from jaxdem.runner import Runner  # noqa: E402
from jaxdem.sweep import batch_simulation, grid_model, load_sweep  # noqa: E402


def timed(runner: Runner, steps: int, chunk: int):
    """(compile + first chunk [s], remaining chunks [s]) for ``steps`` steps."""
    runner.chunk_steps = chunk
    t0 = time.perf_counter()
    runner.advance(chunk)
    np.asarray(runner.state.step)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    runner.advance(steps - chunk)
    np.asarray(runner.state.step)
    return first, time.perf_counter() - t0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sweep", default="sweeps/quick.toml")
    p.add_argument("--steps", type=int, default=2000, help="horizon per scene")
    p.add_argument("--chunk", type=int, default=500, help="steps per compiled chunk")
    p.add_argument("--skip-alone", action="store_true")
    args = p.parse_args(argv)
    sweep = load_sweep(args.sweep)
    model = grid_model(sweep.scenes)
    n_pts = sweep.n_points

    sim = batch_simulation(sweep.scenes, model)
    batch = Runner(sim.model, sim.params, sim.state)
    b_first, b_run = timed(batch, args.steps, args.chunk)
    run_steps = args.steps - args.chunk
    slots = n_pts * model.n_slots * run_steps
    print(f"batch of {n_pts}: first chunk (compile) {b_first:.1f} s, {run_steps} steps in "
          f"{b_run:.2f} s = {slots / b_run:,.0f} slot-steps/s; list rebuilds "
          f"{int(np.max(np.asarray(batch.state.contacts.rebuilds)))} in {args.steps} steps",
          flush=True)
    if args.skip_alone:
        return
    a_first = a_run = 0.0
    a_slots = 0
    for s in sweep.scenes:
        r = Runner.from_simulation(prepare_deposition(s))
        f, t = timed(r, args.steps, args.chunk)
        a_first += f
        a_run += t
        a_slots += r.model.n_slots * run_steps
        print(f"  alone d={s.aspect_ratio:g} Bo={s.bond_number:g}: first chunk {f:.1f} s, "
              f"run {t:.2f} s, rebuilds {int(np.asarray(r.state.contacts.rebuilds)[0])}",
              flush=True)
    print(f"one by one: first chunks (compile) {a_first:.1f} s, run {a_run:.2f} s = "
          f"{a_slots / a_run:,.0f} slot-steps/s")
    print(f"ratio one-by-one / batch: run {a_run / b_run:.2f}x, "
          f"total {(a_first + a_run) / (b_first + b_run):.2f}x")


if __name__ == "__main__":
    main()
