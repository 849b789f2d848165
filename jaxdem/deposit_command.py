"""``jaxdem deposit``: one deposition from the command line to a result file.

The scene comes from :func:`jaxdem.cli.scene_from_args` (preset, ``--config``,
options); everything is checked before jax compiles anything
(:func:`check_deposit`). The run prints its projected cost, checkpoints every
``checkpoint_seconds`` and on Ctrl-C / SIGTERM (exit 130, ``--resume``
continues bit for bit), and a result that cannot be written at the end keeps the
final state in ``OUT.ckpt`` (exit 1). Exit statuses: :mod:`jaxdem.cli`.
"""

from __future__ import annotations

import os
import signal
import sys
import time
import types

from .io import outputs
from .io.outputs import check_output_file
from .protocol.scene import ConfigError


class _Terminated(BaseException):
    """SIGTERM, handled like Ctrl-C."""


def _optional_module(name: str):
    from .cli import _optional_module as find

    return find(name)


def _snapshot_fn():
    """``draw(result_path, png_path)``: ``jaxdem.plot.snapshot`` if it exists, else the
    packing figure (``fig_packing``) moved to ``png_path``."""
    plot = _optional_module("jaxdem.plot")
    if plot is not None and hasattr(plot, "snapshot"):
        return plot.snapshot
    if plot is None or not hasattr(plot, "fig_packing"):
        raise ConfigError("snapshot: jaxdem.plot is not available in this installation")

    def draw(result_path: str, png_path: str):
        import shutil
        import tempfile

        work = tempfile.mkdtemp(dir=os.path.dirname(os.path.abspath(png_path)), prefix=".snap")
        try:
            os.replace(plot.fig_packing(plot.read_for_plot(result_path), work), png_path)
        finally:
            shutil.rmtree(work, ignore_errors=True)

    return draw


# ---- deposit -------------------------------------------------------------------------


def _boundary_recorder(progress):
    """A progress callable that also remembers the last chunk boundary (for Ctrl-C)."""
    last = types.SimpleNamespace(runner=None)

    def record(runner):
        last.runner = types.SimpleNamespace(
            model=runner.model, params=runner.params, state=runner.state,
            wall_seconds=runner.wall_seconds, reallocations=runner.reallocations)
        if progress is not None:
            progress(runner)

    return record, last


def _on_sigterm(signum, frame):
    raise _Terminated()


def check_deposit(args):
    """Every check of a deposit command that needs no jax: (scene, checkpoint path,
    snapshot function or None, measure module or None). Raises ConfigError."""
    from .cli import scene_from_args

    scene = scene_from_args(args)
    from .run import checkpoint
    from .protocol.model import box_geometry, check_precision, check_quench

    ckpt_path = checkpoint.checkpoint_path(args.out)
    check_output_file(args.out, "out")
    check_output_file(ckpt_path, "out (its checkpoint)")
    snapshot = None
    if args.snapshot:
        check_output_file(args.snapshot, "snapshot")
        snapshot = _snapshot_fn()
    if args.frames < 0:
        raise ConfigError(f"frames (--frames): must be >= 0, got {args.frames}")
    if args.resume:
        checkpoint.check_frames(ckpt_path, checkpoint.check_config(ckpt_path, scene), args.frames)
        checkpoint.verify(ckpt_path)
    check_precision(scene, box_geometry(scene)[1])
    check_quench(scene)
    measure = None if args.no_measure else _optional_module("jaxdem.analysis.measure")
    if measure is None and not args.no_measure:
        print("jaxdem deposit: warning: jaxdem.analysis.measure is not available; "
              "the result will have no measure group", file=sys.stderr)
    return scene, ckpt_path, snapshot, measure


def _measure(measure, runner):
    """The measurement dict as numpy, or None (with a message) if it fails."""
    import numpy as np

    try:
        raw = measure.measure(runner.model, runner.params, runner.state)
        return {k: np.asarray(v) for k, v in raw.items()}
    except Exception as exc:  # keep the packing even if a measurement fails
        print(f"jaxdem deposit: measurement failed ({type(exc).__name__}: {exc}); "
              "writing the result without the measure group", file=sys.stderr)
        return None


def deposit(args) -> int:
    t_start = time.perf_counter()
    scene, ckpt_path, snapshot, measure = check_deposit(args)

    # ---- inputs are valid: from here on jax compiles and runs ----
    import numpy as np

    from .run import checkpoint
    from .io import results as io
    from .engine.errors import CapacityError, SimulationError
    from .protocol.model import prepare_deposition, time_step
    from .run.runner import Runner, progress_bar

    ts = time_step(scene)
    if not args.resume:
        from .protocol.presets import projection
        from .protocol.scales import feed_number, feed_rate

        plan = projection(scene)
        print(f"projected: at most {plan.steps:,} steps ({plan.simulated:.3g} s simulated at dt = "
              f"{ts.dt:.3g} s), about {_duration(plan.wall)} on two cores; feed scheduled at "
              f"{feed_rate(scene):.3g} grains/s (feed number {feed_number(scene):.2g})",
              flush=True)
    bar = None if args.no_progress else progress_bar(scene.n_grains, ts.dt)
    record, last = _boundary_recorder(bar)
    recorder = None  # the run's frames (jaxdem.io.frames), set below
    save = lambda runner, path=ckpt_path: checkpoint.save(  # noqa: E731
        path, runner, scene, frames=recorder)
    options = dict(chunk_steps=scene.chunk_steps, progress=record,
                   checkpoint=outputs.tolerant(save, ckpt_path, "jaxdem deposit"),
                   checkpoint_seconds=scene.checkpoint_seconds,
                   hint=f"dt = {ts.dt:.3g} s, contact time {ts.contact_time:.3g} s")
    if args.resume:
        runner = checkpoint.restore(checkpoint.load(ckpt_path, scene), width=[scene.width],
                                    **options)
        done = bool(np.all(np.asarray(runner.state.feed.done)))
        print(f"{'writing the result of the finished run' if done else 'resuming'} from step "
              f"{int(runner.steps.min())} ({ckpt_path})", file=sys.stderr)
    else:
        runner = Runner.from_simulation(prepare_deposition(scene), **options)
        if args.frames:
            from .io.frames import Recorder

            runner.frames = Recorder.for_run(runner, args.frames, [scene.width])
    recorder = runner.frames

    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        previous = None
    try:
        runner.run_deposition()
    except (KeyboardInterrupt, _Terminated):
        _end_bar(bar)
        return _interrupted(save, last.runner, ckpt_path)
    except (SimulationError, CapacityError) as exc:
        _end_bar(bar)
        print(f"jaxdem deposit: {exc}", file=sys.stderr)
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    _end_bar(bar)

    measurements = _measure(measure, runner) if measure is not None else None
    try:
        io.write_run(args.out, runner, [scene], measurements=measurements)
    except Exception as exc:  # disk full, permissions changed: keep the final state
        kept = outputs.keep_state(save, runner, ckpt_path)[1]
        print(f"jaxdem deposit: {outputs.failed_write(args.out, exc, kept)}", file=sys.stderr)
        return 1
    status = 1 if measure is not None and measurements is None else 0
    status = max(status, _after_result(args, save, runner, ckpt_path, snapshot))

    steps = int(runner.steps.max())
    verdict = ("relaxed" if bool(runner.state.feed.relaxed.all())
               else "NOT relaxed: step limit reached")
    st = runner.state
    ke = float((st.kinetic_energy / _positive(st.feed.ke_reference)).max())
    print(f"{verdict} ({steps} steps, {steps * ts.dt:.4g} s simulated; kinetic energy "
          f"{ke:.1e} of its peak, largest net force {float(st.force_residual.max()):.1e} m g; "
          "wall time "
          f"{runner.wall_seconds:.1f} s integrating, {time.perf_counter() - t_start:.1f} s "
          f"this session); wrote {args.out}")
    return status


def _duration(seconds: float) -> str:
    """``"40 s"``, ``"12 min"``, ``"3.1 h"``, ``"165 days"``."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 172800:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.0f} days"


def _positive(x):
    """``max(x, tiny)`` elementwise (a peak kinetic energy of 0 on an empty run)."""
    import numpy as np

    return np.maximum(np.asarray(x), 1e-300)


def _interrupted(save, boundary, ckpt_path: str) -> int:
    """Ctrl-C / SIGTERM: checkpoint the last chunk boundary (resumes bit for bit); 130."""
    if boundary is None:
        print("jaxdem deposit: interrupted before the first chunk finished", file=sys.stderr)
        return 130
    step = int(boundary.state.step.min())
    try:
        save(boundary)
    except OSError as exc:
        print(f"jaxdem deposit: interrupted at step {step}; cannot write checkpoint {ckpt_path} "
              f"({outputs.reason(exc)})", file=sys.stderr)
        return 130
    print(f"jaxdem deposit: interrupted at step {step}; checkpoint {ckpt_path}; continue with "
          "--resume", file=sys.stderr)
    return 130


def _after_result(args, save, runner, ckpt_path: str, snapshot) -> int:
    """With the result written: keep or remove the checkpoint, draw the snapshot.
    1 (with a line on stderr) if either failed, else 0."""
    from .run import checkpoint

    status = 0
    if args.keep_checkpoint:
        try:
            save(runner)
        except OSError as exc:
            print(f"jaxdem deposit: wrote {args.out}, but cannot write the checkpoint "
                  f"{ckpt_path} ({outputs.reason(exc)})", file=sys.stderr)
            status = 1
    else:
        checkpoint.maybe_remove(ckpt_path)
    if snapshot is not None:
        try:
            snapshot(args.out, args.snapshot)
        except Exception as exc:
            print(f"jaxdem deposit: wrote {args.out}, but cannot write the snapshot "
                  f"{args.snapshot} ({outputs.reason(exc)}); draw it with jaxdem plot",
                  file=sys.stderr)
            status = 1
    return status


def _end_bar(bar):
    if bar is not None:
        sys.stderr.write("\n")
        sys.stderr.flush()
