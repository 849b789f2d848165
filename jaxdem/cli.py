"""The ``jaxdem`` command line: ``deposit``, ``plot``, ``sweep``, ``calibrate``.

``jaxdem deposit --aspect D --bond BO --particles N --seed S --out FILE`` runs one
deposition and writes FILE (HDF5, SPEC 5). Every :class:`~jaxdem.protocol.scene.Scene`
field has an option (``--k-n``, ``--mu``, ``--dtype``, ...), ``--config
scene.toml`` reads a scene (options override it), ``--resume`` continues from
the checkpoint ``FILE.ckpt``. Bad input is refused before anything is compiled:
one line on stderr naming the field, exit status 2, nothing written. That
includes an output that cannot be written (:mod:`jaxdem.io.outputs`: a file is
created and removed where each output goes) and an input file that is not a
jaxdem result or checkpoint (:func:`jaxdem.io.results.check_result_file`,
:func:`jaxdem.run.checkpoint.read_archive`). If the result cannot be written at the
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
import sys

from .io import outputs
from .deposit_command import _after_result, _duration, _interrupted, deposit  # noqa: F401
from .io.outputs import check_output_dir, check_output_file  # noqa: F401 (part of this API)
from .protocol.scene import ConfigError, Scene, coerce_fields

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ALIASES = {"aspect_ratio": "--aspect", "bond_number": "--bond", "n_grains": "--particles"}
DISPATCHED = {"sweep": "jaxdem.run.sweep_command", "calibrate": "jaxdem.calibrate",
              "export": "jaxdem.io.export", "report": "jaxdem.report"}


class UsageError(Exception):
    """Bad command-line input (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage block
        raise UsageError(message)


def _field_help() -> dict:
    """Each field's description in the Scene docstring (``name: text`` at the fields'
    indentation, with its deeper-indented continuation lines), as one line."""
    names = {f.name for f in dataclasses.fields(Scene)}
    out, current, indent = {}, None, None
    for line in (Scene.__doc__ or "").splitlines():
        depth = len(line) - len(line.lstrip())
        m = re.match(r"\s+(\w+): (.*)", line)
        if m and m.group(1) in names and depth == (indent or depth):
            indent, current = depth, m.group(1)
            out[current] = m.group(2)
        elif current is not None and line.strip() and depth > indent:
            out[current] += " " + line.strip()
        else:
            current = None
    return {name: text.replace("%", "%%") for name, text in out.items()}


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
                          "final state, in the result's frames group (jaxdem.io.frames)")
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
    ``"fast"``), overridden by ``--config`` (if any), overridden by the scene options; a
    feed given in one form (``--feed-rate``, ``--feed-number``) replaces the other
    (:func:`jaxdem.protocol.presets.overridden`)."""
    from .protocol.presets import overridden, preset_fields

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
    options = {f.name: _parse_value(f, getattr(args, f.name))
               for f in dataclasses.fields(Scene) if getattr(args, f.name) is not None}
    data = overridden(data, options)
    return Scene(**overridden(preset_fields(preset or "fast", data.get("bond_number", 0.0)), data))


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


# ---- plot, sweep, calibrate ----------------------------------------------------------


def plot(args) -> int:
    from .io import results as io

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
