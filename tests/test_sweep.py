"""Sweeps (jaxdem.run.sweep): a vmapped grid equals its points run alone, sharding
changes nothing, a killed sweep resumes to the same result, bad files are refused.

The grid is sweeps/tiny.toml (4 points: d in {2, 3} x Bo_g in {0, 1e3}, 40
grains each, two points per device and batch), with its relaxation allowance cut
from 0.4 s to 0.02 s for the comparisons (they test the sweep's machinery, not
relaxation; one test runs the shipped file and checks that every point relaxes).
One straight-through run of the cut grid (module fixture) is the reference for
every comparison.

Bit-for-bit equality holds between programs with the same per-device batch:
XLA's CPU code for a batch of one and a batch of two differ in roundoff, which a
deposition amplifies about tenfold every 250 steps (with grains dropped at rest
2 w above the surface the first ulp appeared near step 1200 of this grid; with the
grid's "fall" insertion the grains meet sooner and faster, and the difference
passes the float32 tolerance near step 650). So a point alone with B = 1 is
compared step by step over a short horizon, and alone in its own batch (copies of itself, the
sweep's compiled program) over the whole run; the sharded run (one batch of
four, two per device) against the unsharded one (two batches of two).
Subprocesses share the persistent compilation cache of tests/conftest.py.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxdem.io import results as io
from jaxdem.analysis.measure import measure
from jaxdem.protocol.model import prepare_deposition
from jaxdem.run.runner import Runner
from jaxdem.protocol.scene import ConfigError
from jaxdem.run.sweep import (batch_simulation, grid_model, load_sweep, parse_sweep, parts_path,
                              run_sweep)
from jaxdem.run.sweep_command import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "sweeps", "tiny.toml")
CACHE = os.path.join(ROOT, ".pytest_cache", "jax")

# positions [w] of piles ~15 w tall, angles [rad], velocities / largest speed
ATOL = {"float32": 1e-5, "float64": 1e-12}
RTOL = {"float32": 1e-5, "float64": 1e-12}


def _snapshot(state):
    """Host copies of what is compared at every chunk boundary."""
    g = state.grains
    return {"position": np.asarray(g.position), "angle": np.asarray(g.angle),
            "velocity": np.asarray(g.velocity), "active": np.asarray(g.active),
            "step": np.asarray(state.step)}


def _subprocess_env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=CACHE,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5", PYTHONPATH=ROOT)
    env.update(extra)
    return env


def _cut(text):
    """tiny.toml's text with 0.02 s of relaxation allowed instead of 0.4 s."""
    assert "max_relax_time = 0.4\n" in text
    return text.replace("max_relax_time = 0.4\n", "max_relax_time = 0.02\n")


@pytest.fixture(scope="module")
def tiny():
    return parse_sweep(_cut(load_sweep(TINY).text))


@pytest.fixture(scope="module")
def straight(tiny, tmp_path_factory):
    """The tiny grid run straight through (two batches of two), traced per chunk."""
    out = str(tmp_path_factory.mktemp("sweep") / "tiny.h5")
    trace = []
    result = run_sweep(tiny, out, progress=False,
                       on_chunk=lambda r, k: trace.append((k, _snapshot(r.state))))
    return result, trace, io.read_result(out)


def _assert_close(a, b, dtype, what):
    np.testing.assert_allclose(a, b, rtol=RTOL[dtype], atol=ATOL[dtype], err_msg=what)


def _compare(row: dict, snap: dict, j: int, dtype, what: str):
    """Row ``j`` of a snapshot against one point's row of the sweep's snapshot."""
    assert int(row["step"]) == int(snap["step"][j]), what
    assert np.array_equal(row["active"], snap["active"][j]), what
    act = row["active"]
    speed = float(np.max(np.abs(row["velocity"][act]), initial=0.0)) + 1e-30
    _assert_close(row["position"][act], snap["position"][j][act], dtype, what + " position")
    _assert_close(row["angle"][act], snap["angle"][j][act], dtype, what + " angle")
    _assert_close(row["velocity"][act] / speed, snap["velocity"][j][act] / speed, dtype,
                  what + " velocity")


def _same_measurements(found: dict, data: dict, i: int, j: int, what: str):
    for key, value in found.items():
        value, stored = np.asarray(value), data["measure/" + key]
        if not key.endswith(("_depth", "_bins")):
            value, stored = value[j], stored[i]
        if value.dtype.kind in "biu":
            assert np.array_equal(stored, value), f"{what}: {key}"
        else:
            np.testing.assert_allclose(stored, value, rtol=1e-5, atol=1e-7, equal_nan=True,
                                       err_msg=f"{what}: {key}")


HORIZON = 500  # steps


def test_every_point_equals_the_point_run_alone(tiny, straight):
    """Alone in its batch (copies of itself, the program the sweep ran): equal at
    every chunk of the whole run and in every final measurement. Alone as
    ``jaxdem deposit`` runs it (B = 1, its own static model: a differently
    compiled program): step for step over the first HORIZON steps."""
    result, trace, data = straight
    dtype = tiny.scenes[0].dtype
    assert result.layout.batch_size == 2 and result.layout.batches == ((0, 1), (2, 3))
    assert data["aspect"].tolist() == [2.0, 2.0, 3.0, 3.0]
    assert data["bond"].tolist() == [0.0, 1e3, 0.0, 1e3]
    assert data["attrs"]["config"] == tiny.text
    assert np.all(np.isfinite(data["measure/order"]))
    assert np.all(np.isfinite(data["measure/coordination"]))
    assert result.layout.batching == "grid"
    model = grid_model(tiny.scenes)
    for i, scene in enumerate(tiny.scenes):
        k, j = divmod(i, result.layout.batch_size)
        sweep_trace = [snap for kk, snap in trace if kk == k]
        own = []
        sim = batch_simulation([scene, scene], model)
        runner = Runner(sim.model, sim.params, sim.state, chunk_steps=tiny.chunk_steps,
                        progress=lambda r: own.append(_snapshot(r.state)))
        runner.run_deposition()
        assert 10 <= len(own) <= len(sweep_trace)
        for c, snap in enumerate(own):
            row = {key: v[j] for key, v in sweep_trace[c].items()}
            for copy in range(2):
                _compare(row, snap, copy, dtype, f"point {i} chunk {c}")
        assert int(runner.steps[0]) == int(data["steps"][i])
        assert bool(runner.state.feed.relaxed[0]) == bool(data["relaxed"][i])
        found = measure(runner.model, runner.params, runner.state)
        _same_measurements(found, data, i, 0, f"point {i}")

    # point 0 (Bo_g = 0) alone exactly as `jaxdem deposit` runs it: its own model
    # traces no cohesion and has a smaller cell table than the grid's
    scene = tiny.scenes[0]
    own_sim = prepare_deposition(scene)
    assert not own_sim.model.cohesion and own_sim.model.cell_capacity < model.cell_capacity
    own = []
    runner = Runner.from_simulation(own_sim, chunk_steps=tiny.chunk_steps,
                                    progress=lambda r: own.append(_snapshot(r.state)))
    runner.advance(HORIZON)
    sweep_trace = [snap for kk, snap in trace if kk == 0]
    for c, snap in enumerate(own):
        row = {key: v[0] for key, v in sweep_trace[c].items()}
        _compare(row, snap, 0, dtype, f"alone, chunk {c}")
    assert int(own[-1]["active"][0].sum()) >= 5  # the horizon spans several grains' impacts


def test_every_point_of_the_shipped_tiny_grid_ends_relaxed(tmp_path):
    """sweeps/tiny.toml as shipped (quench x 3, 0.4 s allowed, float64): every point
    relaxed, and static when measured again from the result: kinetic energy below the
    threshold and the largest net force without the dashpots below 1e-2 m g (the
    step's test, computed again from the result on a fresh neighbour list)."""
    sweep = load_sweep(TINY)
    out = str(tmp_path / "shipped.h5")
    run_sweep(sweep, out, progress=False)
    data = io.read_result(out)
    bound = [float(np.asarray(prepare_deposition(s).params.relax_force)) for s in sweep.scenes]
    print(f"\n[measured] tiny.toml: relaxed {data['relaxed'].tolist()}, steps "
          f"{data['steps'].tolist()}, net force {np.round(data['measure/force_residual'], 3).tolist()}"
          f" m g (bounds {np.round(bound, 3).tolist()})")
    assert data["relaxed"].all()
    assert np.all(data["measure/force_residual"] <= np.array(bound))
    assert np.all(data["measure/kinetic_energy_ratio"] < [s.relax_threshold for s in sweep.scenes])


def test_sharded_sweep_matches_and_splits_the_batch(tiny, straight, tmp_path):
    """Two host devices: one batch of four (two per device) gives the unsharded
    sweep's results (two batches of two), and each device holds half the batch."""
    result, _, data = straight
    out = str(tmp_path / "sharded.h5")
    code = textwrap.dedent(f"""
        import json, jax
        from jaxdem.run.sweep import parse_sweep, run_sweep
        r = run_sweep(parse_sweep({tiny.text!r}), {out!r}, progress=False)
        leaf = r.state.grains.position
        print(json.dumps(dict(
            devices=len(jax.devices()), n_devices=r.n_devices, batch=r.layout.batch_size,
            batches=len(r.layout.batches),
            shards=[list(s.data.shape) for s in leaf.addressable_shards],
            shard_devices=sorted(s.device.id for s in leaf.addressable_shards),
            spec=str(leaf.sharding.spec))))
    """)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=900,
        env=_subprocess_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    n = data["state/position"].shape[1]
    assert info["devices"] == 2 and info["n_devices"] == 2
    assert info["batch"] == 4 and info["batches"] == 1
    assert info["shards"] == [[2, n, 2], [2, n, 2]]
    assert info["shard_devices"] == [0, 1]
    assert "batch" in info["spec"]
    sharded = io.read_result(out)
    dtype = tiny.scenes[0].dtype
    assert np.array_equal(sharded["steps"], data["steps"])
    assert np.array_equal(sharded["relaxed"], data["relaxed"])
    act = data["state/active"]
    assert np.array_equal(sharded["state/active"], act)
    _assert_close(sharded["state/position"][act], data["state/position"][act], dtype, "position")
    _assert_close(sharded["state/angle"][act], data["state/angle"][act], dtype, "angle")
    found = {k.split("/", 1)[1]: v for k, v in sharded.items() if k.startswith("measure/")}
    for i in range(4):
        _same_measurements({k: v if k.endswith(("_depth", "_bins")) else v[i:i + 1]
                            for k, v in found.items()}, data, i, 0, f"sharded point {i}")


COLLECTIVES = ("all-reduce", "all-gather", "all-to-all", "collective-permute", "reduce-scatter")


def test_sharded_chunk_runs_device_by_device(tiny):
    """On two host devices the chunk program of a sharded batch holds no collective:
    each device runs its own rows' program (sharding.over_batch). The same chunk left to
    the automatic partitioner reduces the batch predicates across devices (an
    all-reduce), which shows the check finds collectives where they are."""
    code = textwrap.dedent(f"""
        import json, jax
        from jaxdem.run import sharding as sh
        from jaxdem.run.runner import chunk_fn, steps_spec
        from jaxdem.run.sweep import parse_sweep
        scenes = parse_sweep({tiny.text!r}).scenes
        model = sh.grid_model(scenes)
        sim = sh.placed_batch(scenes, [0, 1], 2, model, sh.batch_sharding())
        mesh = sh.batch_mesh(sim.state)
        text = lambda fn: fn.lower(sim.params, sim.state, steps_spec(sim.state)).compile().as_text()
        print(json.dumps(dict(mesh=mesh is not None, by_device=text(chunk_fn(model, mesh)),
                              partitioned=text(chunk_fn(model)))))
    """)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=900,
        env=_subprocess_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["mesh"]
    assert [c for c in COLLECTIVES if c in info["by_device"]] == []
    assert "all-reduce" in info["partitioned"]


def test_killed_sweep_resumes_to_the_same_result(tiny, straight, tmp_path):
    """SIGKILL in the second batch (checkpoint every chunk), then --resume."""
    result, trace, data = straight
    out = str(tmp_path / "killed.h5")
    code = textwrap.dedent(f"""
        import os, signal
        from jaxdem.run.sweep import parse_sweep, run_sweep
        def on_chunk(runner, k, count=[0]):
            count[0] += k == 1
            if count[0] == 10:
                os.kill(os.getpid(), signal.SIGKILL)
        sweep = parse_sweep({tiny.text!r}).replace_options(checkpoint_seconds=0.0)
        run_sweep(sweep, {out!r}, progress=False, on_chunk=on_chunk)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=900, env=_subprocess_env())
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert not os.path.exists(out)
    assert os.path.exists(out + ".ckpt") and os.path.exists(parts_path(out))
    resumed = run_sweep(tiny, out, resume=True, progress=False)
    assert not os.path.exists(out + ".ckpt") and not os.path.exists(parts_path(out))
    again = io.read_result(out)
    for key, value in data.items():
        if not isinstance(value, np.ndarray):
            continue
        if key.startswith("measure/"):
            # the state is bit for bit; measurements of it may be reduced in another
            # precision in the resumed process, so they agree to round-off
            np.testing.assert_allclose(again[key], value, rtol=1e-6, atol=1e-12, err_msg=key)
        else:
            assert np.array_equal(again[key], value, equal_nan=value.dtype.kind == "f"), key
    assert resumed.wall_seconds > 0


def test_shape_batches_run_each_group_in_its_own_shapes(tiny, tmp_path):
    """batching = "shape": points of equal shapes share a batch and a static model
    sized for them alone, and the rows come back in grid order. The grid is
    tiny.toml with its axes swapped (d fastest), so a group's points are not
    neighbours in the grid: rows (Bo, d) = (0, 2), (0, 3), (1e3, 2), (1e3, 3)."""
    text = tiny.text.replace('batching = "grid"', 'batching = "shape"').replace(
        "aspect_ratio = [2, 3]\nbond_number = [0, 1e3]",
        "bond_number = [0, 1e3]\naspect_ratio = [2, 3]")
    sweep = parse_sweep(text)
    assert [(s.bond_number, s.aspect_ratio) for s in sweep.scenes] == [
        (0.0, 2.0), (0.0, 3.0), (1e3, 2.0), (1e3, 3.0)]
    out = str(tmp_path / "shape.h5")
    result = run_sweep(sweep, out, progress=False)
    data = io.read_result(out)
    assert result.layout.batching == "shape"
    assert result.layout.batches == ((0, 2), (1, 3)) and result.layout.sizes == (2, 2)
    assert data["aspect"].tolist() == [2.0, 3.0, 2.0, 3.0]
    grid = grid_model(sweep.scenes)
    for k, points in enumerate(result.layout.batches):
        model = result.layout.model(sweep.scenes, k, grid)
        own = prepare_deposition(sweep.scenes[points[0]]).model
        assert (model.n_slots, model.capacity, model.cell_capacity) == (
            own.n_slots, own.capacity, own.cell_capacity)
        assert model.cohesion  # the union over the batch: Bo_g = 1e3 is in it
        sim = batch_simulation([sweep.scenes[i] for i in points], model)
        runner = Runner(sim.model, sim.params, sim.state, chunk_steps=sweep.chunk_steps)
        runner.run_deposition()
        for j, i in enumerate(points):
            act = data["state/active"][i]
            assert np.array_equal(np.asarray(runner.state.grains.active[j]), act), (k, i)
            assert np.array_equal(np.asarray(runner.state.grains.position[j])[act],
                                  data["state/position"][i][act]), (k, i)
            assert int(runner.steps[j]) == int(data["steps"][i])
    # the d = 2 points' cells hold fewer grains than the grid model's
    assert result.layout.model(sweep.scenes, 0, grid).cell_capacity < grid.cell_capacity


def _worker_sweep(tiny):
    """tiny.toml as a worker sweep (24 grains): one point per batch, each in its own
    shapes; d = 2 and Bo_g in {1e3, 2e3, 3e3, 4e3}, so the four points share a static
    model (and its compiled program, which each device needs compiled for itself:
    one model keeps the compilations to one per device)."""
    # chunks of 10 steps: the interrupt below (both batches three chunks in) lands
    # early in the batches whatever the compile times (a cold cache in CI)
    return parse_sweep(tiny.text.replace('batching = "grid"', 'batching = "shape"')
                       .replace("aspect_ratio = [2, 3]", "aspect_ratio = [2]")
                       .replace("bond_number = [0, 1e3]", "bond_number = [1e3, 2e3, 3e3, 4e3]")
                       .replace("max_batch = 2", "max_batch = 1").replace("workers = 1",
                                                                           "workers = 2")
                       .replace("chunk_steps = 50", "chunk_steps = 10")
                       .replace("n_grains = 40", "n_grains = 24"))


def test_two_workers_give_every_point_its_own_run_and_resume(tiny, tmp_path):
    """Two CPU devices, two workers: batches run at once, one per device thread,
    and every row equals the same batch run alone (one worker, one device), bit
    for bit. Interrupted (SIGINT) with two batches in progress, the sweep leaves
    a checkpoint for each unfinished one and resumes, on one device, to the same
    result."""
    sweep = _worker_sweep(tiny)
    alone = run_sweep(sweep, str(tmp_path / "alone.h5"), progress=False, workers=1)
    assert alone.layout.batches == ((0,), (1,), (2,), (3,)) and alone.workers == 1
    ref = io.read_result(str(tmp_path / "alone.h5"))
    toml = tmp_path / "workers.toml"
    toml.write_text(sweep.text)
    out = str(tmp_path / "workers.h5")
    code = textwrap.dedent(f"""
        import json, os, signal, threading, jax
        from jaxdem.run.sweep import load_sweep, run_sweep
        # Ctrl-C as at a terminal, even when the suite was started with SIGINT ignored
        # (a background job): the child would inherit that and never be interrupted
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sweep = load_sweep({str(toml)!r}).replace_options(checkpoint_seconds=1e9)
        # one model, compiled for device 0, then run on device 1: compiled again there
        from jaxdem.protocol.model import prepare_deposition
        from jaxdem.run.runner import Runner
        sim = prepare_deposition(sweep.scenes[0])
        for dev in jax.devices():
            r = Runner.from_simulation(sim._replace(params=jax.device_put(sim.params, dev),
                                                    state=jax.device_put(sim.state, dev)),
                                       chunk_steps=10)
            r.advance(10)
            assert r.state.grains.position.devices() == {{dev}}
        counts, threads, sent = {{}}, set(), []
        def on_chunk(runner, k):
            counts[k] = counts.get(k, 0) + 1
            threads.add(threading.get_ident())
            if not sent and len(counts) >= 2 and min(counts.values()) >= 3:
                sent.append(k)
                signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
        try:
            run_sweep(sweep, {out!r}, progress=False, on_chunk=on_chunk)
            print(json.dumps(dict(interrupted=False, sent=sent, counts=counts)))
        except KeyboardInterrupt:
            import numpy as np
            with np.load({out!r} + ".parts.npz") as npz:
                done = json.loads(str(npz["meta"]))["done"]
            print(json.dumps(dict(devices=len(jax.devices()), threads=len(threads),
                                  started=sorted(counts), done=done,
                                  ckpts=sorted(f for f in os.listdir({str(tmp_path)!r})
                                               if ".ckpt" in f))))
    """)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=900,
        env=_subprocess_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
    assert proc.returncode == 0 and proc.stdout.strip(), proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info.get("interrupted", True), f"the sweep finished before the interrupt: {info}"
    assert info["devices"] == 2 and info["threads"] == 2
    # every batch begun is either finished (in the parts file) or checkpointed;
    # one that finished just as the interrupt came needs no checkpoint
    ckpts = {int(f.rsplit(".b", 1)[1]) for f in info["ckpts"]}
    assert all(".ckpt.b" in f for f in info["ckpts"]) and ckpts, info
    assert set(info["started"]) == ckpts | set(info["done"]) and not ckpts & set(info["done"])
    assert not os.path.exists(out)
    resumed = run_sweep(load_sweep(str(toml)), out, resume=True, progress=False)
    assert resumed.workers == 2 and not any(".ckpt" in f for f in os.listdir(tmp_path))
    got = io.read_result(out)
    for key in ("steps", "relaxed", "state/active", "state/position", "state/angle"):
        assert np.array_equal(got[key], ref[key]), key


BAD = [
    ("[scene]\nn_grain = 3\n[grid]\naspect_ratio = [2]\n", "n_grain"),
    ("[grid]\naspect_ratio = [2]\nbond_numbr = [0]\n", "bond_numbr"),
    ("[grid]\naspect_ratio = [2]\n[sweep]\nmax_batches = 2\n", "max_batches"),
    ("[grids]\naspect_ratio = [2]\n", "grids"),
    ("[scene]\nn_grains = 10\n", "grid"),
    ("[grid]\n", "grid"),
    ("[grid]\naspect_ratio = []\n", "grid.aspect_ratio"),
    ("[grid]\naspect_ratio = [2, 0.5]\n", "aspect_ratio"),
    ("[grid]\naspect_ratio = [2]\nbond_number = [-1]\n", "bond_number"),
    ("[scene]\nn_grains = 0\n[grid]\naspect_ratio = [2]\n", "n_grains"),
    ("[scene]\nmu = \"high\"\n[grid]\naspect_ratio = [2]\n", "mu"),
    ("[grid]\naspect_ratio = 2\n", "grid.aspect_ratio"),
    ("[grid]\naspect_ratio = [2, 2]\n", "grid.aspect_ratio"),
    ("[grid]\naspect_ratio = [2]\ndtype = [\"float32\", \"float64\"]\n", "grid.dtype"),
    ("[grid]\naspect_ratio = [2]\n[sweep]\nmax_batch = -1\n", "max_batch"),
    ("[grid]\naspect_ratio = [2]\n[sweep]\nbatching = \"fast\"\n", "batching"),
    ("[grid]\naspect_ratio = [2]\n[sweep]\nworkers = -2\n", "workers"),
    ("[scene]\naspect_ratio = 3\n[grid]\naspect_ratio = [2]\n", "grid.aspect_ratio"),
]


@pytest.mark.parametrize("text,field", BAD)
def test_bad_sweep_file_is_refused_naming_the_field(text, field):
    with pytest.raises(ConfigError) as exc:
        parse_sweep(text, where="bad.toml")
    message = str(exc.value)
    assert "\n" not in message and field in message, message


def test_cli_refuses_before_compiling(tmp_path, capsys):
    from jaxdem.engine.step import TRACES

    bad = tmp_path / "bad.toml"
    bad.write_text("[scene]\nfeed_rat = 3\n[grid]\naspect_ratio = [2, 3]\n")
    before = sum(TRACES.values())
    assert main([str(bad), "--out", str(tmp_path / "r.h5")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "feed_rat" in err
    assert main([TINY, "--out", str(tmp_path / "missing" / "deeper" / "r.h5")]) == 2
    assert "out" in capsys.readouterr().err
    assert main([TINY, "--out", str(tmp_path / "r.h5"), "--resume"]) == 2
    assert "resume" in capsys.readouterr().err
    assert sum(TRACES.values()) == before  # nothing was traced, let alone compiled
    assert sorted(os.listdir(tmp_path)) == ["bad.toml"]


@pytest.mark.filterwarnings("ignore:dtype. float32 spacing:RuntimeWarning")
def test_shipped_sweep_files():
    """paper.toml: the paper's 12 points at 6000 grains, float64 (float32 refused:
    the box is too tall to resolve the cohesion range); quick.toml: same grid."""
    paper = load_sweep(os.path.join(ROOT, "sweeps", "paper.toml"))
    quick = load_sweep(os.path.join(ROOT, "sweeps", "quick.toml"))
    for sweep in (paper, quick):
        assert sweep.n_points == 12
        assert sorted({s.aspect_ratio for s in sweep.scenes}) == [2.0, 3.0, 5.0, 10.0]
        assert sorted({s.bond_number for s in sweep.scenes}) == [0.0, 1e3, 1e4]
    assert {s.n_grains for s in paper.scenes} == {6000}
    assert {s.dtype for s in paper.scenes} == {"float64"}
    with pytest.raises(ConfigError, match="dtype"):
        parse_sweep(paper.text.replace('dtype = "float64"', 'dtype = "float32"'))


def test_batch_size_from_measured_footprint():
    """The footprint is the compiled program's memory_analysis; batches are the
    most points per device that fit, a multiple of the device count, padded."""
    import jax
    import jax.numpy as jnp

    from jaxdem.run import sharding as sh

    x = jnp.ones((64, 1000), jnp.float32)
    compiled = jax.jit(lambda a: jnp.sin(a) @ a.T).lower(x).compile()
    assert sh.compiled_bytes(compiled) >= x.nbytes + 64 * 64 * 4  # argument + output
    assert sh.available_bytes() > 0
    mib = 2**20
    assert sh.fit_batch(1 * mib, 10 * mib, 0.5, devices=2, n_points=30) == 10  # 5 per device
    assert sh.fit_batch(1 * mib, 10 * mib, 0.5, devices=1, n_points=3) == 3  # the whole grid
    assert sh.fit_batch(64 * mib, 10 * mib, 0.5, devices=2, n_points=30) == 2  # one per device
    assert sh.padded_size(3, 2) == 4
    assert sh.split(5, 2) == ((0, 1), (2, 3), (4,))
    assert sh.pad_indices((4,), 2).tolist() == [4, 4]
