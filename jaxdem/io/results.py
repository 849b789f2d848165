"""Result files: the HDF5 layout of SPEC 5, written atomically, and read back.

A result file holds one run or one sweep with a leading batch axis ``B``
(``B = 1`` for a single run), ``N`` grain slots per scene:

==========================  ===========  ===============================================
dataset                     shape        meaning [unit]
==========================  ===========  ===============================================
``aspect``                  (B,)         aspect ratio ``d`` [1]
``bond``                    (B,)         granular Bond number ``Bo_g`` [1]
``state/position``          (B, N, 2)    centres of mass [w]
``state/angle``             (B, N)       axis against the horizontal [rad]
``state/active``            (B, N)       slot holds a grain (bool)
``measure/*``               (B, ...)     the measurement dict (:mod:`jaxdem.analysis.measure`);
                                         axis datasets (names ending ``_depth`` or
                                         ``_bins``) have no batch axis
``relaxed``                 (B,)         the packing relaxed before the step limit (bool)
``steps``                   (B,)         steps integrated
``frames/*``                (B, F, ...)  optional: snapshots of the run in the packed
                                         layout of :mod:`jaxdem.io.frames` (chunked,
                                         gzip-compressed, one chunk per frame)
==========================  ===========  ===============================================

Root attributes: ``format_version`` (:data:`FORMAT_VERSION`; files without it
are version 1), ``jaxdem_version``, ``config`` (the full scene or sweep as
TOML text), the unit system (``units`` as one sentence, and ``length_unit``,
``time_unit``, ``mass_unit``, ``force_unit``, ``stress_unit``), ``dt`` [s],
``wall_seconds`` [s] (time spent integrating) and ``width`` (``w`` [m], the
length unit of positions). ``dt`` and ``width`` are scalars when every scene
shares them, else arrays of shape (B,).

Files are written to a temporary file in the target directory, flushed and
fsynced, then renamed over the target (:func:`atomic_path`), so a crash never
leaves a truncated result: the target is either absent, the old file or the
complete new one.

Reading: :func:`check_result_file` (cheap, structure only) and
:func:`open_result` (everything) refuse a file that is missing, not HDF5,
truncated, not a jaxdem result or from a newer format version with one
:class:`ResultFileError` line naming the file; commands that read results
(``plot``, ``report``, ``export``) call them before any work.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from typing import Mapping, Optional, Sequence

import h5py
import numpy as np

from ..protocol.scene import ConfigError, Scene

FORMAT_VERSION = 1  # the result layout; a reader refuses files of a later version

UNITS = ("lengths in grain widths w (attribute width gives w in m), time in s, mass in kg, "
         "force in N, 2D stress in N/m, angles in rad")
UNIT_ATTRS = {"length_unit": "w", "time_unit": "s", "mass_unit": "kg", "force_unit": "N",
              "stress_unit": "N/m", "angle_unit": "rad"}

# units of the datasets (stored as the dataset attribute ``unit``)
DATASET_UNITS = {
    "aspect": "1", "bond": "1", "state/position": "w", "state/angle": "rad",
    "state/active": "bool", "relaxed": "bool", "steps": "1",
    "measure/packing_fraction": "1", "measure/density_profile": "1",
    "measure/density_depth": "y / y_max", "measure/orientation_hist": "1/rad",
    "measure/orientation_bins": "rad", "measure/order": "1", "measure/principal_hist": "1/rad",
    "measure/pressure_profile": "N/m", "measure/pressure_depth": "h / W",
    "measure/janssen_sigma_m": "N/m", "measure/janssen_hs_over_w": "1",
    "measure/principal_bins": "rad", "measure/janssen_residual": "N/m",
    "measure/surface_height": "w", "measure/y_max": "w", "measure/bulk_region": "w",
    "measure/box_width": "w",
}

# measurement entries named like this have no batch axis (shared coordinates)
AXIS_SUFFIXES = ("_depth", "_bins")

REQUIRED = ("aspect", "bond", "state/position", "state/angle", "state/active", "relaxed", "steps")
SPEC_MEASURE_KEYS = ("packing_fraction", "density_profile", "density_depth", "orientation_hist",
                "orientation_bins", "order", "principal_hist", "pressure_profile",
                "pressure_depth", "janssen_sigma_m", "janssen_hs_over_w")


def _version() -> str:
    from .. import __version__

    return __version__


def fsync_dir(directory: str):
    """Make a rename in ``directory`` durable (best effort on odd filesystems)."""
    with contextlib.suppress(OSError):
        fd = os.open(directory or ".", os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str):
    """Yield a temporary path next to ``path``; on success fsync it and rename it over.

    ``path``'s directory is created if missing.

    On any exception (or interrupt) the temporary file is removed and ``path``
    is left as it was.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".",
                               suffix=".tmp")
    os.close(fd)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    fsync_dir(directory)


def _per_scene(values, b: int, name: str):
    """A scalar when all ``b`` values agree, else a (b,) array."""
    arr = np.broadcast_to(np.asarray(values, float), (b,)) if np.ndim(values) == 0 \
        else np.asarray(values, float).reshape(-1)
    if arr.shape != (b,):
        raise ValueError(f"{name}: expected {b} values, got shape {np.shape(values)}")
    return float(arr[0]) if np.all(arr == arr[0]) else arr


def _measure_arrays(measurements: Mapping, b: int) -> dict:
    out = {}
    for key, value in measurements.items():
        arr = np.asarray(value)
        if key.endswith(AXIS_SUFFIXES):
            if arr.ndim == 2:  # a batched measurement returns the axis per scene
                if not np.all(arr == arr[:1]):
                    raise ValueError(f"measure/{key}: differs between scenes")
                arr = arr[0]
            if arr.ndim != 1:
                raise ValueError(f"measure/{key}: expected a 1-D axis, got shape {arr.shape}")
        elif arr.ndim == 0 or arr.shape[0] != b:
            raise ValueError(f"measure/{key}: expected leading batch axis {b}, got {arr.shape}")
        out[key] = arr
    return out


def write_result(path: str, *, config, aspect, bond, position, angle, active, relaxed, steps,
                 dt, wall_seconds: float, width, measurements: Optional[Mapping] = None,
                 frames: Optional[Mapping] = None) -> None:
    """Write a result file in the SPEC 5 layout, atomically.

    Args:
        path: target file (its directory must exist).
        config: the :class:`~jaxdem.protocol.scene.Scene` or the TOML text of the scene/sweep.
        aspect, bond: (B,) aspect ratio and Bond number of each scene.
        position: (B, N, 2) [w]; angle: (B, N) [rad]; active: (B, N) bool.
        relaxed: (B,) bool; steps: (B,) steps integrated.
        dt: time step [s], scalar or (B,); wall_seconds: time spent integrating [s].
        width: grain width ``w`` [m], scalar or (B,).
        measurements: ``{name: array}`` from :func:`jaxdem.analysis.measure.measure`, or
            None to write no ``measure`` group.
        frames: packed frames (:meth:`jaxdem.io.frames.Recorder.packed`), or None to
            write no ``frames`` group.
    """
    text = config.to_toml() if isinstance(config, Scene) else str(config)
    position = np.asarray(position)
    if position.ndim != 3 or position.shape[2] != 2:
        raise ValueError(f"position: expected shape (B, N, 2), got {position.shape}")
    b, n = position.shape[:2]
    data = {
        "aspect": np.asarray(aspect, float).reshape(-1), "bond": np.asarray(bond, float).reshape(-1),
        "state/position": position, "state/angle": np.asarray(angle),
        "state/active": np.asarray(active, bool), "relaxed": np.asarray(relaxed, bool).reshape(-1),
        "steps": np.asarray(steps, np.int64).reshape(-1),
    }
    for key in ("aspect", "bond", "relaxed", "steps"):
        if data[key].shape != (b,):
            raise ValueError(f"{key}: expected shape ({b},), got {data[key].shape}")
    for key in ("state/angle", "state/active"):
        if data[key].shape != (b, n):
            raise ValueError(f"{key}: expected shape ({b}, {n}), got {data[key].shape}")
    if measurements is not None:
        data.update({"measure/" + k: v for k, v in _measure_arrays(measurements, b).items()})
        missing = [k for k in SPEC_MEASURE_KEYS if k not in measurements]
        if missing:
            warnings.warn(f"measure: SPEC 5 names missing from the result: {', '.join(missing)}",
                          RuntimeWarning, stacklevel=2)
    attrs = {"format_version": FORMAT_VERSION, "jaxdem_version": _version(), "config": text,
             "units": UNITS, **UNIT_ATTRS, "dt": _per_scene(dt, b, "dt"),
             "wall_seconds": float(wall_seconds), "width": _per_scene(width, b, "width")}

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for key, value in attrs.items():
                f.attrs[key] = value
            for key, value in data.items():
                ds = f.create_dataset(key, data=value)
                if key in DATASET_UNITS:
                    ds.attrs["unit"] = DATASET_UNITS[key]
            if frames is not None:
                _write_frames(f, frames, b)
            f.flush()


def _write_frames(f, frames: Mapping, b: int) -> None:
    """The ``frames`` group: per-frame arrays chunked one frame per chunk, gzip."""
    from .frames import UNITS

    group = f.create_group("frames")
    for key, value in frames.items():
        value = np.asarray(value)
        if value.ndim == 0 or (key not in ("contact_pair", "contact_point", "contact_force")
                               and value.shape[0] != b):
            raise ValueError(f"frames/{key}: expected leading batch axis {b}, got {value.shape}")
        options = {}
        if value.size:
            chunks = (1, 1) + value.shape[2:] if value.ndim >= 3 else True
            options = dict(chunks=chunks, compression="gzip", compression_opts=4, shuffle=True)
        ds = group.create_dataset(key, data=value, **options)
        ds.attrs["unit"] = UNITS.get(key, "1")


def write_run(path: str, runner, scenes: Sequence[Scene], config=None,
              measurements: Optional[Mapping] = None) -> None:
    """Write the state of a finished :class:`~jaxdem.run.runner.Runner` (batch of ``scenes``),
    with its frames when it keeps some (``runner.frames``).

    ``config`` defaults to the single scene; pass the sweep's TOML text for a sweep.
    """
    scenes = list(scenes)
    state = runner.state
    b = np.asarray(state.step).shape[0]
    if len(scenes) != b:
        raise ValueError(f"write_run: {len(scenes)} scenes for a batch of {b}")
    if config is None:
        if len(scenes) != 1:
            raise ValueError("write_run: pass the sweep's TOML text as config")
        config = scenes[0]
    write_result(
        path, config=config,
        aspect=[s.aspect_ratio for s in scenes], bond=[s.bond_number for s in scenes],
        position=np.asarray(state.grains.position), angle=np.asarray(state.grains.angle),
        active=np.asarray(state.grains.active), relaxed=np.asarray(state.feed.relaxed),
        steps=np.asarray(state.step), dt=np.asarray(runner.params.dt, float),
        wall_seconds=runner.wall_seconds, width=[s.width for s in scenes],
        measurements=measurements,
        frames=runner.frames.packed() if getattr(runner, "frames", None) is not None else None)


class ResultFileError(ConfigError):
    """A file that cannot be read as a jaxdem result: one line naming the file."""


def _open_error(path: str, exc: OSError) -> ResultFileError:
    """What h5py's failure to open ``path`` means, as one line."""
    text = str(exc)
    reason = text[text.find("(") + 1:text.rfind(")")] if "(" in text else text
    if "truncated" in text:
        return ResultFileError(f"{path}: truncated HDF5 file (the write did not finish or the "
                               f"copy is incomplete: {reason})")
    return ResultFileError(f"{path}: cannot be opened as HDF5 ({reason})")


def _check_layout(path: str, f) -> None:
    """The jaxdem layout: the required datasets and a format version this reads."""
    missing = [k for k in REQUIRED if not isinstance(f.get(k), h5py.Dataset)]
    if missing:
        raise ResultFileError(f"{path}: HDF5 but not a jaxdem result file (missing "
                              f"{', '.join(missing)})")
    raw = f.attrs.get("format_version", 1)
    try:
        version = int(raw)
    except (TypeError, ValueError):
        raise ResultFileError(f"{path}: format_version {raw!r} is not an integer") from None
    if version > FORMAT_VERSION:
        written = f.attrs.get("jaxdem_version", "?")
        written = written.decode() if isinstance(written, bytes) else written
        raise ResultFileError(
            f"{path}: result format version {version} (written by jaxdem {written}); this "
            f"jaxdem {_version()} reads version {FORMAT_VERSION} and older: upgrade jaxdem")


@contextlib.contextmanager
def _opened(path: str):
    """``h5py.File(path, "r")`` whose failures are one-line :class:`ResultFileError`."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ResultFileError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ResultFileError(f"{path}: a directory, not a result file")
    if not os.path.isfile(path) or not os.access(path, os.R_OK):
        raise ResultFileError(f"{path}: not a readable file")
    try:
        is_hdf5 = h5py.is_hdf5(path)
    except OSError as exc:
        raise ResultFileError(f"{path}: cannot be read ({exc})") from None
    if not is_hdf5:
        raise ResultFileError(f"{path}: not an HDF5 file (no HDF5 signature)")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise _open_error(path, exc) from None
    with f:
        _check_layout(path, f)
        yield f


def check_result_file(path: str) -> None:
    """Refuse, with one :class:`ResultFileError` line naming ``path``, a file that is
    missing, not HDF5, truncated, not a jaxdem result or of a newer format version.

    Reads the structure only (no dataset contents): cheap enough to call before
    any work. :func:`open_result` also reads the data.
    """
    with _opened(path):
        pass


def open_result(path: str) -> dict:
    """:func:`read_result` whose every failure, reading the data included, is one
    :class:`ResultFileError` line naming ``path`` (for commands: exit status 2)."""
    try:
        return read_result(path)
    except ResultFileError:
        raise
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise ResultFileError(f"{path}: damaged result file ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


def read_result(path: str) -> dict:
    """Read a result file into numpy arrays.

    Returns a dict keyed by the dataset paths (``"aspect"``, ``"state/position"``,
    ``"measure/order"``, ...), plus ``"attrs"`` (the root attributes), ``"config"``
    (the TOML text) and ``"scene"`` (the :class:`Scene` when the config is a single
    scene, else None). A file that is not a readable jaxdem result raises
    :class:`ResultFileError` (a ValueError).
    """
    out: dict = {}
    with _opened(path) as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]

        f.visititems(visit)
        attrs = {}
        for key, value in f.attrs.items():
            attrs[key] = value.decode() if isinstance(value, bytes) else value
    out["attrs"] = attrs
    out["config"] = str(attrs.get("config", ""))
    try:
        out["scene"] = Scene.from_toml(out["config"], where=f"{path} config")
    except ConfigError:
        out["scene"] = None  # a sweep: its own module parses it
    return out


def read_scene(path: str) -> Scene:
    """The :class:`Scene` stored in a single-run result file."""
    scene = read_result(path)["scene"]
    if scene is None:
        raise ConfigError(f"{path}: config is not a single scene (a sweep file?)")
    return scene
