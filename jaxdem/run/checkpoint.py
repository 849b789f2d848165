"""Checkpoints of a running batch: save, check against a configuration, resume.

A checkpoint is an ``.npz`` file (written atomically: temporary file, fsync,
rename) holding every leaf of the batched ``params`` and ``state`` pytrees as a
numpy array (named by field path, e.g. ``state.grains.position``), and a JSON
``meta`` entry with the static :class:`~jaxdem.engine.state.Model` fields (capacities
grown during the run included), the configuration text, its SHA-256 hash, the
wall time integrated so far and the jaxdem version. A run that keeps frames
(:mod:`jaxdem.io.frames`) also stores them, cut at the checkpoint's step, as
``frames.<name>`` arrays in the packed layout, and their schedule as ``meta["frames"]``.

Bit-for-bit resumption: the runner checkpoints only at chunk boundaries and
``run_deposition`` advances in whole chunks of ``chunk_steps`` from wherever the
state stands, so a resumed run re-enters the same chunk sequence with the same
model; the PRNG key is in the state and insertion folds in the step number, so
nothing else carries randomness. The configuration hash covers every scene
field except the host-only :data:`HOST_ONLY` (checkpoint timing), so changing
how often a resumed run checkpoints is allowed, anything else is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import typing
import warnings
import zipfile
from typing import Optional

import numpy as np

from ..io.results import atomic_path
from ..protocol.scene import ConfigError, Scene, dump_toml

FORMAT = "jaxdem-checkpoint-1"
HOST_ONLY = ("checkpoint_seconds",)  # scene fields that cannot change the trajectory
# scene fields added since checkpoints were first written whose default is what the
# versions before them did: a checkpoint written without one resumes the scene that
# leaves it at its default
ADDED_FIELDS = ("feed_number",)
SUFFIX = ".ckpt"


def checkpoint_path(out: str) -> str:
    """The checkpoint kept next to the result file ``out``: ``out + '.ckpt'``."""
    return str(out) + SUFFIX


def config_text(config, without: tuple = ()) -> str:
    """Canonical configuration text: a Scene without :data:`HOST_ONLY` fields (nor the
    fields named in ``without``), or the text."""
    if isinstance(config, Scene):
        data = dataclasses.asdict(config)
        for name in HOST_ONLY + tuple(without):
            data.pop(name, None)
        return dump_toml(data)
    return str(config)


def config_hash(config, without: tuple = ()) -> str:
    """SHA-256 (hex) of :func:`config_text`."""
    return hashlib.sha256(config_text(config, without).encode()).hexdigest()


def _same_as_before(header_hash: str, config) -> bool:
    """``config`` is the scene of a checkpoint written before :data:`ADDED_FIELDS`
    existed: those it leaves at their defaults left out, the hashes agree."""
    if not isinstance(config, Scene):
        return False
    defaults = {f.name: f.default for f in dataclasses.fields(Scene)}
    unset = tuple(name for name in ADDED_FIELDS if getattr(config, name) == defaults[name])
    return bool(unset) and header_hash == config_hash(config, unset)


@dataclasses.dataclass(frozen=True)
class Header:
    """What a checkpoint says about itself (read without loading the arrays)."""

    path: str
    config: str  # canonical configuration text
    config_hash: str
    model: object  # jaxdem.engine.state.Model
    steps: tuple  # (B,) steps integrated
    wall_seconds: float  # [s] integrated so far
    reallocations: int
    jaxdem_version: str
    frames: Optional[dict] = None  # {"count": K, "every": [...]} when frames are kept


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    header: Header
    params: object  # jaxdem.engine.state.Params, leading axis B
    state: object  # jaxdem.engine.state.SimState, leading axis B
    frames: Optional[dict] = None  # packed frames (jaxdem.io.frames), or None

    @property
    def model(self):
        return self.header.model


# ---- pytree <-> named arrays ---------------------------------------------------------


def _flatten(obj, prefix: str, arrays: dict):
    for f in dataclasses.fields(obj):
        value, key = getattr(obj, f.name), prefix + f.name
        if dataclasses.is_dataclass(value):
            _flatten(value, key + ".", arrays)
        elif value is not None:
            arrays[key] = np.asarray(value)


def _stall_steps(a: dict):
    from ..protocol.model import STALL_TIME

    return np.maximum(20 * a["params.feed_interval"],
                      np.ceil(STALL_TIME / a["params.dt"]).astype(np.int32)).astype(np.int32)


def _occupied(a: dict):
    """(B,) counts and (B, N K) flat indices of the occupied list entries (the pair
    list of an older checkpoint: its model has no pair capacity, so ``P = N K``)."""
    neighbors = a["state.contacts.neighbors"]
    b, n, k = neighbors.shape
    used = neighbors.reshape(b, n * k) < n + a["params.wall_x"].shape[-1]
    # row-major order: the occupied entries first, each batch row padded with N K
    order = np.argsort(~used, axis=1, kind="stable").astype(np.int32)
    pairs = np.where(np.take_along_axis(used, order, axis=1), order, n * k).astype(np.int32)
    return np.sum(used, axis=1).astype(np.int32), pairs


# leaves added after checkpoints were first written, and the value that reproduces the
# older engine's behaviour (quench off; a stalled feed counted from the resume; the
# pair list of the occupied entries recomputed from the list)
UPGRADES = {
    "state.contacts.pairs": lambda a: _occupied(a)[1],
    "state.contacts.max_pairs": lambda a: _occupied(a)[0],
    "params.quench_damping": lambda a: np.ones_like(a["params.dt"]),
    "params.quench_threshold": lambda a: np.full_like(a["params.dt"], 1e-3),
    "params.stall_steps": _stall_steps,
    "params.quench_steps": lambda a: np.full_like(a["params.feed_interval"], -1),
    "params.local_damping": lambda a: np.zeros_like(a["params.dt"]),
    # the older allowance ran from the feed's end: no fall, and landed_step (upgraded to
    # the feed's end, or later) never ends it sooner
    "params.fall_steps": lambda a: np.zeros_like(a["params.relax_steps"]),
    "params.release_height": lambda a: np.asarray(a["params.insert_height"]),
    "params.release_speed": lambda a: np.zeros_like(a["params.dt"]),
    "state.feed.settled": lambda a: np.zeros_like(a["state.feed.relaxed"]),
    # the older quench_steps counted from the feed's end (the longest first fall included)
    "state.feed.landed_step": lambda a: np.asarray(a["state.feed.feed_end_step"]),
    "state.feed.has_landed": lambda a: np.asarray(a["state.grains.active"]),
    "state.feed.settle_step": lambda a: np.full_like(a["state.feed.feed_end_step"], -1),
    "state.feed.last_insert": lambda a: np.asarray(a["state.step"], np.int32),
}


def _build(cls, prefix: str, arrays: dict, used: set):
    import jax.numpy as jnp

    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        key, hint = prefix + f.name, hints[f.name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[f.name] = _build(hint, key + ".", arrays, used)
        elif key in arrays:
            kwargs[f.name] = jnp.asarray(arrays[key])
            used.add(key)
        elif f.default is None:
            kwargs[f.name] = None
        elif key in UPGRADES:
            kwargs[f.name] = jnp.asarray(UPGRADES[key](arrays))
        else:
            raise ConfigError(f"checkpoint: leaf '{key}' is missing (written by another version?)")
    return cls(**kwargs)


# ---- save / read / load --------------------------------------------------------------


def save(path: str, runner, config, frames=None) -> None:
    """Write the runner's whole batched state atomically to ``path``.

    Args:
        path: checkpoint file (``.npz`` content, any name).
        runner: a :class:`~jaxdem.run.runner.Runner` at a chunk boundary.
        config: the :class:`Scene` (or the sweep's TOML text) the run was made from.
        frames: the run's :class:`~jaxdem.io.frames.Recorder` (default: ``runner.frames``
            if it has one); its frames up to the state's step are saved.
    """
    arrays = {}
    _flatten(runner.params, "params.", arrays)
    _flatten(runner.state, "state.", arrays)
    frames = frames if frames is not None else getattr(runner, "frames", None)
    if frames is not None:
        packed = frames.packed(upto=np.asarray(runner.state.step))
        arrays.update({"frames." + k: v for k, v in packed.items()})
    from .. import __version__

    meta = {
        "format": FORMAT, "config": config_text(config), "config_hash": config_hash(config),
        "model": dataclasses.asdict(runner.model), "wall_seconds": float(runner.wall_seconds),
        "reallocations": int(getattr(runner, "reallocations", 0)), "jaxdem_version": __version__,
        "steps": np.asarray(runner.state.step).reshape(-1).tolist(),
        "frames": frames.meta() if frames is not None else None,
    }
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)


# static model fields added after checkpoints were first written, and the value of the
# engine that wrote them: its springs hold the elongation xi, not s = delta^(1/4) xi
MODEL_UPGRADES = {"tangential_spring": "elongation"}


def _model_from(fields: dict):
    from ..engine.state import Model

    fields = {**MODEL_UPGRADES, **fields}
    known = {f.name for f in dataclasses.fields(Model)}
    unknown = set(fields) - known
    if unknown:
        raise ConfigError(f"checkpoint: unknown model field '{sorted(unknown)[0]}'")
    return Model(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _not_an_archive(path: str, what: str) -> Optional[str]:
    """Why ``path`` cannot be an ``.npz`` archive, or None when it may be one."""
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head.startswith(HDF5_SIGNATURE):
        return f"it is an HDF5 file (a result file?), not a {what}"
    if zipfile.is_zipfile(path):
        return None
    if head.startswith(b"PK"):
        return "truncated or damaged (the archive's index is missing)"
    return "not an .npz archive"


def _newer(found, fmt: str) -> bool:
    """``found`` names a later version of the format ``fmt`` (``name-N``)."""
    stem, _, number = fmt.rpartition("-")
    if not isinstance(found, str) or not found.startswith(stem + "-"):
        return False
    try:
        return int(found[len(stem) + 1:]) > int(number)
    except ValueError:
        return False


def read_archive(path: str, fmt: str, what: str = "checkpoint", arrays: bool = False):
    """``(meta, arrays)`` of an ``.npz`` file written by :func:`save` (or a sweep's
    parts file): every failure is one :class:`ConfigError` line naming ``path``,
    starting ``resume:``. ``arrays``: also read (and so CRC-check) every array,
    else the second item is None.
    """
    def refuse(reason):
        return ConfigError(f"resume: cannot read {what} {path}: {reason}")

    if not os.path.exists(path):
        raise ConfigError(f"resume: no {what} at {path}")
    try:
        problem = _not_an_archive(path, what)
        if problem:
            raise refuse(problem)
        with np.load(path, allow_pickle=False) as npz:
            if "meta" not in npz.files:
                raise refuse(f"no meta entry (not a {fmt} file)")
            meta = json.loads(str(npz["meta"]))
            data = {k: npz[k] for k in npz.files if k != "meta"} if arrays else None
    except ConfigError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise refuse(f"truncated or damaged ({first})") from None
    found = meta.get("format") if isinstance(meta, dict) else None
    if _newer(found, fmt):
        raise ConfigError(f"resume: {path} is {found}, written by a newer jaxdem "
                          f"({meta.get('jaxdem_version', '?')}); this one reads {fmt}: "
                          "upgrade jaxdem")
    if found != fmt:
        raise ConfigError(f"resume: {path} is not a {fmt} file")
    return meta, data


def _read_meta(path: str) -> dict:
    return read_archive(path, FORMAT)[0]


def verify(path: str) -> None:
    """Read every array of the checkpoint at ``path`` (no jax): a truncated or
    damaged one raises one :class:`ConfigError` line before any work starts."""
    read_archive(path, FORMAT, arrays=True)


def read_header(path: str) -> Header:
    """Read a checkpoint's metadata only (no arrays, no jax work)."""
    meta = _read_meta(path)
    return Header(path=str(path), config=meta["config"], config_hash=meta["config_hash"],
                  model=_model_from(meta["model"]), steps=tuple(meta["steps"]),
                  wall_seconds=float(meta["wall_seconds"]),
                  reallocations=int(meta["reallocations"]),
                  jaxdem_version=meta["jaxdem_version"], frames=meta.get("frames"))


def _difference(stored: str, config) -> str:
    """Name the first field that differs, when both sides are scenes."""
    if isinstance(config, Scene):
        try:
            old = Scene.from_toml(stored)
        except ConfigError:
            return "it is not a single-scene checkpoint"
        for f in dataclasses.fields(Scene):
            if f.name in HOST_ONLY:
                continue
            a, b = getattr(old, f.name), getattr(config, f.name)
            if a != b:
                return f"{f.name} is {a!r} there, {b!r} here"
    return "the configuration hash differs"


def check_config(path: str, config) -> Header:
    """The checkpoint's header, or :class:`ConfigError` (one line) if it was made
    from another configuration than ``config`` (a Scene or TOML text)."""
    header = read_header(path)
    if header.config_hash != config_hash(config) and not _same_as_before(header.config_hash,
                                                                         config):
        raise ConfigError(f"resume: {path} was written for another configuration: "
                          f"{_difference(header.config, config)}")
    from .. import __version__

    if header.jaxdem_version != __version__:
        warnings.warn(f"resume: {path} was written by jaxdem {header.jaxdem_version}, this is "
                      f"{__version__}; the resumed run may not match bit for bit", RuntimeWarning,
                      stacklevel=2)
    return header


def load(path: str, config=None) -> Checkpoint:
    """Load a checkpoint (checked against ``config`` when given) as jax arrays."""
    header = check_config(path, config) if config is not None else read_header(path)
    arrays = read_archive(path, FORMAT, arrays=True)[1]
    if any(a.dtype == np.float64 for a in arrays.values()):
        import jax

        jax.config.update("jax_enable_x64", True)
    from ..engine.state import Params, SimState

    frames = {k[len("frames."):]: v for k, v in arrays.items() if k.startswith("frames.")}
    used: set = {"frames." + k for k in frames}
    params = _build(Params, "params.", arrays, used)
    state = _build(SimState, "state.", arrays, used)
    extra = sorted(set(arrays) - used)
    if extra:
        raise ConfigError(f"checkpoint: unexpected leaf '{extra[0]}' (written by another version?)")
    return Checkpoint(header, params, state, frames if header.frames else None)


def check_frames(path: str, header: Header, count: int) -> None:
    """:class:`ConfigError` (one line) unless the checkpoint keeps ``count`` frames
    (0: none), as the resumed run asks."""
    had = int(header.frames["count"]) if header.frames else 0
    if had != int(count):
        raise ConfigError(f"frames (--frames): resume: {path} was written with "
                          f"{had or 'no'} frames, this run asks for {count or 'none'}")


def restore(ckpt: Checkpoint, width=None, **runner_kwargs):
    """A :class:`~jaxdem.run.runner.Runner` continuing from ``ckpt`` (same chunk sequence);
    its frames, when the checkpoint keeps some, continue in ``runner.frames``
    (``width``: the scenes' grain width ``w`` [m], for the contact forces in N)."""
    from .runner import Runner

    runner = Runner(ckpt.model, ckpt.params, ckpt.state, wall_seconds=ckpt.header.wall_seconds,
                    reallocations=ckpt.header.reallocations, **runner_kwargs)
    if ckpt.header.frames:
        from ..io.frames import Recorder

        if width is None:
            raise ValueError("restore: a checkpoint with frames needs the grain width")
        runner.frames = Recorder.from_packed(int(ckpt.header.frames["count"]), ckpt.frames,
                                             np.asarray(ckpt.params.dt, float), width)
    return runner


def maybe_remove(path: Optional[str]):
    """Delete a checkpoint that is no longer needed (missing is fine)."""
    if path:
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)
