"""jaxdem against LAMMPS on the same rods, the same cores, the same steps.

One scene in both engines, run one after the other on the same machine: N rods
of width ``w = 1`` and length ``d`` on a square lattice of spacing ``1.1 d`` with
random angles, in a box ``20 d`` wide (floor and two side walls), gravity 1,
rod mass = rod area (density 1 per area). Both engines run in the same reduced
units: length ``w``, mass ``rho w^2``, time ``sqrt(w / g)``; jaxdem takes them
as its SI inputs (``width = 1``, ``density = 1``, ``gravity = 1``).

Each engine is timed over the same number of steps with the same time step, in
two phases, reported separately:

- free fall: the first ``--steps`` steps from the lattice;
- settled: the pile is settled once (untimed), then ``--steps`` further steps
  are timed.

Throughput is rod-steps per second (N x steps / wall time of the timed block;
compilation and LAMMPS's setup are excluded: jaxdem's chunk executable is
compiled and run once before the timed block, LAMMPS's ``Loop time`` is used).

The rods in each engine
-----------------------
jaxdem: one spherocylinder per rod (``jaxdem.prepare_configuration`` with the
box walls of ``jaxdem.protocol.model.box_walls``), Hertz normal force ``k delta^1.5``
with viscous damping ``gamma_n m_eff v_n``, tangential spring ``kt_over_kn k
sqrt(delta) xi`` with damping ``gamma_t m_eff v_t`` and a Coulomb cap ``mu``.

LAMMPS (``atom_style sphere``, ``dimension 2``, ``fix enforce2d``): each rod is a
``fix rigid/small`` body (bodies from molecule IDs, intra-body pairs excluded
from the neighbour list) made of ``n = 2 (d - 1) + 1`` disks of diameter ``w``
whose centres are spaced ``w / 2`` along the rod's core; each disk weighs
``area / n`` so the body weighs the rod's area. ``pair_style granular`` with
``hertz`` normal, ``damping mass_velocity``, ``tangential linear_history`` with
the Coulomb limit ``mu``; ``fix wall/gran`` (same granular model) for the floor
(``yplane``) and the two side walls (``xplane``).

Stiffness mapping (same overlaps)
---------------------------------
The target is the resting overlap ``delta_r`` (``--overlap``, a fraction of
``w``, default 1e-4) of one contact carrying a whole rod's weight ``m g``:

- jaxdem: ``F = k_n delta^1.5`` for every contact, so
  ``k_n = m g / delta_r^1.5`` (this is ``jaxdem.protocol.model.resting_overlap``).
- LAMMPS ``hertz``: ``F = k_L a delta`` with contact radius
  ``a = sqrt(R_eff delta)``; two disks of radius ``w/2`` have ``R_eff = w/4``,
  a disk on a flat wall ``R_eff = w/2``. Hence ``k_L = k_n / sqrt(1/4) = 2 k_n``
  for disk-disk pairs and ``k_L,wall = k_n / sqrt(1/2)`` for the walls, so that
  the same force gives the same overlap in both engines.
- Tangential: jaxdem's ``kt_over_kn k_n sqrt(delta)`` evaluated at
  ``delta_r`` gives the constant ``linear_history`` stiffness
  ``k_t = kt_over_kn k_n sqrt(delta_r)`` (pairs and walls).
- Damping: ``mass_velocity`` is ``eta_n0 m_eff v_n``, the form jaxdem uses, so
  ``eta_n0 = gamma_n``; the tangential damping ratio is
  ``x_gamma,t = gamma_t / gamma_n``. ``gamma_n`` is set from the damping ratio
  ``--zeta`` of a rod-rod contact oscillating at the resting overlap.
- Time step: jaxdem's own (contact time at the impact speed of the lattice's
  top row, over ``dt_fraction``), used by both engines; the same Verlet skin.

Where the pile is settled
-------------------------
By default (``--lammps-settle jaxdem``) jaxdem settles the pile from the
lattice (until the mean kinetic energy is below ``1e-4 m g w`` per rod, at
most ``--settle-falls`` lattice fall times) and LAMMPS takes that pile as disk
chains and re-settles it briefly (the chain's scalloped edge sits up to 0.07 w
inside the spherocylinder), so both engines time the same pile. With
``--lammps-settle own`` LAMMPS settles from the lattice by itself for the same
number of steps (``--quick`` does this: the sanity line then compares the mean
rod height after each engine's own settling).

Timings need a quiet machine: run the full table only when nothing else runs on
these cores, and set nothing else loose on them while it runs. The table in
``benchmarks/results/vs_lammps.md`` says how it was taken (``--quick``: a
small check that the script works, not a measurement). The full run settles six
thousand rods dropped from a 3,600 w lattice at d = 10: expect hours.

LAMMPS comes from the PyPI wheel ``lammps`` (``pip install -e '.[peers]'``, which
also brings MPICH for ``mpirun``); it is run as the wheel's ``lmp`` executable
(``mpirun -np 2 lmp`` for two ranks, one OpenMP thread per rank). Without it the
benchmark says so and exits 0.

    python benchmarks/vs_lammps.py --quick        # N = 200, d = 2, 300 steps
    python benchmarks/vs_lammps.py                # N in {1000, 6000}, d in {2, 10}
    python benchmarks/vs_lammps.py --n 1000 --d 2 --steps 2000
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import tempfile
import time
import warnings

import numpy as np
from lammps_peer import lammps_tools, rod_area, run_lammps_case

HERE = os.path.dirname(os.path.abspath(__file__))
if importlib.util.find_spec("jaxdem") is None:  # run from a checkout without installing
    sys.path.insert(0, os.path.dirname(HERE))
RESULTS = os.path.join(HERE, "results", "vs_lammps.md")
SPACING = 1.1  # lattice spacing [d]
BOX = 20.0  # box width [d]
KE_SETTLED = 1e-4  # settled: mean kinetic energy per rod below this [m g w]


# ---- the scene ------------------------------------------------------------------------
def lattice(n: int, d: float, seed: int = 0):
    """Rod centres (n, 2) [w] on a square lattice of spacing 1.1 d, random angles."""
    s, width = SPACING * d, BOX * d
    cols = int(width // s)
    x0 = 0.5 * (width - cols * s) + 0.5 * s
    i = np.arange(n)
    pos = np.stack([x0 + (i % cols) * s, 0.5 * s + (i // cols) * s], axis=1)
    angle = np.random.default_rng(seed).uniform(0.0, np.pi, n)
    return pos, angle, width


def make_scene(n: int, d: float, dtype: str, overlap: float, zeta: float, top: float):
    import jaxdem as jd
    from jaxdem.protocol.model import grain_constants

    base = jd.Scene(aspect_ratio=d, n_grains=n, width=1.0, density=1.0, gravity=1.0,
                    dtype=dtype, box_width_factor=BOX, box_height=top, insert_speed=0.0)
    mass, _, reduced = grain_constants(base)
    k_n = mass * 1.0 / overlap**1.5
    m_pair = 0.5 * reduced
    omega = math.sqrt(1.5 * k_n * math.sqrt(overlap) / m_pair)
    gamma_n = 2.0 * zeta * omega
    return base.replace(k_n=k_n, gamma_t=gamma_n / base.gamma_n_over_gamma_t)


def mapping(scene, overlap: float) -> dict:
    """LAMMPS parameters giving the jaxdem scene's overlaps (see the module docstring)."""
    from jaxdem.protocol.model import time_step

    k = scene.k_n
    gamma_n = scene.gamma_n_over_gamma_t * scene.gamma_t
    kt = scene.kt_over_kn * k * math.sqrt(overlap)
    return {
        "kn": k / math.sqrt(0.25), "kn_wall": k / math.sqrt(0.5), "kt": kt,
        "gamma_n": gamma_n, "xgammat": 1.0 / scene.gamma_n_over_gamma_t, "mu": scene.mu,
        "dt": time_step(scene).dt, "skin": scene.skin,
    }


# ---- jaxdem ---------------------------------------------------------------------------
def kinetic_per_rod(runner, scene) -> float:
    from jaxdem.protocol.model import grain_constants

    mass, inertia, _ = grain_constants(scene)
    g = runner.state.grains
    v = np.asarray(g.velocity, float)[0]
    om = np.asarray(g.angular_velocity, float)[0]
    ke = 0.5 * mass * (v**2).sum(axis=1) + 0.5 * inertia * om**2
    return float(ke.mean() / (mass * scene.gravity))


def timed_block(runner, steps: int) -> float:
    """Seconds of integration for ``steps`` steps, compile time excluded."""
    import jax

    w0 = runner.wall_seconds
    runner.advance(steps)
    jax.block_until_ready(runner.state.grains.position)
    return runner.wall_seconds - w0


def run_jaxdem(n, d, steps, overlap, zeta, settle_falls, seed):
    import jaxdem as jd
    from jaxdem.protocol.model import box_walls
    from jaxdem.protocol.scene import ConfigError

    pos, angle, width = lattice(n, d, seed)
    top = float(pos[:, 1].max()) + 0.5 * d
    extent = max(top + d, width) + 2.0
    for dtype in ("float32", "float64"):
        scene = make_scene(n, d, dtype, overlap, zeta, top)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                sim = jd.prepare_configuration(scene, pos, angle,
                                               walls=box_walls(scene, extent), extent=extent)
            break
        except ConfigError as exc:  # float32 cannot resolve the overlaps this high up
            print(f"  jaxdem float32 refused ({exc}); float64", file=sys.stderr)
    params = mapping(scene, overlap)
    dt = params["dt"]

    # free fall: compile and run once on a copy, then time a fresh run from the lattice
    jd.Runner.from_simulation(sim, chunk_steps=steps).advance(steps)
    runner = jd.Runner.from_simulation(sim, chunk_steps=steps)
    free = timed_block(runner, steps)

    # settle (untimed), then time a further block
    t_fall = math.sqrt(2.0 * top / scene.gravity)
    max_steps = int(settle_falls * t_fall / dt)
    chunk = max(steps, min(20000, max_steps // 20 or 1))
    runner.chunk_steps = chunk
    settle = 0
    t0 = time.perf_counter()
    while settle < max_steps:
        runner.advance(chunk)
        settle += chunk
        if settle * dt > t_fall and kinetic_per_rod(runner, scene) < KE_SETTLED:
            break
    settle_wall = time.perf_counter() - t0
    ke = kinetic_per_rod(runner, scene)
    runner.chunk_steps = steps
    runner.advance(steps)  # compile the block length on the settled state
    settled = timed_block(runner, steps)
    g = runner.state.grains
    final_pos = np.asarray(g.position, float)[0]
    return {
        "dtype": scene.dtype, "free": n * steps / free, "settled": n * steps / settled,
        "params": params, "settle_steps": settle, "settle_wall": settle_wall,
        "settle_ke": ke, "mean_y": float(final_pos[:, 1].mean()),
        "lattice": (pos, angle), "pile": (final_pos, np.asarray(g.angle, float)[0]),
        "width": width, "top": top, "t_fall": t_fall, "k_n": scene.k_n,
    }


# ---- the table ------------------------------------------------------------------------
def fmt(x):
    return "n/a" if x is None else f"{x:,.0f}"


def table(rows, ranks_list) -> list:
    lines = ["| phase | N | d | jaxdem dtype | jaxdem (rod-steps/s) | LAMMPS 1 rank | "
             "LAMMPS 2 ranks | jaxdem / best LAMMPS |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for phase, label in (("free", "free fall"), ("settled", "settled")):
            lm = r["lammps"][phase]
            best = max(lm.values())
            lines.append(f"| {label} | {r['n']} | {r['d']:g} | {r['jx']['dtype']} | "
                         f"{fmt(r['jx'][phase])} | {fmt(lm.get(1))} | {fmt(lm.get(2))} | "
                         f"{r['jx'][phase] / best:.2f} |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="*", default=[1000, 6000])
    ap.add_argument("--d", type=float, nargs="*", default=[2.0, 10.0])
    ap.add_argument("--steps", type=int, default=2000, help="timed steps per phase")
    ap.add_argument("--overlap", type=float, default=1e-4,
                    help="resting overlap under one rod's weight [w]")
    ap.add_argument("--zeta", type=float, default=0.3, help="contact damping ratio")
    ap.add_argument("--settle-falls", type=float, default=3.0,
                    help="settling lasts at most this many lattice fall times")
    ap.add_argument("--lammps-settle", choices=("jaxdem", "own"), default="jaxdem")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true",
                    help="N = 200, d = 2, 300 steps: checks that the script works")
    ap.add_argument("--jaxdem-cores", type=int, default=0,
                    help="run jaxdem on this many cores only (0: all); LAMMPS keeps all")
    ap.add_argument("--out", default=RESULTS)
    args = ap.parse_args(argv)
    every_core = os.sched_getaffinity(0)
    if args.quick:
        args.n, args.d, args.steps, args.lammps_settle = [200], [2.0], 300, "own"

    tools = lammps_tools()
    if tools is None:
        print("vs_lammps: the LAMMPS Python package (PyPI wheel 'lammps') is not installed; "
              "install it with pip install -e '.[peers]'. Skipping.")
        return 0
    ranks_list = [1, 2] if tools[1] else [1]
    if tools[1] is None:
        print("vs_lammps: no mpirun found (pip install 'lammps[mpi]'): one rank only",
              file=sys.stderr)

    import jax

    load = os.getloadavg()[0]
    rows, sanity = [], []
    for n in args.n:
        for d in args.d:
            print(f"N={n} d={d:g}: jaxdem", file=sys.stderr)
            if args.jaxdem_cores:
                # set before JAX starts its backend (in the first run_jaxdem): XLA sizes its
                # thread pool from this affinity and its threads inherit it
                os.sched_setaffinity(0, sorted(every_core)[:args.jaxdem_cores])
            jx = run_jaxdem(n, d, args.steps, args.overlap, args.zeta, args.settle_falls,
                            args.seed)
            print(f"N={n} d={d:g}: LAMMPS", file=sys.stderr)
            os.sched_setaffinity(0, every_core)  # this thread's mask is what mpirun inherits
            with tempfile.TemporaryDirectory() as work:
                lm = run_lammps_case(tools, n, d, args.steps, jx, args.lammps_settle == "own",
                                     ranks_list, work)
            rows.append({"n": n, "d": d, "jx": jx, "lammps": lm})
            p = jx["params"]
            mean_l = lm.get("mean_y_own", lm["mean_y_settled"])
            how = ("own settling from the lattice" if args.lammps_settle == "own"
                   else f"jaxdem pile re-settled {lm['resettle']} steps")
            sanity.append(
                f"- N = {n}, d = {d:g}: dt = {p['dt']:.3g} sqrt(w/g), jaxdem k_n = "
                f"{jx['k_n']:.4g}, LAMMPS k_n = {p['kn']:.4g} (walls {p['kn_wall']:.4g}), "
                f"k_t = {p['kt']:.4g}, eta_n0 = gamma_n = {p['gamma_n']:.4g}; settled in "
                f"{jx['settle_steps']} steps ({jx['settle_steps'] * p['dt'] / jx['t_fall']:.2f} "
                f"lattice fall times, kinetic energy {jx['settle_ke']:.2g} m g w per rod); "
                f"LAMMPS rod mass {lm['mass_per_rod']:.4f} (area {rod_area(d):.4f}); "
                f"mean rod height after settling: jaxdem {jx['mean_y']:.3f} w, LAMMPS "
                f"{mean_l:.3f} w ({how})")
            if "ke_own" in lm:
                sanity[-1] += f", LAMMPS kinetic energy {lm['ke_own']:.2g} m g w per rod"
    pinned = f" pinned to {args.jaxdem_cores} core(s)" if args.jaxdem_cores else ""
    lines = [
        "# jaxdem against LAMMPS (rods as rigid chains of disks)",
        "",
        ("**`--quick` check that the script runs (N = 200, d = 2, 300 steps), taken while "
         "both cores were busy with other work: not a measurement.**" if args.quick else
         "Timings mean something only on a quiet machine (see the load average below)."),
        "",
        f"{os.cpu_count()} CPU cores, load average {load:.1f} at the start; jaxdem "
        f"on XLA's CPU threads{pinned}, LAMMPS {', '.join(str(r) for r in ranks_list)} "
        f"MPI rank(s), "
        f"one thread each; {args.steps} timed steps per phase; resting overlap "
        f"{args.overlap:g} w, damping ratio {args.zeta:g}; jax {jax.__version__}.",
        "",
    ] + table(rows, ranks_list) + ["", "Scene and settling:", ""] + sanity
    text = "\n".join(lines) + "\n"
    print(text)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
