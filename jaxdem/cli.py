"""The ``jaxdem`` command line: ``deposit``, ``plot``, ``sweep``, ``calibrate``.

``jaxdem deposit --aspect D --bond BO --particles N --seed S --out FILE`` runs one
deposition and writes FILE (HDF5, SPEC 5). Every :class:`~jaxdem.scene.Scene`
field has an option (``--k-n``, ``--mu``, ``--dtype``, ...), ``--config
scene.toml`` reads a scene (options override it), ``--resume`` continues from
the checkpoint ``FILE.ckpt``. Bad input is refused before anything is compiled:
one line on stderr naming the field, exit status 2, nothing written. That
includes an output that cannot be written (:mod:`jaxdem.outputs`: a file is
created and removed where each output goes) and an input file that is not a
jaxdem result or checkpoint (:func:`jaxdem.io.check_result_file`,
:func:`jaxdem.checkpoint.read_archive`). If the result cannot be written at the
end anyway, the final state is kept in ``FILE.ckpt`` and ``--resume`` writes
the result from it without stepping.

Exit status: 0 done, 1 the run failed (blow-up, measurement error, an output
that could not be written at the end), 2 bad input,
130 interrupted (a checkpoint is saved; continue with ``--resume``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import os
import re
import signal
import sys
import time
import types

from . import outputs
from .outputs import check_output_dir, check_output_file  # noqa: F401 (part of this API)
from .scene import ConfigError, Scene, coerce_fields

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ALIASES = {"aspect_ratio": "--aspect", "bond_number": "--bond", "n_grains": "--particles"}
DISPATCHED = {"sweep": "jaxdem.sweep", "calibrate": "jaxdem.calibrate",
              "export": "jaxdem.export", "report": "jaxdem.report"}


class UsageError(Exception):
    """Bad command-line input (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage block
        raise UsageError(message)


class _Terminated(BaseException):
    """SIGTERM, handled like Ctrl-C."""


def _field_help() -> dict:
    """``name: description`` lines of the Scene docstring."""
    out = {}
    for line in (Scene.__doc__ or "").splitlines():
        m = re.match(r"\s+(\w+): (.*)", line)
        if m and m.group(1) in {f.name for f in dataclasses.fields(Scene)}:
            out[m.group(1)] = m.group(2).replace("%", "%%")
    return out


def _add_scene_options(parser: argparse.ArgumentParser):
    group = parser.add_argument_group(
        "scene", "every Scene field (SI units; [w] = grain widths); overrides --config")
    helps = _field_help()
    for f in dataclasses.fields(Scene):
        flags = ([ALIASES[f.name]] if f.name in ALIASES else []) + ["--" + f.name.replace("_", "-")]
        text = f"{helps.get(f.name, f.name)} (default {f.default!r})"
        if str(f.type) == "bool":
            group.add_argument(*flags, dest=f.name, default=None, help=text,
                               action=argparse.BooleanOptionalAction)
        else:
            group.add_argument(*flags, dest=f.name, default=None, help=text,
                               metavar=str(f.type).upper())


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="jaxdem", description="Packings of cohesive elongated grains (2D DEM).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    dep = sub.add_parser("deposit", help="run one deposition and write an HDF5 result")
    dep.add_argument("--out", required=True, help="result file (HDF5)")
    dep.add_argument("--config", help="scene TOML file (flat table of Scene fields)")
    dep.add_argument("--preset", choices=("fast", "paper"), default=None,
                     help="the protocol the scene starts from (default fast: the paper's "
                     "contact softened with its restitution kept; paper: the paper's exact "
                     "parameters); --config and the scene options override it")
    dep.add_argument("--resume", action="store_true",
                     help="continue from the checkpoint OUT.ckpt (same configuration)")
    dep.add_argument("--keep-checkpoint", action="store_true",
                     help="keep OUT.ckpt with the final state instead of deleting it")
    dep.add_argument("--snapshot", metavar="PNG", help="also draw the final packing")
    dep.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    dep.add_argument("--no-measure", action="store_true",
                     help="skip the measurements (the result has no measure group)")
    dep.add_argument("--frames", type=int, default=0, metavar="K",
                     help="keep K snapshots evenly spaced in simulated time, the last the "
                          "final state, in the result's frames group (jaxdem.frames)")
    _add_scene_options(dep)

    plot = sub.add_parser("plot", help="draw the paper's figures from a result file")
    plot.add_argument("file", help="result file (HDF5)")
    plot.add_argument("--out", help="directory for the PNG files")
    plot.add_argument("--forces", action="store_true",
                      help="also draw the force chains (results with frames) and the Janssen "
                           "profiles one panel per d")
    plot.add_argument("--movie", metavar="OUT.mp4|OUT.gif",
                      help="draw the result's frames as a movie instead (jaxdem.movie)")
    plot.add_argument("--color", choices=("orientation", "pressure"), default="orientation",
                      help="movie: colour grains by orientation or by grain pressure")
    plot.add_argument("--point", type=int, default=0, metavar="I",
                      help="movie: the sweep point to draw (row I of the result)")
    plot.add_argument("--fps", type=float, default=10.0, help="movie: frames per second")
    plot.add_argument("--size", default="800x600", metavar="WxH",
                      help="movie: frame size in pixels (even numbers)")
    for name, module in DISPATCHED.items():
        sub.add_parser(name, help=f"handled by {module}.main (run 'jaxdem {name} --help')",
                       add_help=False)
    return parser


# ---- input checks (no jax work) ------------------------------------------------------


def _parse_value(field, raw):
    if isinstance(raw, bool) or str(field.type) == "str":
        return raw
    flag = ALIASES.get(field.name, "--" + field.name.replace("_", "-"))
    try:
        value = float(raw)
        if str(field.type) == "int":
            value = int(raw) if re.fullmatch(r"[+-]?\d+", raw.strip()) else value
    except ValueError:
        kind = "an integer" if str(field.type) == "int" else "a number"
        raise ConfigError(f"{field.name} ({flag}): expected {kind}, got {raw!r}") from None
    return coerce_fields(Scene, {field.name: value}, "options")[field.name]


def scene_from_args(args) -> Scene:
    """The scene: the preset (``--preset``, else the config's ``preset`` key, else
    ``"fast"``), overridden by ``--config`` (if any), overridden by the scene options."""
    from .protocol.presets import preset_fields

    data, preset = {}, getattr(args, "preset", None)
    if args.config:
        try:
            with open(args.config, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as exc:
            raise ConfigError(f"config: cannot read {args.config}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config: {args.config} is not valid TOML: {exc}") from None
        named = data.pop("preset", None)
        preset = preset or named
        data = coerce_fields(Scene, data, args.config)
    data = {**preset_fields(preset or "fast"), **data}
    for f in dataclasses.fields(Scene):
        raw = getattr(args, f.name)
        if raw is not None:
            data[f.name] = _parse_value(f, raw)
    return Scene(**data)


def _optional_module(name: str):
    """The module, or None when it is not part of this installation."""
    if name in sys.modules:
        return sys.modules[name]
    try:
        if importlib.util.find_spec(name) is None:
            return None
    except ModuleNotFoundError:
        return None
    return importlib.import_module(name)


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
    scene = scene_from_args(args)
    from . import checkpoint
    from .model import box_geometry, check_precision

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
    measure = None if args.no_measure else _optional_module("jaxdem.measure")
    if measure is None and not args.no_measure:
        print("jaxdem deposit: warning: jaxdem.measure is not available; the result will have "
              "no measure group", file=sys.stderr)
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

    from . import checkpoint, io
    from .errors import CapacityError, SimulationError
    from .model import prepare_deposition, time_step
    from .runner import Runner, progress_bar

    ts = time_step(scene)
    if not args.resume:
        from .protocol.presets import projection

        plan = projection(scene)
        print(f"projected: at most {plan.steps:,} steps ({plan.simulated:.3g} s simulated at dt = "
              f"{ts.dt:.3g} s), about {_duration(plan.wall)} on two cores", flush=True)
    bar = None if args.no_progress else progress_bar(scene.n_grains, ts.dt)
    record, last = _boundary_recorder(bar)
    recorder = None  # the run's frames (jaxdem.frames), set below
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
            from .frames import Recorder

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
    from . import checkpoint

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


# ---- plot, sweep, calibrate ----------------------------------------------------------


def plot(args) -> int:
    from . import io

    io.check_result_file(args.file)
    if args.movie:
        from .movie import main_movie

        return main_movie(args)
    if not args.out:
        raise UsageError("the following arguments are required: --out (or --movie)")
    check_output_dir(args.out, "out")
    module = _optional_module("jaxdem.plot")
    if module is None:
        raise ConfigError("plot: jaxdem.plot is not available in this installation")
    try:
        os.makedirs(args.out, exist_ok=True)
        module.plot_file(args.file, args.out, **({"forces": True} if args.forces else {}))
    except OSError as exc:  # the figures directory changed under us
        where = exc.filename or args.out
        print(f"jaxdem plot: cannot write {where} ({outputs.reason(exc)})", file=sys.stderr)
        return 1
    return 0


def _dispatch(command: str, argv: list) -> int:
    module = _optional_module(DISPATCHED[command])
    if module is None or not hasattr(module, "main"):
        _error(command, f"{DISPATCHED[command]} is not available in this installation")
        return 2
    result = module.main(argv)
    return int(result or 0)


def _error(command, message: str):
    prefix = f"jaxdem {command}" if command else "jaxdem"
    print(f"{prefix}: error: {message}", file=sys.stderr)


def main(argv=None) -> int:
    """Run the command line; returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in DISPATCHED:
        return _dispatch(argv[0], argv[1:])
    command = argv[0] if argv and not argv[0].startswith("-") else None
    try:
        args = build_parser().parse_args(argv)
        return deposit(args) if args.command == "deposit" else plot(args)
    except (UsageError, ConfigError) as exc:
        _error(command, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
