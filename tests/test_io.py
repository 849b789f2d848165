"""Result files (jaxdem.io.results): SPEC 5 layout, round trip of the configuration, atomicity.

The deposition is the smallest that exercises the whole path (8 rods, d = 2,
a few chunks); the measurement dict is a stub with the SPEC 5 shapes, so this
file does not depend on jaxdem.analysis.measure (the CLI test runs the real one).
"""

import os

import h5py
import numpy as np
import pytest

from jaxdem.io import results as io
from jaxdem.protocol.model import prepare_deposition
from jaxdem.run.runner import Runner
from jaxdem.protocol.scene import Scene

TINY = Scene(n_grains=8, aspect_ratio=2.0, bond_number=0.0, insertion="surface", drop_height=2.0,
             feed_rate=3000.0, k_n=1e2, max_relax_time=0.002, chunk_steps=200, seed=3)

SPEC_ROOT_ATTRS = ("jaxdem_version", "config", "units", "dt", "wall_seconds", "width")


def stub_measurements(b: int, nz=20, nt=18, n_p=18, nh=12) -> dict:
    """A measurement dict with the SPEC 5 names and shapes (batched ones as (B, ...))."""
    rng = np.random.default_rng(0)
    return {
        "packing_fraction": rng.random(b), "density_profile": rng.random((b, nz)),
        "density_depth": np.linspace(0, 1, nz), "orientation_hist": rng.random((b, nt)),
        "orientation_bins": np.linspace(0, np.pi, nt + 1), "order": rng.random(b),
        "principal_hist": rng.random((b, n_p)), "pressure_profile": rng.random((b, nh)),
        "pressure_depth": np.tile(np.linspace(0, 1, nh), (b, 1)),  # batched axis: collapsed
        "janssen_sigma_m": rng.random(b), "janssen_hs_over_w": rng.random(b),
    }


@pytest.fixture(scope="module")
def runner():
    r = Runner.from_simulation(prepare_deposition(TINY), chunk_steps=TINY.chunk_steps)
    r.run_deposition()
    return r


def test_deposition_result_has_spec_layout_and_round_trips(runner, tmp_path):
    path = tmp_path / "run.h5"
    meas = stub_measurements(1)
    io.write_run(str(path), runner, [TINY], measurements=meas)
    n = TINY.n_grains
    expected = {
        "aspect": (1,), "bond": (1,), "state/position": (1, n, 2), "state/angle": (1, n),
        "state/active": (1, n), "relaxed": (1,), "steps": (1,),
        "measure/packing_fraction": (1,), "measure/density_profile": (1, 20),
        "measure/density_depth": (20,), "measure/orientation_hist": (1, 18),
        "measure/orientation_bins": (19,), "measure/order": (1,), "measure/principal_hist": (1, 18),
        "measure/pressure_profile": (1, 12), "measure/pressure_depth": (12,),
        "measure/janssen_sigma_m": (1,), "measure/janssen_hs_over_w": (1,),
    }
    with h5py.File(path, "r") as f:
        for key, shape in expected.items():
            assert key in f, key
            assert f[key].shape == shape, key
        for key in SPEC_ROOT_ATTRS + tuple(io.UNIT_ATTRS):
            assert key in f.attrs, key
        assert f["state/active"].dtype == bool and f["relaxed"].dtype == bool
        assert f["state/position"].attrs["unit"] == "w"

    out = io.read_result(str(path))
    assert out["scene"] == TINY
    assert io.read_scene(str(path)) == TINY
    s = runner.state
    np.testing.assert_array_equal(out["state/position"], np.asarray(s.grains.position))
    np.testing.assert_array_equal(out["state/angle"], np.asarray(s.grains.angle))
    np.testing.assert_array_equal(out["state/active"], np.asarray(s.grains.active))
    np.testing.assert_array_equal(out["steps"], np.asarray(s.step))
    np.testing.assert_array_equal(out["relaxed"], np.asarray(s.feed.relaxed))
    assert out["aspect"][0] == TINY.aspect_ratio and out["bond"][0] == TINY.bond_number
    assert out["attrs"]["dt"] == pytest.approx(float(np.asarray(runner.params.dt)[0]))
    assert out["attrs"]["width"] == TINY.width
    assert out["attrs"]["wall_seconds"] == pytest.approx(runner.wall_seconds)
    assert out["attrs"]["length_unit"] == "w" and out["attrs"]["stress_unit"] == "N/m"
    assert int(out["steps"][0]) > 0 and bool(out["state/active"].all())
    np.testing.assert_array_equal(out["measure/pressure_depth"], meas["pressure_depth"][0])


def _arrays(b=2, n=5, **changes):
    kw = dict(config="[sweep]\naspect = [2.0, 3.0]\n", aspect=[2.0, 3.0][:b], bond=[0.0] * b,
              position=np.zeros((b, n, 2), np.float32), angle=np.zeros((b, n), np.float32),
              active=np.ones((b, n), bool), relaxed=[True] * b, steps=[10] * b,
              dt=[1e-6, 2e-6][:b], wall_seconds=1.5, width=5e-3)
    kw.update(changes)
    return kw


def test_batch_attributes_and_sweep_config(tmp_path):
    path = str(tmp_path / "sweep.h5")
    io.write_result(path, **_arrays())
    out = io.read_result(path)
    np.testing.assert_array_equal(out["attrs"]["dt"], [1e-6, 2e-6])  # differs: per scene
    assert out["attrs"]["width"] == 5e-3  # shared: a scalar
    assert out["scene"] is None and out["config"].startswith("[sweep]")
    assert "measure/order" not in out
    with h5py.File(path, "r") as f:
        assert "measure" not in f
    with pytest.raises(Exception, match="single scene"):
        io.read_scene(path)


@pytest.mark.parametrize("change, match", [
    (dict(angle=np.zeros((2, 4))), "state/angle"),
    (dict(steps=[1, 2, 3]), "steps"),
    (dict(position=np.zeros((2, 5))), "position"),
    (dict(measurements={"order": np.zeros(3)}), "measure/order"),
])
def test_bad_shapes_are_refused_and_write_nothing(tmp_path, change, match):
    with pytest.raises(ValueError, match=match):
        io.write_result(str(tmp_path / "x.h5"), **_arrays(**change))
    assert os.listdir(tmp_path) == []


def test_exception_mid_write_leaves_no_file_and_no_temp(tmp_path):
    path = tmp_path / "x.h5"
    # an object array fails inside h5py after the state datasets are written
    bad = {"packing_fraction": np.zeros(2), "order": np.array([object(), object()], dtype=object)}
    with pytest.raises(TypeError), pytest.warns(RuntimeWarning, match="missing"):
        io.write_result(str(path), **_arrays(measurements=bad))
    assert os.listdir(tmp_path) == []


def test_failed_rewrite_keeps_the_old_file(tmp_path, monkeypatch):
    path = str(tmp_path / "x.h5")
    io.write_result(path, **_arrays(steps=[7, 7]))
    before = open(path, "rb").read()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt  # e.g. Ctrl-C between the write and the rename

    monkeypatch.setattr(io.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        io.write_result(path, **_arrays(steps=[9, 9]))
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["x.h5"]
    assert open(path, "rb").read() == before
    assert list(io.read_result(path)["steps"]) == [7, 7]


def test_written_file_has_normal_permissions(tmp_path):
    path = str(tmp_path / "x.h5")
    io.write_result(path, **_arrays())
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask


def test_read_result_refuses_a_foreign_file(tmp_path):
    path = str(tmp_path / "other.h5")
    with h5py.File(path, "w") as f:
        f["something"] = np.zeros(3)
    with pytest.raises(ValueError, match="not a jaxdem result"):
        io.read_result(path)
