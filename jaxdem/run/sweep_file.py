"""Sweep files: the ``[scene]``, ``[grid]`` (with ``[grid.zip]``) and ``[sweep]``
tables of a TOML sweep, parsed and checked into a :class:`Sweep` of scenes.

A sweep file::

    [scene]            # Scene fields shared by every point (jaxdem.protocol.scene.Scene)
    preset = "fast"    # optional: start from a preset (jaxdem.protocol.presets),
                       # else from Scene(); the fields below and the grid override it
    n_grains = 300
    [grid]             # lists; the grid is their Cartesian product, first key slowest
    aspect_ratio = [2, 3, 5, 10]
    bond_number = [0, 1e3, 1e4]
    [grid.zip]         # optional: lists of one length that vary together: one axis,
                       # the slowest of the product
    n_grains = ...
    [sweep]            # optional run options (SweepOptions)
    max_batch = 0
    frames = 0         # snapshots per point (jaxdem.io.frames)

Running a sweep is :mod:`jaxdem.run.sweep`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import sys
from dataclasses import dataclass

from ..protocol.presets import overridden
from ..protocol.scene import ConfigError, Scene, coerce_fields

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


TABLES = ("scene", "grid", "sweep")
PARTS_FORMAT = "jaxdem-sweep-parts-1"
SHARED_ONLY = ("integrator", "dtype", "insertion", "chunk_steps", "checkpoint_seconds")


@dataclass(frozen=True)
class SweepOptions:
    """The ``[sweep]`` table.

    max_batch: most grid points per device in one batch (a batch holds
        ``max_batch x n_devices``); 0 chooses it from the measured per-point
        memory footprint and the memory available per device.
    batching: "auto", "grid" (one static model, one compiled program for the
        whole grid) or "shape" (points of equal shapes batched together with
        their own model); see :func:`jaxdem.run.sharding.resolve_batching`.
    workers: batches integrated at once, one per device, each on its own
        (1: one batch at a time, sharded over every device); 0 picks one per
        CPU device on the CPU backend, 1 elsewhere
        (:func:`jaxdem.run.sharding.resolve_workers`). With several workers a
        batch holds one point unless ``max_batch`` says otherwise.
    chunk_steps: steps per compiled chunk; 0 takes the scenes' ``chunk_steps``.
    checkpoint_seconds: wall time between checkpoints [s]; < 0 takes the scenes'.
    memory_fraction: share of the available memory a batch may use.
    max_steps: stop a batch after this many steps (0: run until every point has
        relaxed or used its relaxation time); unfinished points say ``relaxed = false``.
    frames: snapshots kept per point, evenly spaced in simulated time, the last
        its final state (:mod:`jaxdem.io.frames`); 0 keeps none.
    """

    max_batch: int = 0
    chunk_steps: int = 0
    checkpoint_seconds: float = -1.0
    memory_fraction: float = 0.5
    max_steps: int = 0
    batching: str = "auto"
    workers: int = 0
    frames: int = 0

    def __post_init__(self):
        from .sharding import BATCHING

        if self.batching not in BATCHING:
            raise ConfigError(f"batching: one of {', '.join(BATCHING)}, got {self.batching!r}")
        for name in ("max_batch", "chunk_steps", "max_steps", "workers", "frames"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.memory_fraction <= 1.0:
            raise ConfigError(f"memory_fraction: must be in (0, 1], got {self.memory_fraction}")


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep: the grid points as validated scenes, in grid order."""

    scenes: tuple  # (P,) Scene
    grid: dict  # name -> tuple of values of every grid key, in file order (zip included)
    shared: dict  # [scene] fields
    options: SweepOptions
    text: str  # the TOML text (the result's ``config``)
    where: str = "sweep"

    @property
    def n_points(self) -> int:
        return len(self.scenes)

    @property
    def chunk_steps(self) -> int:
        return self.options.chunk_steps or self.scenes[0].chunk_steps

    @property
    def checkpoint_seconds(self) -> float:
        s = self.options.checkpoint_seconds
        return s if s >= 0 else self.scenes[0].checkpoint_seconds

    def replace_options(self, **changes) -> "Sweep":
        return dataclasses.replace(self, options=dataclasses.replace(self.options, **changes))

    def label(self, i: int) -> str:
        return ", ".join(f"{k}={getattr(self.scenes[i], k)!r}" for k in self.grid)


# ---- reading ---------------------------------------------------------------------------


def load_sweep(path: str) -> Sweep:
    """Read and validate a sweep file (no jax work); bad input raises ConfigError."""
    try:
        with open(path, "rb") as fh:
            text = fh.read().decode()
    except OSError as exc:
        raise ConfigError(f"sweep: cannot read {path}: {exc.strerror}") from None
    return parse_sweep(text, where=str(path))


def parse_sweep(text: str, where: str = "sweep") -> Sweep:
    """A :class:`Sweep` from TOML text. Refuses unknown keys, an empty grid, lists
    that are empty or repeat a value, and invalid values, naming the field."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None
    for key, value in data.items():
        if key not in TABLES:
            raise ConfigError(f"{where}: unknown key '{key}' (tables are [scene], [grid], [sweep])")
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: '{key}' must be a table [{key}]")
    table = dict(data.get("scene", {}))
    preset = _preset(table.pop("preset", None), where)
    shared = coerce_fields(Scene, table, f"{where} [scene]")
    options = SweepOptions(**coerce_fields(SweepOptions, data.get("sweep", {}), f"{where} [sweep]"))
    axes = _parse_grid(data.get("grid", {}), shared, where)
    grid = {k: v for axis in axes for k, v in axis.items()}
    scenes = []
    for point in grid_points(axes):
        fields = {**shared, **point}
        try:
            scenes.append(Scene(**overridden(preset(fields.get("bond_number", 0.0)), fields)))
        except ConfigError as exc:
            desc = ", ".join(f"{k}={v!r}" for k, v in point.items())
            raise ConfigError(f"{where}: grid point ({desc}): {exc}") from None
    sweep = Sweep(tuple(scenes), grid, shared, options, text, where)
    _check_points(sweep)
    return sweep


def _preset(name, where: str):
    """``bond_number -> fields`` of ``[scene] preset`` (``jaxdem.protocol.presets``: the
    fast preset's contact depends on the cohesion); none without one (the points then
    start from ``Scene()``, the paper's parameters in float32)."""
    if name is None:
        return lambda bond_number: {}
    from ..protocol.presets import PRESETS, preset_fields

    if name not in PRESETS:
        raise ConfigError(f"{where} [scene]: preset: expected one of {tuple(PRESETS)}, got {name!r}")
    return lambda bond_number: preset_fields(name, bond_number)


def _parse_grid(table: dict, shared: dict, where: str) -> list:
    """Grid axes: a plain list is one axis; ``[grid.zip]`` lists of equal length
    vary together as one axis (e.g. ``n_grains`` following ``aspect_ratio``)."""
    if not table:
        raise ConfigError(f"{where} [grid]: empty grid (give lists, e.g. aspect_ratio = [2, 3])")
    axes, seen = [], set()
    for key, values in table.items():
        if key == "zip":
            if not isinstance(values, dict) or not values:
                raise ConfigError(f"{where}: grid.zip: expected a table of lists")
            group = {k: _grid_list(f"grid.zip.{k}", k, v, shared, where, unique=False)
                     for k, v in values.items()}
            lengths = {k: len(v) for k, v in group.items()}
            if len(set(lengths.values())) > 1:
                raise ConfigError(f"{where}: grid.zip: lists differ in length {lengths}")
            if len(set(zip(*group.values()))) != next(iter(lengths.values())):
                raise ConfigError(f"{where}: grid.zip: a combination is listed twice")
        else:
            group = {key: _grid_list(f"grid.{key}", key, values, shared, where, unique=True)}
        for k in group:
            if k in seen:
                raise ConfigError(f"{where}: grid.{k}: listed twice in [grid]")
            seen.add(k)
        axes.append(group)
    return sorted(axes, key=lambda axis: not _is_zip(axis, table))


def _is_zip(axis: dict, table: dict) -> bool:
    return isinstance(table.get("zip"), dict) and next(iter(axis)) in table["zip"]


def _grid_list(name: str, key: str, values, shared: dict, where: str, unique: bool) -> tuple:
    if not isinstance(values, list):
        raise ConfigError(f"{where}: {name}: expected a list of values, got {values!r}")
    if not values:
        raise ConfigError(f"{where}: {name}: empty list")
    if key in shared:
        raise ConfigError(f"{where}: {name}: also set in [scene]")
    coerced = [coerce_fields(Scene, {key: v}, f"{where} [grid]")[key] for v in values]
    if unique and len(set(coerced)) != len(coerced):
        raise ConfigError(f"{where}: {name}: a value is listed twice")
    if key in SHARED_ONLY and len(set(coerced)) > 1:
        raise ConfigError(f"{where}: {name}: one value per sweep (set it in [scene])")
    return tuple(coerced)


def grid_points(axes: list) -> list:
    """The grid's points as ``{field: value}`` dicts: the Cartesian product of the
    axes (the ``zip`` axis first, then the lists in file order), the first slowest."""
    points = []
    for combo in itertools.product(*[range(len(next(iter(a.values())))) for a in axes]):
        point = {}
        for axis, i in zip(axes, combo):
            point.update({k: v[i] for k, v in axis.items()})
        points.append(point)
    return points


def _check_points(sweep: Sweep):
    """Checks the engine would make at compile time, made now (float32 precision)."""
    from ..protocol.model import box_geometry, check_precision, check_quench

    for i, scene in enumerate(sweep.scenes):
        try:
            check_precision(scene, box_geometry(scene)[1])
            check_quench(scene)
        except ConfigError as exc:
            raise ConfigError(f"{sweep.where}: grid point ({sweep.label(i)}): {exc}") from None


def sweep_hash(sweep: Sweep) -> str:
    return hashlib.sha256(sweep.text.encode()).hexdigest()
