"""Sweeps: a grid of scenes run as vmapped, sharded batches of one compiled program.

A sweep file (TOML: ``[scene]``, ``[grid]``, ``[grid.zip]``, ``[sweep]``) is read by
:mod:`jaxdem.run.sweep_file` (re-exported here).

Data flow: ``load_sweep -> [batch: prepare -> shard -> Runner.run_deposition ->
measure -> parts file]* -> io.write_result``. What a batch holds is the
``batching`` option (:mod:`jaxdem.run.sharding`): "grid" gives every batch the
grid's static model (capacities sized for the largest point), so the whole grid
compiles one chunk program; "shape" batches points of equal shapes with their
own model; "auto" is "shape" on CPU and "grid" on accelerators. A batch is padded
with copies of its last point (to its size and to a multiple of the device
count). Box width, grain shape, masses, force constants, cohesion, time step and
feed are per-point data; a point that has finished waits, frozen, for the others.

Files next to ``OUT``: ``OUT.parts.npz`` (the finished batches' results and
the batch layout, rewritten atomically after each batch) and ``OUT.ckpt`` (the
batch in progress, :mod:`jaxdem.run.checkpoint`, every ``checkpoint_seconds`` and
on Ctrl-C / SIGTERM; ``OUT.ckpt.bK`` for each batch in progress when several
``workers`` integrate batches at once, one per device thread; the batches
are run by :mod:`jaxdem.run.sweep_batch`). ``resume=True``
continues from them bit for bit; they are removed once ``OUT`` is written. The result is the SPEC 5 layout with one row
per grid point in grid order; its ``config`` attribute is the sweep's TOML text.

Reproducibility: a point's trajectory does not depend on the other points of
its batch nor on its row, bit for bit (each scene keeps its own neighbour-list
schedule). It does depend, at the roundoff level, on the batch size per device
(XLA compiles a batch of one and a batch of two differently), and a deposition
amplifies roundoff; so the same sweep with another ``max_batch`` or device
count agrees statistically, not bit for bit. A resumed sweep keeps the batch
layout of its checkpoint.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Callable, Optional

from ..protocol.model import PARK
from ..protocol.scene import ConfigError
from .sweep_file import (PARTS_FORMAT, SHARED_ONLY, TABLES,  # noqa: F401 (re-exported)
                         Sweep, SweepOptions, grid_points, load_sweep, parse_sweep, sweep_hash)
from .sharding import Layout, batch_simulation, grid_model  # noqa: F401 (re-exported)
from .sweep_batch import (SweepError, _BatchRun, _Boundary, _Stop,  # noqa: F401 (re-exported)
                          _write_parts)

# ---- running -----------------------------------------------------------------------------


@dataclass
class SweepResult:
    path: str
    data: dict  # result arrays, rows in grid order (state/..., measure/..., relaxed, steps, dt)
    wall_seconds: float  # integrating, all batches
    layout: Layout
    n_devices: int
    slot_steps: int  # B x N_slots x steps summed over batches (work done, padding included)
    state: object = None  # the last batch's final state (device arrays, sharded)
    workers: int = 1  # batches integrated at once


def parts_path(out: str) -> str:
    return str(out) + ".parts.npz"


def read_parts(path: str, sweep: Sweep):
    """(meta, arrays) of a parts file made for ``sweep``, or ConfigError."""
    from .checkpoint import read_archive

    meta, arrays = read_archive(path, PARTS_FORMAT, "sweep checkpoint", arrays=True)
    if meta.get("sweep_hash") != sweep_hash(sweep):
        raise ConfigError(f"resume: {path} was written for another sweep file")
    return meta, arrays


def run_sweep(sweep: Sweep, out_path: str, resume: bool = False, progress: bool = True, *,
              max_batch: int = 0, batching: str = "", workers: int = -1,
              on_chunk: Optional[Callable] = None, stream=sys.stderr) -> SweepResult:
    """Run every point of ``sweep`` and write ``out_path`` (SPEC 5 layout, batch axis).

    Args:
        sweep: from :func:`load_sweep`.
        out_path: result file (HDF5); ``out_path.parts.npz`` and ``out_path.ckpt``
            (``out_path.ckpt.bK`` per batch with several workers) hold the
            progress meanwhile.
        resume: continue from those files (same sweep text), bit for bit.
        progress: a one-line progress display over the whole grid on ``stream``.
        max_batch: overrides ``[sweep] max_batch`` (0: keep it).
        batching: overrides ``[sweep] batching`` ("": keep it).
        workers: overrides ``[sweep] workers`` (-1: keep it).
        on_chunk: ``callable(runner, batch_index)`` after every chunk (tests, tools).
    Raises:
        ConfigError (bad resume), SweepError (a point blew up), KeyboardInterrupt
        (after saving a checkpoint at the last chunk boundary).
    """
    import jax

    from . import checkpoint
    from . import sharding as sh

    ppath, cpath = parts_path(out_path), checkpoint.checkpoint_path(out_path)
    model = sh.grid_model(sweep.scenes)
    if resume:
        meta, arrays = read_parts(ppath, sweep)
        # a batch of a worker sweep runs on one device, any one: resume with the
        # devices there are; a sharded batch needs the same device count
        n_workers = int(meta["workers"])
        sharding = sh.batch_sharding() if n_workers == 1 else None
        devices = sh.n_devices(sharding)
        layout = sh.Layout(tuple(tuple(b) for b in meta["batches"]), tuple(meta["sizes"]),
                           meta["batching"], meta.get("per_point_bytes", 0.0),
                           meta.get("available_bytes", 0))
        if any(size % devices for size in layout.sizes):
            raise ConfigError(f"resume: batches of {list(layout.sizes)} do not split over "
                              f"{devices} devices; resume on the same device count")
        model = model.with_capacity(*meta["capacity"])
    else:
        n_workers = sh.resolve_workers(workers if workers >= 0 else sweep.options.workers,
                                       sweep.n_points)
        sharding = sh.batch_sharding() if n_workers == 1 else None
        layout = sh.choose_layout(sweep.scenes, model, sweep.chunk_steps, sharding,
                                  max_batch or sweep.options.max_batch or int(n_workers > 1),
                                  sweep.options.memory_fraction,
                                  batching or sweep.options.batching)
        meta = {"format": PARTS_FORMAT, "sweep_hash": sweep_hash(sweep),
                "batching": layout.batching, "sizes": list(layout.sizes),
                "batches": [list(b) for b in layout.batches], "workers": n_workers,
                "per_point_bytes": layout.per_point_bytes,
                "available_bytes": layout.available_bytes, "done": [], "wall_seconds": 0.0,
                "slot_steps": 0, "capacity": [model.capacity, model.cell_capacity,
                                          model.pair_capacity]}
        arrays = {}
        if sh.is_writer():
            _write_parts(ppath, meta, arrays)

    run = _BatchRun(sweep, layout, model, meta, arrays, ppath, resume, on_chunk,
                    _Progress(sweep, layout, stream) if progress and sh.is_writer() else None)
    todo = [k for k in range(len(layout.batches)) if k not in meta["done"]]
    try:
        if n_workers == 1:
            for k in todo:
                run.batch(k, cpath, sharding, None)
        else:  # one checkpoint per batch: several are in progress at once
            run.concurrently(todo, cpath, jax.local_devices()[:n_workers])
    finally:
        if run.bar is not None:
            run.bar.close()

    data = _assemble(arrays, layout)
    if sh.is_writer():
        _write_kept(out_path, ppath, sweep, data, meta["wall_seconds"])
        for k in range(len(layout.batches)):
            checkpoint.maybe_remove(f"{cpath}.b{k}")
        checkpoint.maybe_remove(cpath)
        checkpoint.maybe_remove(ppath)
    return SweepResult(str(out_path), data, meta["wall_seconds"], layout,
                       n_workers if n_workers > 1 else sh.n_devices(sharding),
                       meta["slot_steps"], run.last_state, n_workers)


def _assemble(arrays: dict, layout: Layout) -> dict:
    """One row per grid point, in grid order, from the batches' rows."""
    import numpy as np

    names = sorted({k.split("/", 1)[1] for k in arrays} - {""})
    order = np.argsort(np.concatenate([np.asarray(b, int) for b in layout.batches]))
    data = {}
    if any(name.startswith("frames/") for name in names):
        from ..io.frames import concatenate

        parts = [{n[len("frames/"):]: arrays[f"b{k}/{n}"] for n in names
                  if n.startswith("frames/")} for k in range(len(layout.batches))]
        data.update({"frames/" + n: v for n, v in concatenate(parts, order).items()})
        names = [n for n in names if not n.startswith("frames/")]
    for name in names:
        parts = [arrays[f"b{k}/{name}"] for k in range(len(layout.batches))]
        if name.endswith(("_depth", "_bins")):
            data[name] = parts[0]
        else:
            data[name] = _padded_concatenate(parts, PARK if name == "state/position" else 0)[order]
    return data


def _padded_concatenate(parts: list, fill):
    """Concatenate along axis 0; trailing axes that differ between batches (the
    grain slots of "shape" batches) are padded with empty slots: ``fill``
    (positions parked, other fields 0, ``active`` False)."""
    import numpy as np

    shape = np.max([p.shape[1:] for p in parts], axis=0) if parts[0].ndim > 1 else ()
    out = []
    for p in parts:
        if p.shape[1:] != tuple(shape):
            q = np.full((p.shape[0],) + tuple(shape), fill, p.dtype)
            q[tuple(slice(0, n) for n in p.shape)] = p
            p = q
        out.append(p)
    return np.concatenate(out)


def _write(path: str, sweep: Sweep, data: dict, wall_seconds: float):
    from ..io.results import write_result

    measurements = {k.split("/", 1)[1]: v for k, v in data.items() if k.startswith("measure/")}
    frames = {k.split("/", 1)[1]: v for k, v in data.items() if k.startswith("frames/")}
    write_result(
        path, config=sweep.text, aspect=[s.aspect_ratio for s in sweep.scenes],
        bond=[s.bond_number for s in sweep.scenes], position=data["state/position"],
        angle=data["state/angle"], active=data["state/active"], relaxed=data["relaxed"],
        steps=data["steps"], dt=data["dt"], wall_seconds=wall_seconds,
        width=[s.width for s in sweep.scenes], measurements=measurements,
        frames=frames or None)


def _write_kept(path: str, ppath: str, sweep: Sweep, data: dict, wall_seconds: float):
    """:func:`_write`; when it fails, :class:`~jaxdem.io.outputs.OutputError` saying
    that every batch is kept in the parts file ``ppath``."""
    from ..io.outputs import OutputError, failed_write

    try:
        _write(path, sweep, data, wall_seconds)
    except Exception as exc:  # disk full, permissions changed: the parts file has it all
        raise OutputError(failed_write(
            path, exc, f"every batch is kept in {ppath}: rerun the same "
            "command with --resume to write the result without stepping")) from exc


class _Progress:
    """One line over the whole grid: grains fed, points finished, speed, elapsed time."""

    def __init__(self, sweep: Sweep, layout: Layout, stream):
        self.stream, self.layout = stream, layout
        self.total = sum(s.n_grains for s in sweep.scenes)
        self.n_points = sweep.n_points
        self.grains = [s.n_grains for s in sweep.scenes]
        self.t0 = time.perf_counter()
        self.live = {}  # batch -> (grains fed, points done, steps) at its last chunk
        self.advanced = 0  # steps integrated by every batch since the first report

    def __call__(self, runner, k: int, meta: dict):
        import numpy as np

        n = len(self.layout.batches[k])
        s = runner.state
        steps = int(np.max(np.asarray(s.step)))
        previous = self.live.get(k)
        self.advanced += steps - previous[2] if previous else 0
        self.live[k] = (int(np.asarray(s.feed.inserted)[:n].sum()),
                        int(np.asarray(s.feed.done)[:n].sum()), steps)
        finished = [j for j in meta["done"] if j != k]
        running = [j for j in self.live if j not in finished]
        fed = sum(self.grains[i] for j in finished for i in self.layout.batches[j])
        fed += sum(self.live[j][0] for j in running)
        done = sum(len(self.layout.batches[j]) for j in finished)
        done += sum(self.live[j][1] for j in running)
        rate = self.advanced / max(time.perf_counter() - self.t0, 1e-9)
        frac = fed / max(self.total, 1)
        bar = "#" * int(20 * frac) + "-" * (20 - int(20 * frac))
        batches = ",".join(str(j + 1) for j in sorted(running))
        self.stream.write(
            f"\r[{bar}] batch {batches}/{len(self.layout.batches)}  grains {fed}/{self.total}  "
            f"points done {done}/{self.n_points}  step {steps}  {rate:,.0f} steps/s  "
            f"{time.perf_counter() - self.t0:,.0f} s   ")
        self.stream.flush()

    def close(self):
        self.stream.write("\n")
        self.stream.flush()
