"""Batch efficiency: a sweep grid as batches against its scenes one by one.

    python benchmarks/sweep_batch.py --full [--sweep sweeps/quick-damped.toml]
    python benchmarks/sweep_batch.py [--steps 2000]        # fixed horizon, a minute

Same process, one after another:

- ``grid``: the grid as one batch (``batching = "grid"``: the grid's static
  model, capacities of the largest point, one compiled program);
- ``shape``: ``batching = "shape"`` (points of equal shapes batched together,
  each batch in its own points' shapes; the CPU default);
- ``workers``: one point per batch in its own shapes, as many batches at once
  as there are CPU cores, one per CPU device (``workers = 0``, the CPU default
  of ``jaxdem sweep``);
- one by one: every scene through ``prepare_deposition`` (its own static
  model, as ``jaxdem deposit`` runs it), one after another.

The process asks for one CPU device per core before jax starts, so every mode
runs in the same process; a single-device computation runs at the same speed
with one or two CPU devices (0.92 against 0.96 ms per step of a d = 10 point).

``--full`` runs whole depositions (feed, settle, relax) through
``run_sweep``, so a batch runs until its slowest point is done. Without it
every side runs the same ``--steps`` steps of every scene. Wall times of the
integration and of compilation are reported apart, and their sum.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxdem.analysis.measure import measure  # noqa: E402
from jaxdem.protocol.model import prepare_deposition  # noqa: E402
from jaxdem.run.runner import Runner  # noqa: E402
from jaxdem.run.sweep import batch_simulation, grid_model, load_sweep, run_sweep  # noqa: E402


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


def horizon(sweep, steps: int, chunk: int, alone: bool):
    """Fixed horizon: per point-step cost of each shape group as one batch (its
    own shapes) against its points alone, and of the whole grid as one batch."""
    from jaxdem.run import sharding as sh

    model = grid_model(sweep.scenes)
    sim = batch_simulation(sweep.scenes, model)
    batch = Runner(sim.model, sim.params, sim.state)
    b_first, b_run = timed(batch, steps, chunk)
    run = steps - chunk
    print(f"grid batch of {sweep.n_points}: first chunk (compile) {b_first:.1f} s, "
          f"{run} steps in {b_run:.2f} s = {1e3 * b_run / run / sweep.n_points:.3f} ms per "
          f"point-step; list rebuilds {int(np.max(np.asarray(batch.state.contacts.rebuilds)))}",
          flush=True)
    if not alone:
        return
    a_first = a_run = 0.0
    for group in sh.shape_groups(sweep.scenes):
        scenes = [sweep.scenes[i] for i in group]
        g = batch_simulation(scenes, grid_model(scenes))
        _, g_run = timed(Runner(g.model, g.params, g.state), steps, chunk)
        own = []
        for s in scenes:
            r = Runner.from_simulation(prepare_deposition(s))
            f, t = timed(r, steps, chunk)
            a_first, a_run = a_first + f, a_run + t
            own.append(t)
        d = scenes[0].aspect_ratio
        print(f"  d={d:g}: group of {len(group)} as one batch "
              f"{1e3 * g_run / run / len(group):.3f} ms per point-step, alone "
              f"{', '.join(f'{1e3 * t / run:.3f}' for t in own)} ms per step "
              f"(alone / batch {sum(own) / g_run:.2f}x)", flush=True)
    print(f"one by one: first chunks (compile) {a_first:.1f} s, run {a_run:.2f} s")
    print(f"ratio one-by-one / grid batch: run {a_run / b_run:.2f}x, "
          f"total {(a_first + a_run) / (b_first + b_run):.2f}x")


def full(sweep, modes, keep=None):
    rows = {}
    tmp = keep or tempfile.mkdtemp(prefix="jaxdem-sweep-batch-")
    os.makedirs(tmp, exist_ok=True)
    for mode in modes:
        t0 = time.perf_counter()
        if mode == "one-by-one":
            run_s = 0.0
            steps = []
            for s in sweep.scenes:
                r = Runner.from_simulation(prepare_deposition(s), chunk_steps=sweep.chunk_steps)
                r.run_deposition()
                np.asarray(measure(r.model, r.params, r.state)["packing_fraction"])
                run_s += r.wall_seconds
                steps.append(int(r.steps[0]))
                print(f"  one-by-one d={s.aspect_ratio:g} Bo={s.bond_number:g}: "
                      f"{steps[-1]} steps, {r.wall_seconds:.1f} s", flush=True)
            batches = sweep.n_points
        else:
            one = mode == "grid"
            res = run_sweep(sweep, os.path.join(tmp, f"{mode}.h5"), progress=False,
                            batching="shape" if mode == "workers" else mode,
                            max_batch=sweep.n_points if one else 0,
                            workers=0 if mode == "workers" else 1)
            run_s, steps = res.wall_seconds, [int(x) for x in res.data["steps"]]
            batches = len(res.layout.batches)
        total = time.perf_counter() - t0
        rows[mode] = dict(integrate_s=run_s, total_s=total, batches=batches,
                          steps_max=max(steps), steps_sum=sum(steps))
        print(f"{mode}: {batches} batch(es), integrating {run_s:.1f} s, process wall "
              f"{total:.1f} s (compilation and measurement included)", flush=True)
    print(json.dumps(rows))
    if "one-by-one" in rows:
        base = rows["one-by-one"]["total_s"]
        for mode, r in rows.items():
            print(f"| {mode} | {r['batches']} | {r['integrate_s']:.0f} | {r['total_s']:.0f} | "
                  f"{base / r['total_s']:.2f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sweep", default="sweeps/quick-damped.toml")
    p.add_argument("--full", action="store_true", help="whole depositions")
    p.add_argument("--modes", default="one-by-one,workers,shape,grid",
                   help="with --full: comma-separated subset of one-by-one, workers, shape, grid")
    p.add_argument("--steps", type=int, default=2000, help="horizon per scene")
    p.add_argument("--chunk", type=int, default=500, help="steps per compiled chunk")
    p.add_argument("--skip-alone", action="store_true")
    p.add_argument("--keep", default=None, metavar="DIR",
                   help="with --full: write the sweeps' result files (MODE.h5) here")
    args = p.parse_args(argv)
    if not args.full and args.steps <= args.chunk:
        p.error(f"--steps: {args.steps} must exceed --chunk {args.chunk} (the first chunk "
                "compiles and is not timed)")
    sweep = load_sweep(args.sweep)
    jax.config.update("jax_num_cpu_devices", min(os.cpu_count() or 1, sweep.n_points))
    if args.full:
        full(sweep, args.modes.split(","), args.keep)
    else:
        horizon(sweep, args.steps, args.chunk, not args.skip_alone)


if __name__ == "__main__":
    main()
