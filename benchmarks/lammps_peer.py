"""The LAMMPS side of ``benchmarks/vs_lammps.py``: rods as rigid chains of Hertz
disks (``fix rigid/small``, ``pair_style granular`` with history), the data file,
the input script, and one scene's free-fall and settled runs on 1 and 2 ranks.

Lengths in rod widths ``w``, masses in ``rho w^2`` (rod mass = area), LJ units.
"""

from __future__ import annotations

import importlib.util
import math
import os
import re
import shutil
import subprocess
import sys

import numpy as np


# ---- rods as chains of disks ---------------------------------------------------------
def rod_area(d: float) -> float:
    return (d - 1.0) + math.pi / 4.0


def disk_offsets(d: float) -> np.ndarray:
    """Disk centres along the rod axis [w], spaced at most w/2, ends at the caps."""
    a = 0.5 * (d - 1.0)
    n = int(math.ceil(2.0 * (d - 1.0) - 1e-9)) + 1
    return np.linspace(-a, a, n) if n > 1 else np.zeros(1)



# ---- LAMMPS ---------------------------------------------------------------------------
def lammps_tools():
    """(lmp, mpirun or None), or None when the ``lammps`` wheel is not installed."""
    if importlib.util.find_spec("lammps") is None:
        return None
    bindir = os.path.dirname(sys.executable)
    lmp = os.path.join(bindir, "lmp")
    if not os.access(lmp, os.X_OK):
        lmp = shutil.which("lmp")
    if lmp is None:
        return None
    mpirun = os.path.join(bindir, "mpirun")
    if not os.access(mpirun, os.X_OK):
        mpirun = shutil.which("mpirun")
    return lmp, mpirun


def write_data(path, pos, angle, d, width, height):
    """A LAMMPS data file: each rod a chain of disks of diameter 1, molecule = rod."""
    off = disk_offsets(d)
    u = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    xy = (pos[:, None, :] + off[None, :, None] * u[:, None, :]).reshape(-1, 2)
    mol = np.repeat(np.arange(1, len(pos) + 1), len(off))
    ids = np.arange(1, len(xy) + 1)
    with open(path, "w") as f:
        f.write("rods as rigid chains of disks\n\n")
        f.write(f"{len(xy)} atoms\n1 atom types\n\n")
        f.write(f"-0.5 {width + 0.5} xlo xhi\n-0.5 {height} ylo yhi\n-0.5 0.5 zlo zhi\n\n")
        f.write("Atoms # sphere\n\n")
        f.writelines(f"{i} 1 1.0 1.0 {x:.10g} {y:.10g} 0.0\n" for i, (x, y) in zip(ids, xy))
        f.write("\nMolecules\n\n")
        f.writelines(f"{i} {m}\n" for i, m in zip(ids, mol))
    return len(off)


def lammps_input(data, p, d, width, n_disks, runs, write=None) -> str:
    """Input script: read ``data``, then ``run`` each of ``runs`` in turn."""
    mdisk = rod_area(d) / n_disks
    model = (f"hertz {p['kn']:.10g} {p['gamma_n']:.10g} tangential linear_history "
             f"{p['kt']:.10g} {p['xgammat']:.10g} {p['mu']:.10g} damping mass_velocity")
    wall = model.replace(f"hertz {p['kn']:.10g}", f"hertz {p['kn_wall']:.10g}", 1)
    lines = [
        "units lj", "dimension 2", "boundary f fm p", "atom_style sphere",
        "atom_modify map array", f"comm_modify vel yes cutoff {d + 2.0:g}",
        "fix mol all property/atom mol ghost yes",
        f"read_data {data} fix mol NULL Molecules",
        f"set type 1 mass {mdisk:.12g}",
        f"neighbor {p['skin']:g} bin", "neigh_modify delay 0 every 1 check yes",
        "neigh_modify exclude molecule/intra all",
        "pair_style granular", f"pair_coeff * * {model}",
        "fix rig all rigid/small molecule",
        "fix grav all gravity 1.0 vector 0 -1 0",
        f"fix floor all wall/gran granular {wall} yplane 0.0 NULL",
        f"fix sides all wall/gran granular {wall} xplane 0.0 {width:.10g}",
        "fix twod all enforce2d",
        f"timestep {p['dt']:.10g}",
        "compute ke all ke", "variable ym equal xcm(all,y)",
        "variable mtot equal mass(all)", "variable kev equal c_ke",
        "thermo_style custom step c_ke v_ym v_mtot", "thermo_modify norm no",
    ]
    for steps in runs:
        lines += [f"thermo {steps}", f"run {steps}"]
    lines.append('print "MEAN_Y ${ym} MASS ${mtot} KE ${kev}"')
    if write:
        lines.append(f"write_data {write} nocoeff")
    return "\n".join(lines) + "\n"


LOOP = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps")


def run_lammps(tools, ranks, script, cwd, tag):
    lmp, mpirun = tools
    path = os.path.join(cwd, f"in.{tag}")
    with open(path, "w") as f:
        f.write(script)
    cmd = [lmp, "-in", path, "-log", os.path.join(cwd, f"log.{tag}"), "-screen", "none",
           "-nocite"]
    if ranks > 1:
        cmd = [mpirun, "-np", str(ranks)] + cmd
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    log = open(os.path.join(cwd, f"log.{tag}")).read() if os.path.exists(
        os.path.join(cwd, f"log.{tag}")) else ""
    if out.returncode != 0:
        tail = "\n".join((log or out.stdout + out.stderr).splitlines()[-15:])
        raise RuntimeError(f"LAMMPS ({tag}, {ranks} ranks) failed:\n{tail}")
    loops = [float(m.group(1)) for m in LOOP.finditer(log)]
    mean = re.search(r"MEAN_Y ([0-9.eE+-]+) MASS ([0-9.eE+-]+) KE ([0-9.eE+-]+)", log)
    return loops, float(mean.group(1)), float(mean.group(2)), float(mean.group(3))


def run_lammps_case(tools, n, d, steps, jx, own_settle, ranks_list, work):
    p, width, height = jx["params"], jx["width"], jx["top"] + 2.0 * d
    out = {"free": {}, "settled": {}}
    lattice_data = os.path.join(work, "lattice.data")
    nd = write_data(lattice_data, *jx["lattice"], d, width, height)
    for ranks in ranks_list:
        settle_here = own_settle and ranks == max(ranks_list)
        runs = [steps] + ([jx["settle_steps"]] if settle_here else [])
        script = lammps_input(lattice_data, p, d, width, nd, runs,
                              write="settled.data" if settle_here else None)
        loops, mean_y, mass, ke = run_lammps(tools, ranks, script, work, f"free{ranks}")
        out["free"][ranks] = n * steps / loops[0]
        out["mass_per_rod"] = mass / n
        if settle_here:
            out["mean_y_own"] = mean_y
            out["ke_own"] = ke / (n * rod_area(d))
    if own_settle:
        settled_data = os.path.join(work, "settled.data")
        resettle = 0
    else:
        settled_data = os.path.join(work, "pile.data")
        write_data(settled_data, *jx["pile"], d, width, height)
        resettle = int(math.ceil(2.0 / p["dt"]))  # two time units: the chains sink in
        script = lammps_input(settled_data, p, d, width, nd, [resettle], write="settled.data")
        run_lammps(tools, max(ranks_list), script, work, "resettle")
        settled_data = os.path.join(work, "settled.data")
    for ranks in ranks_list:
        script = lammps_input(settled_data, p, d, width, nd, [min(steps, 500), steps])
        loops, mean_y, _, _ = run_lammps(tools, ranks, script, work, f"settled{ranks}")
        out["settled"][ranks] = n * steps / loops[-1]
        out["mean_y_settled"] = mean_y
    out["resettle"] = resettle
    return out
