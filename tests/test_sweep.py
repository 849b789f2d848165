"""Sweeps (jaxdem.sweep): a vmapped grid equals its points run alone, sharding
changes nothing, a killed sweep resumes to the same result, bad files are refused.

The grid is sweeps/tiny.toml (4 points: d in {2, 3} x Bo_g in {0, 1e3}, 40
grains each). One straight-through run of it (module fixture) is the reference
for every comparison, so the file compiles: the batch chunk and measurement
(B = 4), a B = 1 chunk on the grid's static model (shared by the four points
run alone), and one point's own model (run exactly as ``jaxdem deposit`` runs it).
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

from jaxdem import io
from jaxdem.measure import measure
from jaxdem.model import prepare_deposition
from jaxdem.runner import Runner, stack
from jaxdem.scene import ConfigError
from jaxdem.sweep import (batch_simulation, grid_model, load_sweep, main, parse_sweep,
                          parts_path, run_sweep)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, "sweeps", "tiny.toml")
CACHE = os.path.join(ROOT, ".pytest_cache", "jax")

# float32 positions in widths of a pile ~20 w tall: summation order may differ
# between the batched and the single programs (neighbour slots, rebuild times)
ATOL = {"float32": 2e-4, "float64": 1e-8}
RTOL = {"float32": 1e-4, "float64": 1e-8}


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


@pytest.fixture(scope="module")
def tiny():
    return load_sweep(TINY)


@pytest.fixture(scope="module")
def straight(tiny, tmp_path_factory):
    """The tiny grid run straight through as one batch, with a trace per chunk."""
    out = str(tmp_path_factory.mktemp("sweep") / "tiny.h5")
    trace = []
    result = run_sweep(tiny, out, progress=False, on_chunk=lambda r, k: trace.append(
        _snapshot(r.state)))
    return result, trace, io.read_result(out)


def _assert_close(a, b, dtype, what):
    np.testing.assert_allclose(a, b, rtol=RTOL[dtype], atol=ATOL[dtype], err_msg=what)


def test_every_point_equals_the_point_run_alone(tiny, straight):
    result, trace, data = straight
    dtype = tiny.scenes[0].dtype
    assert result.layout.batch_size == 4 and len(result.layout.batches) == 1
    assert data["aspect"].tolist() == [2.0, 2.0, 3.0, 3.0]
    assert data["bond"].tolist() == [0.0, 1e3, 0.0, 1e3]
    assert data["attrs"]["config"] == tiny.text
    model = grid_model(tiny.scenes)
    singles = []
    for i, scene in enumerate(tiny.scenes):
        own = []
        sim = batch_simulation([scene], model)
        runner = Runner(sim.model, sim.params, sim.state, chunk_steps=tiny.chunk_steps,
                        progress=lambda r: own.append(_snapshot(r.state)))
        runner.run_deposition()
        assert len(own) >= 10, "the horizon should span many chunks"
        # chunk for chunk (every chunk_steps steps) until this point finished
        for c, snap in enumerate(own):
            row = {k: v[i] for k, v in trace[c].items()}
            assert int(row["step"]) == int(snap["step"][0])
            assert np.array_equal(row["active"], snap["active"][0]), f"point {i} chunk {c}"
            act = row["active"]
            for key in ("position", "angle", "velocity"):
                scale = 1.0 if key != "velocity" else float(np.max(np.abs(row[key][act])) + 1e-30)
                _assert_close(row[key][act] / scale, snap[key][0][act] / scale, dtype,
                              f"point {i} chunk {c} {key}")
        assert int(runner.steps[0]) == int(data["steps"][i])
        assert bool(runner.state.feed.relaxed[0]) == bool(data["relaxed"][i])
        singles.append(runner)

    # final measurements of the points run alone (measured as one stacked batch:
    # the measurement is per scene) equal the sweep's
    alone = stack([_as_sim(r) for r in singles])
    found = {k: np.asarray(v) for k, v in measure(alone.model, alone.params, alone.state).items()}
    assert np.all(np.isfinite(data["measure/order"]))
    assert np.all(np.isfinite(data["measure/coordination"]))
    for key, value in found.items():
        stored = data["measure/" + key]
        if value.dtype == bool or np.issubdtype(value.dtype, np.integer):
            assert np.array_equal(stored, value), key
        else:
            np.testing.assert_allclose(stored, value, rtol=1e-3, atol=1e-5 * (
                1.0 + np.nanmax(np.abs(value), initial=0.0)), equal_nan=True, err_msg=key)

    # one point exactly as `jaxdem deposit` runs it: its own static model (a
    # smaller cell table than the grid's, which d = 3 sets)
    point = 1
    scene = tiny.scenes[point]
    own = prepare_deposition(scene)
    assert own.model.cell_capacity < model.cell_capacity
    runner = Runner.from_simulation(own, chunk_steps=tiny.chunk_steps)
    runner.run_deposition()
    assert int(runner.steps[0]) == int(data["steps"][point])
    act = data["state/active"][point]
    assert np.array_equal(np.asarray(runner.state.grains.active[0]), act)
    for key in ("position", "angle"):
        _assert_close(np.asarray(getattr(runner.state.grains, key)[0])[act],
                      data["state/" + key][point][act], dtype, f"alone: {key}")


def _as_sim(runner):
    from jaxdem.model import Simulation
    from jaxdem.runner import index

    return Simulation(runner.model, index(runner.params, 0), index(runner.state, 0))


def test_sharded_sweep_matches_and_splits_the_batch(tiny, straight, tmp_path):
    """Two host devices: same results, each device holds half of the batch."""
    result, _, data = straight
    out = str(tmp_path / "sharded.h5")
    code = textwrap.dedent(f"""
        import json, jax
        from jaxdem.sweep import load_sweep, run_sweep
        r = run_sweep(load_sweep({TINY!r}), {out!r}, progress=False)
        leaf = r.state.grains.position
        print(json.dumps(dict(
            devices=len(jax.devices()), n_devices=r.n_devices, batch=r.layout.batch_size,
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
    assert info["devices"] == 2 and info["n_devices"] == 2 and info["batch"] == 4
    assert info["shards"] == [[2, n, 2], [2, n, 2]]
    assert info["shard_devices"] == [0, 1]
    assert "batch" in info["spec"]
    sharded = io.read_result(out)
    dtype = tiny.scenes[0].dtype
    assert np.array_equal(sharded["steps"], data["steps"])
    assert np.array_equal(sharded["state/active"], data["state/active"])
    act = data["state/active"]
    _assert_close(sharded["state/position"][act], data["state/position"][act], dtype, "position")
    for key in ("packing_fraction", "order", "janssen_sigma_m", "janssen_hs_over_w",
                "density_profile", "orientation_hist"):
        np.testing.assert_allclose(sharded["measure/" + key], data["measure/" + key], rtol=1e-3,
                                   atol=1e-6, equal_nan=True, err_msg=key)


def test_killed_sweep_resumes_to_the_same_result(tiny, straight, tmp_path):
    """SIGKILL after a few chunks (checkpoint every chunk), then --resume."""
    result, trace, data = straight
    out = str(tmp_path / "killed.h5")
    kill_at = len(trace) // 2
    code = textwrap.dedent(f"""
        import os, signal
        from jaxdem.sweep import load_sweep, run_sweep
        def on_chunk(runner, k, count=[0]):
            count[0] += 1
            if count[0] == {kill_at}:
                os.kill(os.getpid(), signal.SIGKILL)
        sweep = load_sweep({TINY!r}).replace_options(checkpoint_seconds=0.0)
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
        if isinstance(value, np.ndarray):
            assert np.array_equal(again[key], value, equal_nan=value.dtype.kind == "f"), key
    assert resumed.wall_seconds > 0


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
    ("[scene]\naspect_ratio = 3\n[grid]\naspect_ratio = [2]\n", "grid.aspect_ratio"),
]


@pytest.mark.parametrize("text,field", BAD)
def test_bad_sweep_file_is_refused_naming_the_field(text, field):
    with pytest.raises(ConfigError) as exc:
        parse_sweep(text, where="bad.toml")
    message = str(exc.value)
    assert "\n" not in message and field in message, message


def test_cli_refuses_before_compiling(tmp_path, capsys):
    from jaxdem.step import TRACES

    bad = tmp_path / "bad.toml"
    bad.write_text("[scene]\nfeed_rat = 3\n[grid]\naspect_ratio = [2, 3]\n")
    before = sum(TRACES.values())
    assert main([str(bad), "--out", str(tmp_path / "r.h5")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "feed_rat" in err
    assert main([TINY, "--out", str(tmp_path / "missing" / "r.h5")]) == 2
    assert "out" in capsys.readouterr().err
    assert main([TINY, "--out", str(tmp_path / "r.h5"), "--resume"]) == 2
    assert "resume" in capsys.readouterr().err
    assert sum(TRACES.values()) == before  # nothing was traced, let alone compiled
    assert sorted(os.listdir(tmp_path)) == ["bad.toml"]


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
