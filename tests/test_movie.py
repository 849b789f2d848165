"""jaxdem plot --movie writes one movie frame per frame at the stated size; the
force-chain figure's line widths follow the forces of a two-grain stack (floor: 2 m g,
between the grains: m g)."""

import numpy as np
import pytest

import viewer_data
from jaxdem import cli, plot_forces
from jaxdem.io import frames, results as io
from jaxdem.protocol.model import Wall, prepare_configuration
from jaxdem.run.runner import Runner
from jaxdem.protocol.scene import Scene
from jaxdem.protocol.shapes import stadium_area


@pytest.mark.parametrize("suffix, size", [(".mp4", (320, 240)), (".gif", (256, 192))])
def test_movie_has_k_frames_at_the_stated_size(tmp_path, suffix, size, capsys):
    path, out = str(tmp_path / "r.h5"), str(tmp_path / ("m" + suffix))
    viewer_data.write(path, k=3)
    argv = ["plot", path, "--movie", out, "--size", f"{size[0]}x{size[1]}"]
    assert cli.main(argv + ["--color", "pressure"]) == 0
    if suffix == ".gif":
        from PIL import Image

        with Image.open(out) as gif:
            assert gif.n_frames == 3 and gif.size == size
    else:
        imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
        reader = imageio_ffmpeg.read_frames(out)
        meta = next(reader)
        assert tuple(meta["size"]) == size
        assert sum(1 for _ in reader) == 3
        reader.close()
    assert "3 frames" in capsys.readouterr().out


def test_movie_bad_input_is_one_line_exit_2(tmp_path, capsys):
    path = str(tmp_path / "r.h5")
    viewer_data.write(path, k=2)
    for extra, needle in ((["--movie", str(tmp_path / "m.avi")], "movie (--movie)"),
                          (["--movie", str(tmp_path / "m.gif"), "--size", "33x10"], "--size"),
                          (["--movie", str(tmp_path / "m.gif"), "--point", "2"], "--point")):
        assert cli.main(["plot", path] + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err


def _settled_stack():
    """Two disks on the floor, settled (strong damping): the forces are known by hand."""
    scene = Scene(aspect_ratio=1.0, k_n=1e3, gamma_t=3000.0, dtype="float64")
    weight = scene.density * scene.width ** 2 * stadium_area(0.0, 0.5) * scene.gravity  # [N]
    # start at the Hertz overlaps of the static stack: F = k_n sqrt(w) delta^1.5 [kg w/s^2]
    k = scene.k_n * np.sqrt(scene.width)
    top, bottom = ((f * weight / scene.width / k) ** (2 / 3) for f in (1.0, 2.0))
    floor = [Wall((-20.0, -0.5), (30.0, -0.5), 0.5, False)]
    y0 = 0.5 - bottom
    sim = prepare_configuration(scene, [[5.0, y0], [5.0, y0 + 1.0 - top]], [0.0, 0.0],
                                walls=floor, extent=10.0)
    runner = Runner.from_simulation(sim, chunk_steps=2000)
    runner.advance(4000)
    rec = frames.Recorder(1, [2000], np.asarray(runner.params.dt), [scene.width])
    rec.finish(runner)
    return rec.frames[0][0], weight, scene


def test_force_chain_widths_follow_the_forces_of_a_two_grain_stack(tmp_path):
    frame, mg, scene = _settled_stack()
    pair = [tuple(p) for p in frame["contact_pair"]]
    force = dict(zip(pair, frame["contact_force"]))
    assert sorted(pair) == [(0, 1), (0, 2)]  # grains 0-1, grain 0 on wall 0 (N + 0)
    assert force[(0, 1)] == pytest.approx(mg, rel=1e-3)
    assert force[(0, 2)] == pytest.approx(2 * mg, rel=1e-3)

    segs, seg_force = plot_forces.chain_segments(frame)
    assert len(segs) == 3  # floor: point -> centre 0; pair: point -> centre 0 and centre 1
    from matplotlib.figure import Figure

    ax = Figure().add_subplot()
    lines = plot_forces.draw_chains(ax, frame, 0.0, 10.0, force_scale=2 * mg)
    widths = np.asarray(lines.get_linewidths())
    np.testing.assert_allclose(widths, plot_forces.MAX_WIDTH * seg_force / (2 * mg), rtol=1e-6)
    floor = np.isclose(seg_force, 2 * mg, rtol=1e-3, atol=0.0)
    assert floor.sum() == 1 and np.isclose(widths[floor][0], plot_forces.MAX_WIDTH, rtol=1e-3)
    np.testing.assert_allclose(widths[~floor], 0.5 * plot_forces.MAX_WIDTH, rtol=1e-3)

    # the whole figure from a result file holding this frame
    path = str(tmp_path / "stack.h5")
    io.write_result(path, config=scene, aspect=[1.0], bond=[0.0],
                    position=frame["position"][None], angle=frame["angle"][None],
                    active=frame["active"][None], relaxed=[True], steps=[frame["step"]],
                    dt=1e-6, wall_seconds=0.0, width=scene.width,
                    frames=frames.pack([[frame]], [1e-6], [2000]))
    png = plot_forces.fig_force_chains(path, str(tmp_path))
    assert png.endswith("fig6_force_chains.png")
