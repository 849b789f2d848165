"""jaxdem export: GSD, extended XYZ and VTK read back by the viewers' own readers give
the positions, angles and rod dimensions; bad input is one line, exit status 2."""

import importlib.util

import numpy as np
import pytest

import viewer_data
from jaxdem.io import export

A = viewer_data.SCENE.half_length  # 1.0 w for d = 3
R = 0.5


@pytest.fixture()
def result(tmp_path):
    path = str(tmp_path / "r.h5")
    return path, viewer_data.write(path)


def _active(frame):
    act = frame["active"]
    return frame["position"][act], frame["angle"][act]


def test_gsd_round_trip_with_the_rod_shape(result, tmp_path):
    gsd_hoomd = pytest.importorskip("gsd.hoomd", reason="gsd is not installed (jaxdem[viewers])")
    path, frames = result
    out = str(tmp_path / "r.gsd")
    assert export.main([path, "--format", "gsd", "--out", out]) == 0
    with gsd_hoomd.open(out, "r") as traj:
        assert len(traj) == len(frames)
        for snap, frame in zip(traj, frames):
            pos, ang = _active(frame)
            origin = snap.log["jaxdem/origin"]
            assert snap.particles.N == len(pos) and snap.configuration.dimensions == 2
            np.testing.assert_allclose(snap.particles.position[:, :2] + origin[:2], pos,
                                       atol=1e-5)
            q = snap.particles.orientation
            np.testing.assert_allclose(np.mod(2 * np.arctan2(q[:, 3], q[:, 0]), 2 * np.pi),
                                       np.mod(ang, 2 * np.pi), atol=1e-5)
            shape = snap.particles.type_shapes[0]
            verts = np.asarray(shape["vertices"])
            assert shape["type"] == "Polygon" and len(verts) == 4
            assert shape["rounding_radius"] == pytest.approx(R)
            assert np.ptp(verts[:, 0]) == pytest.approx(2 * A) and np.ptp(verts[:, 1]) < 0.01


def test_ovito_reads_gsd_and_xyz(result, tmp_path):
    if importlib.util.find_spec("ovito") is None:
        pytest.skip("the ovito Python module is not installed (pip install ovito, or "
                    "jaxdem[ovito]): OVITO's own readers are not checked here")
    from ovito.io import import_file

    path, frames = result
    gsd_out, xyz_out = str(tmp_path / "r.gsd"), str(tmp_path / "r.xyz")
    assert export.main([path, "--format", "gsd", "--out", gsd_out]) == 0
    assert export.main([path, "--format", "xyz", "--out", xyz_out]) == 0
    box = None
    for out in (gsd_out, xyz_out):
        pipeline = import_file(out)
        assert pipeline.source.num_frames == len(frames)
        for j, frame in enumerate(frames):
            data = pipeline.compute(j)
            pos, ang = _active(frame)
            got = np.asarray(data.particles.positions)[:, :2]
            if out == gsd_out:  # HOOMD boxes are centred on the origin
                box = np.diag(np.asarray(data.cell[:, :3]))[:2]
                got = got + 0.5 * box
            assert data.particles.count == len(pos)
            np.testing.assert_allclose(got, pos, atol=1e-4)
            q = np.asarray(data.particles["Orientation"])  # OVITO: x, y, z, w
            np.testing.assert_allclose(np.mod(2 * np.arctan2(q[:, 2], q[:, 3]), 2 * np.pi),
                                       np.mod(ang, 2 * np.pi), atol=1e-5)
        if out == gsd_out:  # the declared shape: a stadium of length d w and width w
            mesh = data.particles.particle_types.types[0].mesh
            verts = np.asarray(mesh.get_vertices())
            assert np.ptp(verts[:, 0]) == pytest.approx(2 * (A + R), abs=1e-6)
            assert np.ptp(verts[:, 1]) == pytest.approx(2 * R, abs=0.01)
        else:
            assert np.allclose(data.particles["half_length"], A)


def test_vtk_series_read_back_by_meshio(result, tmp_path):
    meshio = pytest.importorskip("meshio", reason="meshio is not installed (jaxdem[viewers])")
    path, frames = result
    out = tmp_path / "vtk"
    assert export.main([path, "--format", "vtk", "--out", str(out)]) == 0
    pvd = (out / "frames.pvd").read_text()
    assert pvd.count("<DataSet") == len(frames) and 'timestep="0.003"' in pvd
    for j, frame in enumerate(frames):
        mesh = meshio.read(str(out / f"frame_{j:05d}.vtu"))
        pos, ang = _active(frame)
        ends = mesh.points[mesh.cells_dict["line"]][..., :2]  # (n, 2, 2)
        np.testing.assert_allclose(ends.mean(axis=1), pos, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1), 2 * A,
                                   atol=1e-5)
        np.testing.assert_allclose(np.ravel(mesh.cell_data["angle"][0]), ang, atol=1e-6)
        assert np.allclose(mesh.point_data["radius"], R)


def test_a_result_without_frames_exports_its_final_state(tmp_path):
    path, out = str(tmp_path / "r.h5"), str(tmp_path / "r.xyz")
    frames = viewer_data.write(path, with_frames=False)
    assert export.main([path, "--format", "xyz", "--out", out]) == 0
    lines = open(out).read().splitlines()
    pos, _ = _active(frames[-1])
    assert lines[0] == str(len(pos)) and len(lines) == len(pos) + 2
    np.testing.assert_allclose([float(v) for v in lines[2].split()[1:3]], pos[0], atol=1e-6)


@pytest.mark.parametrize("args, needle", [
    (["--format", "gsd", "--point", "1"], "point (--point)"),
    (["--format", "pdb"], "--format"),
    (["--format", "xyz", "--out", "/nonexistent/dir/x.xyz"], "out"),
])
def test_bad_input_is_one_line_exit_2(result, tmp_path, capsys, args, needle):
    path, _ = result
    if "--out" not in args:
        args = args + ["--out", str(tmp_path / "x")]
    assert export.main([path] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxdem export: error:") and needle in err[0]


def test_not_a_result_file(tmp_path, capsys):
    bogus = tmp_path / "x.h5"
    bogus.write_text("not hdf5")
    assert export.main([str(bogus), "--format", "xyz", "--out", str(tmp_path / "o.xyz")]) == 2
    assert "not an HDF5 file" in capsys.readouterr().err
