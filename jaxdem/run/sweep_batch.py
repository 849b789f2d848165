"""The batches of a sweep: each run to its end, its rows (and frames) recorded.

:class:`_BatchRun` integrates the batches of :func:`jaxdem.run.sweep.run_sweep`
one at a time (sharded over the devices) or one per worker thread, each with
its own checkpoint (``OUT.ckpt`` or ``OUT.ckpt.bK``), and appends every
finished batch to the parts file ``OUT.parts.npz``: its rows as ``bK/<name>``
arrays (padding dropped), with ``bK/frames/<name>`` in the packed layout of
:mod:`jaxdem.io.frames` when the sweep keeps frames (``[sweep] frames = K``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

from .sharding import Layout
from .sweep_file import Sweep


def _batch_config(sweep: Sweep, layout: Layout, k: int) -> str:
    return (sweep.text + f"\n# jaxdem sweep batch {k + 1}/{len(layout.batches)}, "
            f"size {layout.sizes[k]}, {layout.batching} model, "
            f"points {list(layout.batches[k])}\n")


def _write_parts(path: str, meta: dict, arrays: dict):
    import numpy as np

    from ..io.results import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)


def _host_results(runner, n_real: int, measurements: dict) -> dict:
    """This batch's rows (padding dropped) as numpy arrays keyed like the result file."""
    import numpy as np

    from . import sharding as sh

    s = sh.to_host(runner.state)
    out = {"state/position": s.grains.position, "state/angle": s.grains.angle,
           "state/active": s.grains.active, "relaxed": s.feed.relaxed, "steps": s.step,
           "dt": np.asarray(sh.to_host(runner.params.dt), float)}
    for key, value in sh.to_host(measurements).items():
        out["measure/" + key] = value
    return {k: (v if k.endswith(("_depth", "_bins")) else v[:n_real]) for k, v in out.items()}


class SweepError(RuntimeError):
    """A grid point blew up (names the point)."""


class _Stop(Exception):
    """Raised inside a worker after its checkpoint when the sweep is being stopped."""


class _BatchRun:
    """Runs batches of a sweep (one at a time, or one per worker thread) and
    records their results; shared state is touched under ``lock``."""

    def __init__(self, sweep, layout, model, meta, arrays, ppath, resume, on_chunk, bar):
        """``model``: the grid's static model at the capacity the run has reached."""
        import threading

        self.sweep, self.layout, self.model = sweep, layout, model
        self.meta, self.arrays = meta, arrays
        self.ppath, self.resume, self.on_chunk, self.bar = ppath, resume, on_chunk, bar
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.last_state = None

    def batch(self, k: int, cpath: str, sharding, device):
        """Run batch ``k`` to the end and record it. ``device``: place it there
        (a worker) instead of sharding it over the mesh."""
        import jax
        import numpy as np

        from . import checkpoint
        from . import sharding as sh
        from ..engine.errors import SimulationError
        from ..analysis.measure import measure
        from .runner import Runner

        sweep, layout, meta = self.sweep, self.layout, self.meta
        points = layout.batches[k]
        config = _batch_config(sweep, layout, k)
        record = {}
        scenes = [sweep.scenes[i] for i in sh.pad_indices(points, layout.sizes[k])]
        widths = [s.width for s in scenes]
        runner = None
        place = (lambda t: sh.put_batch(t, sharding)) if device is None else (
            lambda t: jax.device_put(t, device))

        def save(r):
            host = _Boundary(r.model, sh.to_host(r.params), sh.to_host(r.state), r.wall_seconds,
                             r.reallocations)
            if sh.is_writer():
                checkpoint.save(cpath, host, config, frames=runner.frames)

        def after_chunk(r):
            record["boundary"] = (r.model, r.params, r.state, r.wall_seconds, r.reallocations)
            with self.lock:
                if self.bar is not None:
                    self.bar(r, k, meta)
                if self.on_chunk is not None:
                    self.on_chunk(r, k)
            if self.stop.is_set():
                save(r)
                raise _Stop

        options = dict(chunk_steps=sweep.chunk_steps, progress=after_chunk, checkpoint=save,
                       checkpoint_seconds=sweep.checkpoint_seconds)
        if self.resume and os.path.exists(cpath) and checkpoint.read_header(cpath).config == config:
            runner = checkpoint.restore(checkpoint.load(cpath, config), width=widths, **options)
            runner.params, runner.state = place(runner.params), place(runner.state)
        else:
            with self.lock:
                start = layout.model(sweep.scenes, k, self.model)
            sim = sh.batch_simulation(scenes, start)
            runner = Runner(sim.model, place(sim.params), place(sim.state), **options)
            if sweep.options.frames:
                from ..io.frames import Recorder

                runner.frames = Recorder.for_run(runner, sweep.options.frames, widths,
                                                 sweep.options.max_steps or None)
        try:
            runner.run_deposition(max_steps=sweep.options.max_steps or None)
        except KeyboardInterrupt:
            if "boundary" in record:
                save(_Boundary(*record["boundary"]))
            raise
        except SimulationError as exc:
            b = int(np.argmax(np.asarray(sh.to_host(runner.state.error)) != 0))
            point = int(sh.pad_indices(points, layout.sizes[k])[b])
            what = str(exc).removeprefix(f"scene {b}, ")
            raise SweepError(f"grid point {point} ({sweep.label(point)}): {what}") from None
        if jax.process_count() > 1:  # measure host copies: cheap next to the deposition
            found = measure(runner.model, *sh.to_host((runner.params, runner.state)))
        else:
            found = measure(runner.model, runner.params, runner.state)
        part = _host_results(runner, len(points), found)
        if runner.frames is not None:
            part.update({"frames/" + name: v for name, v in
                         runner.frames.packed(rows=range(len(points))).items()})
        with self.lock:
            self.arrays.update({f"b{k}/{name}": v for name, v in part.items()})
            meta["done"].append(k)
            meta["wall_seconds"] += runner.wall_seconds
            meta["slot_steps"] += int(layout.sizes[k] * runner.model.n_slots
                                      * int(np.max(part["steps"])))
            if layout.batching == "grid":  # later batches start at the capacity grown to
                meta["capacity"] = [runner.model.capacity, runner.model.cell_capacity,
                                    runner.model.pair_capacity]
                self.model = self.model.with_capacity(*meta["capacity"])
            if sh.is_writer():
                _write_parts(self.ppath, meta, self.arrays)
                checkpoint.maybe_remove(cpath)
            self.last_state = runner.state

    def concurrently(self, todo: list, cpath: str, devices: list):
        """Batches ``todo`` as a queue served by one thread per device (CPU
        workers: each integrates its batch on its own core), costliest first."""
        import concurrent.futures as cf
        import queue

        order = sorted(todo, key=lambda k: -self._cost(k))
        jobs = queue.Queue()
        for k in order:
            jobs.put(k)

        def worker(device):
            while not self.stop.is_set():
                try:
                    k = jobs.get_nowait()
                except queue.Empty:
                    return
                self.batch(k, f"{cpath}.b{k}", None, device)

        if len(devices) == 1:  # resumed where there is one device
            for k in order:
                self.batch(k, f"{cpath}.b{k}", None, None)
            return
        pool = cf.ThreadPoolExecutor(max_workers=len(devices))
        futures = [pool.submit(worker, d) for d in devices]
        try:
            errors = []
            pending = set(futures)
            while pending:
                # wake twice a second: a SIGINT delivered to another thread is handled
                # (raised here) only when this thread runs Python again
                done, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    exc = f.exception()
                    if exc is not None and not isinstance(exc, _Stop):
                        errors.append(exc)
                        self.stop.set()
            if errors:
                raise errors[0]
        except KeyboardInterrupt:
            self.stop.set()  # every worker checkpoints at its next chunk boundary
            cf.wait(futures)
            raise
        finally:
            pool.shutdown(wait=True)

    def _cost(self, k: int) -> float:
        """Relative cost of batch ``k``: work per step (batch x slots x K) times
        the grains fed (a deposition's length grows with them)."""
        from . import sharding as sh

        shapes = [sh.own_shapes(self.sweep.scenes[i]) for i in self.layout.batches[k]]
        return self.layout.sizes[k] * max(n * capacity for n, capacity, _ in shapes) * max(
            self.sweep.scenes[i].n_grains for i in self.layout.batches[k])


@dataclass
class _Boundary:
    """What checkpoint.save reads from a runner."""

    model: object
    params: object
    state: object
    wall_seconds: float
    reallocations: int


