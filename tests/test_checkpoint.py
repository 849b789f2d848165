"""Checkpoints (jaxdem.run.checkpoint): exact round trip, configuration check, atomic save,
and a SIGKILLed run resumed from its checkpoint matching an uninterrupted run bit for bit.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxdem.run import checkpoint
from jaxdem.io import results as io
from jaxdem.protocol.model import prepare_deposition
from jaxdem.run.runner import Runner
from jaxdem.protocol.scene import ConfigError, Scene

REPO = Path(__file__).resolve().parents[1]
TINY = Scene(n_grains=8, aspect_ratio=2.0, insertion="surface", drop_height=2.0, feed_rate=3000.0,
             k_n=1e2, max_relax_time=0.002, chunk_steps=200, seed=3)


def _bits(a: np.ndarray) -> np.ndarray:
    """The raw bytes of an array, so NaN and -0.0 compare exactly."""
    return np.ascontiguousarray(a).view(np.uint8)


def assert_same_arrays(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert np.array_equal(_bits(a[key]), _bits(b[key])), key


def npz_arrays(path) -> dict:
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files if k != "meta"}


@pytest.fixture(scope="module")
def fresh():
    """A batched runner at step 0 (nothing compiled: no chunk is run)."""
    return Runner.from_simulation(prepare_deposition(TINY), chunk_steps=TINY.chunk_steps)


def test_round_trip_is_exact(fresh, tmp_path):
    path = str(tmp_path / "c.ckpt")
    fresh.wall_seconds = 12.5
    checkpoint.save(path, fresh, TINY)
    ckpt = checkpoint.load(path, TINY)
    assert ckpt.model == fresh.model
    assert ckpt.header.wall_seconds == 12.5 and ckpt.header.steps == (0,)
    for name in ("params", "state"):
        old = jax.tree_util.tree_flatten_with_path(getattr(fresh, name))[0]
        new = jax.tree_util.tree_flatten_with_path(getattr(ckpt, name))[0]
        assert [p for p, _ in old] == [p for p, _ in new]
        for (p, x), (_, y) in zip(old, new):
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and np.array_equal(_bits(x), _bits(y)), p
    runner = checkpoint.restore(ckpt, chunk_steps=TINY.chunk_steps)
    assert runner.wall_seconds == 12.5 and runner.model == fresh.model


def test_a_different_configuration_is_refused_naming_the_field(fresh, tmp_path):
    path = str(tmp_path / "c.ckpt")
    checkpoint.save(path, fresh, TINY)
    with pytest.raises(ConfigError, match=r"^resume: .*mu is 0.5 there, 0.3 here$"):
        checkpoint.check_config(path, TINY.replace(mu=0.3))
    with pytest.raises(ConfigError, match="seed is 3 there, 4 here"):
        checkpoint.load(path, TINY.replace(seed=4))
    with pytest.raises(ConfigError, match="hash differs"):
        checkpoint.check_config(path, "[sweep]\n")
    # how often to checkpoint is host-only: a resumed run may change it
    checkpoint.check_config(path, TINY.replace(checkpoint_seconds=1.0))


def test_missing_or_foreign_checkpoint_is_a_one_line_error(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint at"):
        checkpoint.read_header(str(tmp_path / "none.ckpt"))
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(ConfigError, match="cannot read checkpoint") as err:
        checkpoint.read_header(str(junk))
    assert "\n" not in str(err.value)


def test_failed_save_leaves_the_previous_checkpoint(fresh, tmp_path, monkeypatch):
    path = tmp_path / "c.ckpt"
    checkpoint.save(str(path), fresh, TINY)
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.np, "savez", crash)
    with pytest.raises(OSError):
        checkpoint.save(str(path), fresh, TINY)
    assert os.listdir(tmp_path) == ["c.ckpt"] and path.read_bytes() == before


def test_float64_leaves_come_back_as_float64(tmp_path):
    was = jax.config.jax_enable_x64
    try:
        fresh64 = Runner.from_simulation(prepare_deposition(TINY.replace(dtype="float64")))
        path = str(tmp_path / "c64.ckpt")
        checkpoint.save(path, fresh64, TINY.replace(dtype="float64"))
        jax.config.update("jax_enable_x64", False)
        ckpt = checkpoint.load(path)
        assert ckpt.state.grains.position.dtype == np.float64
        assert ckpt.params.k_n.dtype == np.float64
    finally:
        jax.config.update("jax_enable_x64", was)


# ---- kill and resume ---------------------------------------------------------------

RUN = ["--aspect", "2", "--bond", "0", "--particles", "8", "--seed", "5", "--insertion", "surface",
       "--drop-height", "2", "--feed-rate", "3000", "--k-n", "100", "--max-relax-time", "0.012",
       "--relax-threshold", "1e-30", "--chunk-steps", "100", "--checkpoint-seconds", "0",
       "--keep-checkpoint", "--no-measure", "--no-progress"]


def _deposit(out, cache, *extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    # the reference compiles; the other two load the same executable from the cache
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return subprocess.Popen([sys.executable, "-m", "jaxdem", "deposit", *RUN, *extra,
                             "--out", str(out)], cwd=str(REPO), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _interrupt(out, cache, sig):
    """Start a run, send ``sig`` once its first checkpoint exists; the checkpoint's step."""
    victim = _deposit(out, cache)
    ckpt = Path(checkpoint.checkpoint_path(out))
    deadline = time.monotonic() + 120
    while not ckpt.exists() and victim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    victim.send_signal(sig)
    _, err = victim.communicate(timeout=120)
    return victim.returncode, err, checkpoint.read_header(str(ckpt)).steps[0]


def _resume(out, cache, killed_at):
    resumed = _deposit(out, cache, "--resume")
    r_out, r_err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, r_err
    assert f"resuming from step {killed_at}" in r_err
    assert "NOT relaxed: step limit reached" in r_out


def _assert_same_run(ref_out, out):
    assert_same_arrays(npz_arrays(checkpoint.checkpoint_path(ref_out)),
                       npz_arrays(checkpoint.checkpoint_path(out)))
    a, b = io.read_result(str(ref_out)), io.read_result(str(out))
    assert a["scene"] == b["scene"] and a["scene"].seed == 5
    for key in ("state/position", "state/angle", "state/active", "steps", "relaxed"):
        assert np.array_equal(_bits(a[key]), _bits(b[key])), key


def test_kill_and_resume_matches_an_uninterrupted_run_bit_for_bit(tmp_path):
    # the session's persistent cache (tests/conftest.py) if there is one: warm reruns are fast
    cache = jax.config.jax_compilation_cache_dir or tmp_path / "jax-cache"
    ref_out = tmp_path / "ref" / "r.h5"
    ref_out.parent.mkdir()
    reference = _deposit(ref_out, cache)
    f_out, f_err = reference.communicate(timeout=300)
    assert reference.returncode == 0, f_err
    assert "NOT relaxed: step limit reached" in f_out
    final_steps = checkpoint.read_header(checkpoint.checkpoint_path(ref_out)).steps[0]

    # SIGKILL: nothing runs on the way out; the last periodic checkpoint is all there is
    out = tmp_path / "kill" / "r.h5"
    out.parent.mkdir()
    code, err, killed_at = _interrupt(out, cache, signal.SIGKILL)
    assert code == -signal.SIGKILL, f"run ended before it was killed: {err}"
    assert not out.exists() and 0 < killed_at < final_steps
    _resume(out, cache, killed_at)
    _assert_same_run(ref_out, out)

    # SIGTERM (a batch system's preemption): checkpoint at the last chunk boundary, exit 130
    out = tmp_path / "term" / "r.h5"
    out.parent.mkdir()
    code, err, stopped_at = _interrupt(out, cache, signal.SIGTERM)
    assert code == 130 and "continue with --resume" in err, err
    assert not out.exists() and 0 < stopped_at < final_steps
    _resume(out, cache, stopped_at)
    _assert_same_run(ref_out, out)


def test_checkpoint_written_before_a_scene_field_existed_resumes_the_same_scene(fresh,
                                                                                 tmp_path):
    """A checkpoint whose configuration has no ``feed_number`` (written before the field
    existed) resumes the scene that leaves it at its default, and refuses one fed by a
    feed number instead, naming the first field that differs."""
    path = str(tmp_path / "c.ckpt")
    checkpoint.save(path, fresh, TINY)
    with np.load(path) as npz:
        kept = {k: npz[k] for k in npz.files}
    meta = json.loads(str(kept["meta"]))
    older = "".join(line for line in meta["config"].splitlines(keepends=True)
                    if not line.startswith("feed_number ="))
    assert older != meta["config"]
    meta["config"] = older
    meta["config_hash"] = checkpoint.hashlib.sha256(older.encode()).hexdigest()
    kept["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as fh:
        np.savez(fh, **kept)
    assert checkpoint.check_config(path, TINY).steps == (0,)
    with pytest.raises(ConfigError, match="another configuration: feed_rate is 3000.0 there"):
        checkpoint.check_config(path, TINY.replace(feed_rate=0.0, feed_number=0.1))
    with pytest.raises(ConfigError, match="another configuration: mu"):
        checkpoint.check_config(path, TINY.replace(mu=0.3))


def test_checkpoint_of_an_older_version_gains_the_new_leaves(fresh, tmp_path):
    """Leaves added since (quench, stalled-feed guard) take the values that reproduce
    the older engine: the quench off, a stall counted from the resume, the elongation
    spring its springs were written with."""
    path = str(tmp_path / "c.ckpt")
    checkpoint.save(path, fresh, TINY)
    with np.load(path) as npz:
        kept = {k: npz[k] for k in npz.files}
    dropped = [k for k in checkpoint.UPGRADES if k in kept]
    assert len(dropped) == len(checkpoint.UPGRADES)
    for key in dropped:
        kept.pop(key)
    meta = json.loads(str(kept["meta"]))
    assert meta["model"].pop("tangential_spring") == "conservative"
    kept["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as fh:
        np.savez(fh, **kept)
    ckpt = checkpoint.load(path, TINY)
    assert ckpt.model.tangential_spring == "elongation"
    assert np.all(np.asarray(ckpt.params.quench_damping) == 1.0)
    # the allowance of before: from the feed's end, no fall counted
    assert np.all(np.asarray(ckpt.params.fall_steps) == 0)
    assert not np.any(np.asarray(ckpt.state.feed.settled))
    np.testing.assert_array_equal(np.asarray(ckpt.params.stall_steps),
                                  np.asarray(fresh.params.stall_steps))
    np.testing.assert_array_equal(np.asarray(ckpt.state.feed.last_insert),
                                  np.asarray(fresh.state.step))
