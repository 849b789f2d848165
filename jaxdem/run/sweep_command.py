"""``jaxdem sweep FILE --out RESULT.h5``: the command line of :mod:`jaxdem.run.sweep`.

Reads and checks the sweep file and the outputs before anything compiles (bad input
is one line and exit status 2), prints the projected cost, runs the sweep with
SIGTERM turned into an interrupt (the batch in progress is checkpointed), then
prints the grid's table (:func:`summary`) and the paper's findings
(:mod:`jaxdem.report`).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys

from ..protocol.scene import ConfigError
from .sweep import SweepResult, parts_path, run_sweep
from .sweep_batch import SweepError
from .sweep_file import Sweep, load_sweep


def build_parser() -> argparse.ArgumentParser:
    from ..cli import _Parser

    p = _Parser(prog="jaxdem sweep", description="Run a sweep file as batched depositions.")
    p.add_argument("file", help="sweep file (TOML: [scene], [grid], [sweep])")
    p.add_argument("--out", required=True, help="result file (HDF5, one row per grid point)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT.parts.npz / OUT.ckpt (same sweep file)")
    p.add_argument("--max-batch", type=int, default=0, metavar="B",
                   help="most points per device in one batch (default: from the measured "
                        "memory footprint)")
    p.add_argument("--batching", choices=("auto", "grid", "shape"), default="",
                   help="what a batch holds: one static model for the whole grid (grid), "
                        "points of equal shapes with their own model (shape); default: "
                        "[sweep] batching, auto = shape on CPU, grid on accelerators")
    p.add_argument("--workers", type=int, default=-1, metavar="N",
                   help="batches integrated at once, one per device (default: [sweep] "
                        "workers; 0 = one per CPU core on CPU, 1 elsewhere)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (one process per host)")
    return p


def initialize_distributed():
    """``jax.distributed.initialize()``: automatic under Slurm, Open MPI and on TPU
    pods; elsewhere from ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0),
    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``."""
    import jax

    env = os.environ
    kwargs = {}
    if "JAX_COORDINATOR_ADDRESS" in env:
        try:
            kwargs = dict(coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
                          num_processes=int(env["JAX_NUM_PROCESSES"]),
                          process_id=int(env["JAX_PROCESS_ID"]))
        except (KeyError, ValueError) as exc:
            raise ConfigError(f"distributed: JAX_COORDINATOR_ADDRESS needs integer "
                              f"JAX_NUM_PROCESSES and JAX_PROCESS_ID ({exc})") from None
    jax.distributed.initialize(**kwargs)


def _on_sigterm(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    """``jaxdem sweep FILE --out RESULT.h5 [--resume] [--max-batch B]``; the exit status.

    0 done, 1 a point blew up or an output could not be written (the finished
    batches are kept: --resume), 2 bad input (one line naming the field or the
    file, nothing compiled), 130 interrupted (checkpoint saved; continue with --resume).
    """
    from ..cli import UsageError
    from ..io.outputs import OutputError
    from .sweep_checks import check_outputs, check_resume, write_failed_midway

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
        if args.max_batch < 0:
            raise ConfigError(f"max_batch (--max-batch): must be >= 1, got {args.max_batch}")
        if args.workers < -1:
            raise ConfigError(f"workers (--workers): must be >= 0, got {args.workers}")
        sweep = load_sweep(args.file)
        check_outputs(args.out)
        if args.resume:
            check_resume(args.out, sweep)
    except (UsageError, ConfigError) as exc:
        print(f"jaxdem sweep: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)

    if not args.resume:
        from ..cli import _duration
        from ..protocol.presets import projection

        plans = [projection(scene) for scene in sweep.scenes]
        print(f"projected: at most {sum(p.steps for p in plans):,} steps over {sweep.n_points} "
              f"points, about {_duration(sum(p.wall for p in plans))} on two cores", flush=True)
    workers = args.workers if args.workers >= 0 else sweep.options.workers
    if not args.resume and workers != 1:
        from .sharding import request_cpu_devices

        request_cpu_devices(workers or os.cpu_count() or 1, sweep.n_points)
    import jax

    if args.distributed:
        try:
            initialize_distributed()
        except ConfigError as exc:
            print(f"jaxdem sweep: error: {exc}", file=sys.stderr)
            return 2
    from ..engine.errors import CapacityError

    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        previous = None
    try:
        result = run_sweep(sweep, args.out, resume=args.resume, progress=not args.no_progress,
                           max_batch=args.max_batch, batching=args.batching,
                           workers=args.workers)
    except KeyboardInterrupt:
        print(f"jaxdem sweep: interrupted; continue with --resume ({parts_path(args.out)})",
              file=sys.stderr)
        return 130
    except (SweepError, CapacityError, OutputError) as exc:
        print(f"jaxdem sweep: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a parts file or checkpoint could not be written mid-run
        print(write_failed_midway(args.out, exc), file=sys.stderr)
        return 1
    except ConfigError as exc:
        print(f"jaxdem sweep: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if jax.process_index() == 0:
        print(summary(sweep, result))
        _report(args.out)
    return 0


def _report(path: str):
    """The paper's findings on the written result (``jaxdem report``); a failure to
    read it back is one line, the sweep has succeeded."""
    from ..report import print_report

    print()
    try:
        print_report(path)
    except Exception as exc:  # the result is written; the report is a reading of it
        print(f"jaxdem sweep: wrote {path}, but cannot report on it ({exc})", file=sys.stderr)


def summary(sweep: Sweep, result: SweepResult) -> str:
    """A table of the grid's main measurements and the run's speed."""

    d = result.data
    keys = [("packing_fraction", "phi"), ("order", "S"), ("janssen_sigma_m", "sigma_m[N/m]"),
            ("janssen_hs_over_w", "h_s/W"), ("kinetic_energy_ratio", "KE/KE_max"),
            ("force_residual", "F_res/mg")]
    head = "".join(f"{k:>16}" for k in sweep.grid) + "".join(f"{h:>14}" for _, h in keys)
    lines = [head + f"{'relaxed':>9}{'steps':>9}"]
    for i in range(sweep.n_points):
        row = "".join(f"{getattr(sweep.scenes[i], k)!s:>16}" for k in sweep.grid)
        row += "".join(f"{float(d['measure/' + k][i]):>14.4g}" if 'measure/' + k in d
                       else f"{'-':>14}" for k, _ in keys)
        lines.append(row + f"{bool(d['relaxed'][i])!s:>9}{int(d['steps'][i]):>9}")
    wall = result.wall_seconds
    rate = result.slot_steps / wall if wall > 0 else math.nan
    summed = f" summed over {result.workers} workers" if result.workers > 1 else ""
    lay = result.layout
    memory = (f" (measured {lay.per_point_bytes / 2**20:.1f} MiB per point, "
              f"{lay.available_bytes / 2**30:.1f} GiB available per device)"
              if lay.per_point_bytes else "")
    sizes = sorted(set(lay.sizes))
    lines.append(f"{sweep.n_points} points in {len(lay.batches)} batch(es) of "
                 f"{'/'.join(map(str, sizes))} ({lay.batching} model) on "
                 f"{result.n_devices} device(s){memory}; "
                 f"{wall:.1f} s integrating{summed}, {rate:,.0f} rod-steps/s per worker (slots, "
                 "padding included); "
                 f"wrote {result.path}")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
