"""Frames of a run (jaxdem.io.frames): evenly spaced, the last one the final state, the
same after an interrupted and resumed run, kept by sweeps, refused when they differ."""

import h5py
import numpy as np
import pytest

from jaxdem import cli
from jaxdem.io import frames, results as io
from jaxdem.protocol.model import prepare_deposition
from jaxdem.run.runner import Runner
from jaxdem.protocol.scene import Scene
from jaxdem.run.sweep import load_sweep, run_sweep

TINY = Scene(n_grains=8, aspect_ratio=2.0, insertion="surface", drop_height=2.0, feed_rate=3000.0,
             k_n=1e2, max_relax_time=0.002, chunk_steps=200, seed=3)
OPTIONS = ["--particles", "8", "--aspect", "2", "--insertion", "surface", "--drop-height", "2",
           "--feed-rate", "3000", "--k-n", "100", "--max-relax-time", "0.002",
           "--chunk-steps", "200", "--seed", "3", "--no-progress", "--no-measure"]


def _frames(path) -> dict:
    with h5py.File(path, "r") as f:
        return {k: f["frames"][k][()] for k in f["frames"]}


def test_k_frames_evenly_spaced_the_last_the_final_state():
    runner = Runner.from_simulation(prepare_deposition(TINY), chunk_steps=TINY.chunk_steps)
    runner.frames = frames.Recorder.for_run(runner, 4, [TINY.width], max_steps=800)
    runner.run_deposition(max_steps=800)
    p = runner.frames.packed()
    assert p["count"].tolist() == [4] and p["every"].tolist() == [200]
    assert p["step"][0].tolist() == [200, 400, 600, 800]
    dt = float(np.asarray(runner.params.dt)[0])
    np.testing.assert_allclose(np.diff(p["time"][0]), 200 * dt, rtol=1e-12)
    g = runner.state.grains
    for key, final in (("position", g.position), ("angle", g.angle), ("velocity", g.velocity),
                       ("angular_velocity", g.angular_velocity), ("active", g.active)):
        assert np.array_equal(p[key][0, -1], np.asarray(final)[0]), key
    assert p["position"].shape == (1, 4, TINY.n_grains, 2)


def test_a_run_longer_than_its_horizon_thins_its_frames_evenly():
    runner = Runner.from_simulation(prepare_deposition(TINY), chunk_steps=TINY.chunk_steps)
    runner.frames = frames.Recorder(4, [200], np.asarray(runner.params.dt), [TINY.width])
    runner.run_deposition(max_steps=1200)
    p = runner.frames.packed()
    # 200, 400, 600 held; at 800 every other is dropped and the spacing doubles
    assert p["step"][0].tolist() == [400, 800, 1200] and p["every"].tolist() == [400]


def test_spacing_is_whole_chunks_over_the_horizon():
    assert frames.spacing([2141], 4, 200).tolist() == [600]  # ceil(2141 / 800) chunks
    assert frames.spacing([100], 10, 200).tolist() == [200]  # at least one chunk
    with pytest.raises(ValueError, match="frames"):
        frames.Recorder(0, [200], [1e-6], [1e-3])


def test_interrupted_and_resumed_deposit_has_the_frames_of_a_straight_one(tmp_path, monkeypatch):
    straight, resumed = str(tmp_path / "a.h5"), str(tmp_path / "b.h5")
    assert cli.main(["deposit", "--out", straight, "--frames", "3"] + OPTIONS) == 0
    a = _frames(straight)
    # the feed is room-limited, so the run outlasts its horizon: three frames were held
    # and the final state, due as a fourth, thinned them to every other one
    assert a["count"].tolist() == [2] and a["step"][0, 0] == a["every"][0]
    with h5py.File(straight, "r") as f:  # the last frame is the final state
        assert np.array_equal(a["position"][0, -1], f["state/position"][0])
        assert np.array_equal(a["angle"][0, -1], f["state/angle"][0])
        assert a["step"][0, -1] == f["steps"][0]

    original = Runner._after_chunk

    def interrupt_after_the_first_frame(self, last):
        out = original(self, last)
        if int(self.steps.min()) >= a["step"][0, 0] + TINY.chunk_steps:
            raise KeyboardInterrupt
        return out

    monkeypatch.setattr(Runner, "_after_chunk", interrupt_after_the_first_frame)
    assert cli.main(["deposit", "--out", resumed, "--frames", "3"] + OPTIONS) == 130
    monkeypatch.setattr(Runner, "_after_chunk", original)
    assert cli.main(["deposit", "--out", resumed, "--frames", "3", "--resume"] + OPTIONS) == 0
    b = _frames(resumed)
    assert sorted(a) == sorted(b)
    for key in a:
        assert np.array_equal(a[key], b[key], equal_nan=True), key


def test_resume_asking_for_other_frames_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    out = str(tmp_path / "r.h5")
    original = Runner._after_chunk

    def stop(self, last):  # after the first chunk boundary is recorded
        original(self, last)
        raise KeyboardInterrupt

    monkeypatch.setattr(Runner, "_after_chunk", stop)
    assert cli.main(["deposit", "--out", out, "--frames", "3"] + OPTIONS) == 130
    capsys.readouterr()
    assert cli.main(["deposit", "--out", out, "--frames", "5", "--resume"] + OPTIONS) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "frames (--frames)" in err and "3 frames" in err
    assert cli.main(["deposit", "--out", out, "--frames", "-1"] + OPTIONS) == 2
    assert "frames (--frames): must be >= 0" in capsys.readouterr().err


def test_sweep_keeps_frames_per_point(tmp_path):
    text = ("[scene]\nn_grains = 8\naspect_ratio = 2.0\ninsertion = \"surface\"\n"
            "drop_height = 2.0\nfeed_rate = 3000.0\nk_n = 100.0\nmax_relax_time = 0.002\n"
            "chunk_steps = 200\n[grid]\nseed = [3, 4]\n[sweep]\nframes = 2\nmax_steps = 600\n"
            "max_batch = 2\nworkers = 1\n")
    path = tmp_path / "s.toml"
    path.write_text(text)
    out = str(tmp_path / "s.h5")
    run_sweep(load_sweep(str(path)), out, progress=False)
    data = io.open_result(out)
    assert data["frames/count"].tolist() == [2, 2]
    assert data["frames/step"].tolist() == [[400, 600], [400, 600]]
    for b in range(2):
        last = frames.scene_frames(data, b)[-1]
        assert np.array_equal(last["position"], data["state/position"][b])
        assert last["step"] == data["steps"][b]
