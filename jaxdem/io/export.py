"""``jaxdem export``: a result's frames as files that particle viewers read.

``jaxdem export RESULT.h5 --format gsd|xyz|vtk --out PATH [--point I]`` writes
the frames of grid point ``I`` (row ``I`` of the result; 0 for a single run)
of the result's ``frames`` group (:mod:`jaxdem.io.frames`); a result without
frames gives its final state as one frame. Only slots holding a grain are
written, in slot order. Lengths stay in grain widths ``w`` (the result's unit;
its ``width`` attribute gives ``w`` in metres), time in seconds.

Formats:

- ``gsd`` (HOOMD-blue's GSD, the ``gsd`` package; OVITO opens it): one GSD
  frame per frame, 2D box ``W x L_y`` centred on the origin as HOOMD wants it
  (so positions are ``(x - W/2, y - L_y/2, 0)``; the offset is stored as the
  log quantity ``jaxdem/origin``), orientations as unit quaternions
  ``(cos theta/2, 0, 0, sin theta/2)`` about ``z``, and the rod declared in
  ``particles/type_shapes`` as a rounded polygon: a rectangle of half-length
  ``a`` and half-thickness ``1e-3 w`` (OVITO refuses polygons of fewer than three
  vertices) with rounding radius ``w/2``: a spherocylinder of length ``d w``.
  Velocities and ``jaxdem/time`` [s], ``particles/jaxdem/pressure`` [N/m]
  are logged too.
- ``xyz`` (extended XYZ, one file, every frame): columns ``species``, ``pos``
  (3), ``orientation`` (4, OVITO's order ``x, y, z, w``), ``angle`` [rad],
  ``velo`` (3) [w/s], ``half_length`` and ``radius`` [w], ``pressure``
  [N/m]; the comment line holds the box as ``Lattice``, ``Time`` [s] and ``Step``.
- ``vtk`` (ParaView): ``PATH`` is a directory of VTK XML unstructured grids,
  ``frame_00000.vtu`` ..., one per frame, with a ``frames.pvd`` series giving
  each file's time. A rod is a line cell between its core endpoints; point data
  ``radius`` [w] (a Tube filter drawn with it makes capsules), cell data
  ``angle``, ``velocity``, ``pressure``, ``slot``.

Bad input (a file that is not a result, an unknown format, a point out of
range, an output that cannot be written) is refused with one line naming the
option, exit status 2, before any work.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Optional

import numpy as np

FORMATS = ("gsd", "xyz", "vtk")
THICKNESS = 1e-3  # [w] half-thickness of the rectangle that declares the rod to OVITO


def build_parser() -> argparse.ArgumentParser:
    from ..cli import _Parser

    p = _Parser(prog="jaxdem export",
                description="Write a result's frames as GSD, extended XYZ or VTK files.")
    p.add_argument("file", help="result file (HDF5)")
    p.add_argument("--format", required=True, choices=FORMATS, help="file format")
    p.add_argument("--out", required=True,
                   help="output file (gsd, xyz) or directory (vtk: one .vtu per frame and a .pvd)")
    p.add_argument("--point", type=int, default=0, metavar="I",
                   help="grid point (row of the result) to export; 0 for a single run")
    return p


# ---- what every format needs -----------------------------------------------------------


def scene_view(data: dict, point: int) -> dict:
    """Frames of ``point`` with the rod dimensions and the box [w].

    Returns ``{"frames": [...], "half_length": a, "radius": r, "box": (W, L_y),
    "aspect": d, "bond": Bo_g}``; ``L_y`` is 1.1 times the highest grain top over the frames
    (at least ``W / 2``).
    """
    from .frames import scene_frames

    aspect = float(np.asarray(data["aspect"]).reshape(-1)[point])
    frames = scene_frames(data, point)
    box_w = _box_width(data, point, aspect)
    a, r = 0.5 * (aspect - 1.0), 0.5
    top = max([float(np.max(f["position"][f["active"], 1])) for f in frames
               if np.any(f["active"])] + [0.0]) + a + r
    bond = float(np.asarray(data["bond"]).reshape(-1)[point])
    return {"frames": frames, "half_length": a, "radius": r, "aspect": aspect, "bond": bond,
            "box": (box_w, max(1.1 * top, 0.5 * box_w))}


def _box_width(data: dict, point: int, aspect: float) -> float:
    if "measure/box_width" in data:
        return float(np.asarray(data["measure/box_width"]).reshape(-1)[point])
    scene = data.get("scene")
    factor = scene.box_width_factor if scene is not None else 20.0
    return factor * aspect


def quaternion(angle) -> np.ndarray:
    """(n, 4) unit quaternions ``(w, x, y, z)`` of rotations by ``angle`` about ``z``."""
    half = 0.5 * np.asarray(angle, float)
    z = np.zeros_like(half)
    return np.stack([np.cos(half), z, z, np.sin(half)], -1)


def rod_shape(half_length: float, radius: float) -> dict:
    """The GSD ``type_shapes`` entry of a rod: a rounded 4-vertex polygon [w]."""
    a, h = max(half_length, THICKNESS), THICKNESS
    return {"type": "Polygon", "rounding_radius": float(radius),
            "vertices": [[-a, -h], [a, -h], [a, h], [-a, h]]}


def _grains(frame):
    act = np.asarray(frame["active"], bool)
    return act, np.flatnonzero(act)


# ---- writers ---------------------------------------------------------------------------


def write_gsd(view: dict, path: str) -> str:
    import gsd.hoomd

    box_w, box_h = view["box"]
    origin = np.array([0.5 * box_w, 0.5 * box_h, 0.0])
    shape = rod_shape(view["half_length"], view["radius"])
    with gsd.hoomd.open(path, "w") as traj:
        for f in view["frames"]:
            act, slots = _grains(f)
            n = int(act.sum())
            frame = gsd.hoomd.Frame()
            frame.configuration.step = int(max(f["step"], 0))
            frame.configuration.dimensions = 2
            frame.configuration.box = [box_w, box_h, 1.0, 0.0, 0.0, 0.0]
            frame.particles.N = n
            frame.particles.types = ["rod"]
            frame.particles.type_shapes = [shape]
            frame.particles.typeid = np.zeros(n, np.uint32)
            pos = np.zeros((n, 3), np.float32)
            pos[:, :2] = f["position"][act]
            frame.particles.position = pos - origin.astype(np.float32)
            frame.particles.orientation = quaternion(f["angle"][act]).astype(np.float32)
            vel = np.zeros((n, 3), np.float32)
            vel[:, :2] = f["velocity"][act]
            frame.particles.velocity = vel
            frame.particles.diameter = np.full(n, 2.0 * view["radius"], np.float32)
            frame.log["jaxdem/time"] = np.array([f["time"]], np.float64)
            frame.log["jaxdem/origin"] = origin
            frame.log["particles/jaxdem/pressure"] = np.asarray(f["pressure"][act], np.float32)
            frame.log["particles/jaxdem/slot"] = slots.astype(np.int32)
            traj.append(frame)
    return path


def write_xyz(view: dict, path: str) -> str:
    box_w, box_h = view["box"]
    a, r = view["half_length"], view["radius"]
    props = ("species:S:1:pos:R:3:orientation:R:4:angle:R:1:velo:R:3:half_length:R:1:"
             "radius:R:1:pressure:R:1")
    with open(path, "w") as fh:
        for f in view["frames"]:
            act, _ = _grains(f)
            n = int(act.sum())
            q = quaternion(f["angle"][act])[:, [1, 2, 3, 0]]  # OVITO: x, y, z, w
            fh.write(f"{n}\n")
            fh.write(f'Lattice="{box_w:.9g} 0 0 0 {box_h:.9g} 0 0 0 1" Properties={props} '
                     f'Time={f["time"]:.9g} Step={int(f["step"])} pbc="F F F"\n')
            pos, ang = f["position"][act], f["angle"][act]
            vel, pres = f["velocity"][act], f["pressure"][act]
            for k in range(n):
                fh.write(f"rod {pos[k, 0]:.9g} {pos[k, 1]:.9g} 0 {q[k, 0]:.9g} {q[k, 1]:.9g} "
                         f"{q[k, 2]:.9g} {q[k, 3]:.9g} {ang[k]:.9g} {vel[k, 0]:.9g} "
                         f"{vel[k, 1]:.9g} 0 {a:.9g} {r:.9g} {pres[k]:.9g}\n")
    return path


def _vtu(f, a: float, r: float) -> str:
    """One frame as a VTK XML unstructured grid (ASCII): line cells along the cores."""
    act, slots = _grains(f)
    pos, ang = f["position"][act].astype(float), f["angle"][act].astype(float)
    u = np.stack([np.cos(ang), np.sin(ang)], -1) * a
    ends = np.zeros((2 * len(pos), 3))
    ends[0::2, :2], ends[1::2, :2] = pos - u, pos + u
    n = len(pos)
    vel = np.zeros((n, 3))
    vel[:, :2] = f["velocity"][act]

    def array(name, values, comps=1, kind="Float64"):
        text = " ".join(f"{v:.9g}" for v in np.asarray(values, float).ravel())
        return (f'<DataArray type="{kind}" Name="{name}" NumberOfComponents="{comps}" '
                f'format="ascii">{text}</DataArray>')

    def ints(name, values, kind="Int64"):
        text = " ".join(str(int(v)) for v in np.asarray(values).ravel())
        return f'<DataArray type="{kind}" Name="{name}" format="ascii">{text}</DataArray>'

    return "\n".join([
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian">',
        "<UnstructuredGrid>",
        f'<Piece NumberOfPoints="{2 * n}" NumberOfCells="{n}">',
        "<Points>", array("Points", ends, 3), "</Points>",
        "<Cells>", ints("connectivity", np.arange(2 * n)),
        ints("offsets", 2 * np.arange(1, n + 1)), ints("types", np.full(n, 3), "UInt8"),
        "</Cells>",
        '<PointData Scalars="radius">', array("radius", np.full(2 * n, r)), "</PointData>",
        "<CellData>", array("angle", ang), array("velocity", vel, 3),
        array("pressure", f["pressure"][act]), ints("slot", slots), "</CellData>",
        "</Piece>", "</UnstructuredGrid>", "</VTKFile>", ""])


def write_vtk(view: dict, directory: str) -> str:
    from .results import atomic_path

    os.makedirs(directory, exist_ok=True)
    entries = []
    for j, f in enumerate(view["frames"]):
        name = f"frame_{j:05d}.vtu"
        with atomic_path(os.path.join(directory, name)) as tmp:
            with open(tmp, "w") as fh:
                fh.write(_vtu(f, view["half_length"], view["radius"]))
        entries.append(f'<DataSet timestep="{f["time"]:.9g}" part="0" file="{name}"/>')
    pvd = os.path.join(directory, "frames.pvd")
    with atomic_path(pvd) as tmp:
        with open(tmp, "w") as fh:
            fh.write('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
                     "<Collection>\n" + "\n".join(entries) + "\n</Collection>\n</VTKFile>\n")
    return pvd


def export(path: str, fmt: str, out: str, point: int = 0) -> str:
    """Write ``point``'s frames of the result ``path`` as ``fmt`` to ``out``; returns
    the file written (the ``.pvd`` series for vtk)."""
    from .results import atomic_path, open_result

    view = scene_view(open_result(path), point)
    if fmt == "vtk":
        return write_vtk(view, out)
    writer = write_gsd if fmt == "gsd" else write_xyz
    with atomic_path(out) as tmp:
        writer(view, tmp)
    return out


# ---- command line ----------------------------------------------------------------------


def check(args) -> None:
    """Every check that needs no work: ConfigError (one line naming the option)."""
    from . import results as io
    from .outputs import check_output_dir, check_output_file
    from ..protocol.scene import ConfigError

    io.check_result_file(args.file)
    if args.format == "gsd" and _missing("gsd"):
        raise ConfigError("format (--format gsd): needs the gsd package "
                          "(pip install gsd, or jaxdem[viewers])")
    import h5py

    with h5py.File(args.file, "r") as f:
        n_points = int(f["aspect"].shape[0]) if f["aspect"].ndim else 1
    if not 0 <= args.point < n_points:
        raise ConfigError(f"point (--point): the result has {n_points} point(s) "
                          f"(0 to {n_points - 1}), got {args.point}")
    if args.format == "vtk":
        check_output_dir(args.out, "out")
    else:
        check_output_file(args.out, "out")


def _missing(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is None


def main(argv: Optional[list] = None) -> int:
    """``jaxdem export``; the exit status (0 written, 1 the write failed, 2 bad input)."""
    from ..cli import UsageError
    from .outputs import reason
    from ..protocol.scene import ConfigError

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
        check(args)
    except (UsageError, ConfigError) as exc:
        print(f"jaxdem export: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    try:
        written = export(args.file, args.format, args.out, args.point)
    except ConfigError as exc:  # a result damaged past its structure
        print(f"jaxdem export: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"jaxdem export: cannot write {args.out} ({reason(exc)})", file=sys.stderr)
        return 1
    print(f"wrote {written}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
