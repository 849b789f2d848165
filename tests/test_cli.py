"""The command line (jaxdem.cli): bad input is refused before anything is traced,
with one line naming the field and exit status 2, writing nothing; a small
deposition runs end to end; plot, sweep and calibrate dispatch lazily.
"""

import sys
import types

import jax
import jax.monitoring
import pytest

from jaxdem.run import checkpoint
from jaxdem import cli
from jaxdem.io import results as io
from jaxdem.protocol import model as model_module
from jaxdem.protocol.model import prepare_deposition
from jaxdem.protocol.presets import preset_scene
from jaxdem.run.runner import Runner
from jaxdem.protocol.scene import ConfigError, Scene

TINY_ARGS = ["--aspect", "2", "--bond", "0", "--particles", "8", "--seed", "3",
             "--insertion", "surface", "--drop-height", "2", "--feed-rate", "3000", "--k-n", "100",
             "--max-relax-time", "0.002", "--chunk-steps", "200"]
# the command line starts from the fast preset
TINY = preset_scene("fast", n_grains=8, aspect_ratio=2.0, insertion="surface", drop_height=2.0,
                    feed_rate=3000.0, k_n=1e2, max_relax_time=0.002, chunk_steps=200, seed=3)


@pytest.fixture
def no_tracing(monkeypatch):
    """Fail on any jax tracing/compilation and on reaching the simulation."""
    events = []

    def listener(event, duration, **kwargs):
        if event.startswith("/jax/core/compile"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)

    def refuse(*args, **kwargs):
        raise AssertionError("prepare_deposition reached on bad input")

    monkeypatch.setattr(model_module, "prepare_deposition", refuse)
    monkeypatch.setattr(jax, "jit", refuse)
    yield events
    jax.monitoring.unregister_event_duration_listener(listener)


def _other_checkpoint(path):
    """A genuine checkpoint of TINY with mu = 0.3 at ``path``."""
    other = TINY.replace(mu=0.3)
    runner = Runner.from_simulation(prepare_deposition(other), chunk_steps=other.chunk_steps)
    checkpoint.save(path, runner, other)


BAD = [
    (["--aspect", "0.5"], "aspect_ratio"),
    (["--bond", "-1"], "bond_number"),
    (["--particles", "0"], "n_grains"),
    (["--particles", "many"], "n_grains"),
    (["--particles", "2.5"], "n_grains"),
    (["--k-n", "stiff"], "k_n"),
    (["--dtype", "float16"], "dtype"),
    (["--integrator", "euler"], "integrator"),
    (["--particles", "30000", "--dtype", "float32"], "dtype"),  # float32 cannot resolve that high
    (["--config", "{dir}/unknown.toml"], "unknown key 'colour'"),
    (["--config", "{dir}/wrongtype.toml"], "mu"),
    (["--config", "{dir}/broken.toml"], "not valid TOML"),
    (["--config", "{dir}/missing.toml"], "config"),
    (["--out", "{dir}/no/such/dir/r.h5"], "out"),
    (["--out", "{dir}"], "out"),
    (["--snapshot", "{dir}/nope/deeper/s.png"], "snapshot"),
    (["--resume"], "no checkpoint"),
    (["--resume", "--out", "{dir}/other/r.h5"], "mu is 0.3 there, 0.5 here"),
    (["--bogus", "1"], "unrecognized arguments"),
]


@pytest.mark.parametrize("extra, field", BAD, ids=[f"{e[0]} {e[-1]}" for e, _ in BAD])
def test_bad_input_exits_2_with_one_line_and_no_tracing(tmp_path, capsys, extra, field, request):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    (inputs / "unknown.toml").write_text("aspect_ratio = 2.0\ncolour = 'red'\n")
    (inputs / "wrongtype.toml").write_text("mu = 'high'\n")
    (inputs / "broken.toml").write_text("mu = = 1\n")
    (inputs / "other").mkdir()
    if "--resume" in extra and "{dir}/other/r.h5" in extra:
        _other_checkpoint(str(inputs / "other" / "r.h5.ckpt"))
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    events = request.getfixturevalue("no_tracing")
    extra = [x.replace("{dir}", str(inputs)) for x in extra]
    argv = ["deposit", *TINY_ARGS, "--out", str(tmp_path / "r.h5"), *extra]
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], err
    assert events == []
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_the_tracing_guard_sees_eager_work(no_tracing):
    import jax.numpy as jnp

    jnp.sin(jnp.arange(3.0) * 0.731) + 0.289  # fresh shapes and constants: compiled now
    assert no_tracing


def test_plot_checks_and_dispatches_lazily(tmp_path, capsys, monkeypatch):
    assert cli.main(["plot", str(tmp_path / "none.h5"), "--out", str(tmp_path / "figs")]) == 2
    assert "none.h5" in capsys.readouterr().err
    result = tmp_path / "r.h5"
    result.write_bytes(b"")
    assert cli.main(["plot", str(result), "--out", str(tmp_path / "figs")]) == 2
    assert "not an HDF5 file" in capsys.readouterr().err
    io.write_result(str(result), config="[scene]\n", aspect=[2.0], bond=[0.0],
                    position=[[[0.0, 0.0]]], angle=[[0.0]], active=[[True]], relaxed=[True],
                    steps=[1], dt=1e-5, wall_seconds=0.0, width=1e-3)
    calls = []
    fake = types.SimpleNamespace(plot_file=lambda path, out: calls.append((path, out)))
    monkeypatch.setitem(sys.modules, "jaxdem.plot", fake)
    assert cli.main(["plot", str(result), "--out", str(tmp_path / "figs")]) == 0
    assert calls == [(str(result), str(tmp_path / "figs"))] and (tmp_path / "figs").is_dir()
    assert cli.main(["plot", str(result), "--out", str(tmp_path / "x" / "y")]) == 2


@pytest.mark.parametrize("command", ["sweep", "calibrate"])
def test_sweep_and_calibrate_dispatch_or_explain(command, capsys, monkeypatch):
    name = cli.DISPATCHED[command]
    monkeypatch.setitem(sys.modules, name, None)  # not installed
    assert cli.main([command, "a.toml"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and name in err
    seen = []
    monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(main=lambda a: seen.append(a) or 0))
    assert cli.main([command, "a.toml", "--out", "x.h5"]) == 0
    assert seen == [["a.toml", "--out", "x.h5"]]


def test_help_exits_0(capsys):
    assert cli.main(["deposit", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in ("--aspect", "--bond", "--particles", "--seed", "--out", "--k-n", "--mu",
                 "--dtype", "--integrator", "--insertion", "--feed-rate", "--resume",
                 "--checkpoint-seconds", "--snapshot", "--config", "--wall-cohesion"):
        assert flag in out, flag


def test_each_options_help_is_its_fields_whole_description():
    """From the Scene docstring, continuation lines included; a line that goes on with
    another field's name followed by a colon ("... its\n insertion: in a tall box")
    stays in the description it belongs to."""
    import dataclasses

    helps = cli._field_help()
    assert set(helps) == {f.name for f in dataclasses.fields(Scene)}
    assert helps["insertion"].startswith('``"top"`` (released at rest')
    assert "fall through the empty box is not simulated" in helps["insertion"]
    assert helps["feed_rate"].endswith("or the default low rate where that is 0 too.")
    assert "in a tall box the last grain's fall" in helps["max_relax_time"]


def test_every_scene_field_has_an_option():
    scene = cli.scene_from_args(cli.build_parser().parse_args(
        ["deposit", "--out", "x.h5", "--aspect", "5", "--no-wall-cohesion", "--n-grains", "12",
         "--dt", "1e-6", "--insertion", "surface"]))
    # no --preset: the fast protocol's fields, overridden by the options
    assert scene == preset_scene("fast", aspect_ratio=5.0, wall_cohesion=False, n_grains=12,
                                 dt=1e-6, insertion="surface")
    dests = {a.dest for a in cli.build_parser()._subparsers._group_actions[0].choices[
        "deposit"]._actions}
    assert {f for f in Scene.__dataclass_fields__} <= dests


def test_deposit_end_to_end_with_config_overrides_and_snapshot(tmp_path, capsys):
    config = tmp_path / "scene.toml"
    config.write_text(TINY.replace(seed=9, mu=0.4).to_toml())
    out = tmp_path / "r.h5"
    code = cli.main(["deposit", "--config", str(config), "--seed", "3", "--mu", "0.5",
                     "--out", str(out), "--snapshot", str(tmp_path / "snap.png")])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    last = captured.out.strip().splitlines()[-1]
    assert last.startswith(("relaxed (", "NOT relaxed: step limit reached (")) and "wall time" in last
    result = io.read_result(str(out))
    assert result["scene"] == TINY  # --seed and --mu override the file
    assert int(result["steps"][0]) > 0
    have_measure = cli._optional_module("jaxdem.analysis.measure") is not None
    assert ("measure/packing_fraction" in result) == have_measure
    assert not (tmp_path / "r.h5.ckpt").exists()  # removed once the result is written
    assert (tmp_path / "snap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5", "scene.toml", "snap.png"]


def test_output_into_a_new_directory(tmp_path):
    """``--out results/run.h5`` in a fresh checkout: accepted, nothing created while
    checking, the directory made by the writer; a deeper missing path is refused."""
    from jaxdem.io.results import atomic_path

    target = tmp_path / "results" / "run.h5"
    cli.check_output_file(str(target), "out")
    assert not (tmp_path / "results").exists()
    with atomic_path(str(target)) as tmp:
        with open(tmp, "w") as fh:
            fh.write("written")
    assert target.read_text() == "written"
    with pytest.raises(ConfigError, match="^out: directory .* does not exist"):
        cli.check_output_file(str(tmp_path / "a" / "b" / "run.h5"), "out")
