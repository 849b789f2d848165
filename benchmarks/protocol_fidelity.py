"""Protocol fidelity: what each trade of a cheap protocol does to the paper's observables.

    python benchmarks/protocol_fidelity.py run --rows paper,fast --jobs 2
    python benchmarks/protocol_fidelity.py table        # markdown table + figure

Every run is one ``jaxdem deposit`` (its own checkpoints and ``--resume``), its
result ``OUT/<row>/d<d>_bo<Bo>_s<seed>.h5`` and a sidecar ``.json`` with the wall
time of the whole command. A run whose result exists is skipped, a run with a
checkpoint resumes: the command can be stopped and restarted at any time, and the
table is built from whatever has finished. ``--jobs 2`` runs two depositions at
once, each pinned to one core.

The reference row ``paper`` is the paper's contact (Hertz ``k_n = 1e3`` N/m^1.5,
``k_t / k_n = 0.1``, ``gamma_t = 1e2`` 1/s, ``gamma_n / gamma_t = 3``, ``mu = 0.5``,
``d_c = 1e-4 w``, velocity Verlet at ``dt = t_c / 20``, float64) and its insertion
(grains released at the top of the box: they reach the pile at 3-4 m/s, as in the
paper), relaxed to 1e-6 of the peak kinetic energy and static, on scenes small
enough for two cores: ``W = 8 d``, 200 grains at d = 2 and 300 at d = 10 (piles
12-14 w deep in lengths at d = 2, 4-5 at d = 10). Two things are not the paper's even
here, and are rows of their own: the feed (as fast as the room check allows, not
the paper's "very low" rate: its own would take 10^7 steps per run) and the box
and pile size. The side walls do not attract grains here (``wall_cohesion =
False``; the paper's walls do): at ``Bo_g = 1e4`` grains released at the top of a
box only 8 d wide stick to cohesive walls on their way down and bridge the box (a
d = 2 pile hung from the walls with empty bands below it and grew into the
insertion band, where the feed found no room). The tangential spring of every row
is ``"elongation"`` (``dxi/dt = v_t``, the law of the paper's text, with which these
rows were first run) unless the row names the ``"conservative"`` spring, the engine's
default since the elongation law was found to pump energy into cohesive piles
(:func:`jaxdem.engine.contact.tangential_force`). Each other row changes one thing
(``ROWS``).

Observables per run (``measure/``): bulk volume fraction, ``S = <cos 2 theta>``,
``f(theta)``, share of stressed grains whose major principal stress lies within
30 degrees of the vertical, mean coordination; with seed scatter (standard
deviation over seeds) in the table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from jaxdem.protocol.similarity import soften  # noqa: E402
from jaxdem.protocol.scene import Scene  # noqa: E402

OUT = os.path.join(HERE, "results", "fidelity")
POINTS = [(2.0, 0.0), (2.0, 1e4), (10.0, 0.0), (10.0, 1e4)]
GRAINS = {2.0: 120, 3.0: 170, 5.0: 220, 10.0: 300}
SEEDS = (1, 2, 3)

# the paper's contact and insertion on a small scene (see the module docstring)
PAPER = dict(k_n=1e3, kt_over_kn=0.1, gamma_t=1e2, gamma_n_over_gamma_t=3.0, mu=0.5,
             cohesion_range=1e-4, dt_fraction=20.0, integrator="verlet", dtype="float64",
             box_width_factor=8.0, insertion="top", feed_rate=5000.0, wall_cohesion=False,
             relax_threshold=1e-6, max_relax_time=0.4, quench_damping=100.0, chunk_steps=4000,
             checkpoint_seconds=120.0, tangential_spring="elongation")
SOFT = 50.0  # the fast protocol's softening: k_n = 20 N/m^1.5, contacts 4.8x longer
# grains enter 3 w above the surface at the speed of the fall from the top band, 4x the
# top insertion's room-limited feed, and the quench starts 0.1 s after every grain has landed
# (touched something since its insertion) at the latest
FALL = dict(insertion="fall", drop_height=3.0, feed_rate=1000.0, quench_after=0.1)
# the quench 0.05 s after the last grain's first impact at the latest, with Cundall's local
# damping beside the contact damping (Scene.quench_local_damping)
LOCAL = dict(quench_after=0.05, quench_local_damping=0.7)
# [m/s] downward speed at release from the top band: the fall from v^2 / (2 g) = 2.5 w
# higher, and a band that clears sooner (the room-limited feed 2.8x at d = 2, 1.5x at d = 10)
RELEASE = 0.5
# [grains/s] half the top insertion's room-limited feed, measured in the 8 d box (fast-cons
# scenes, released at rest: 120 grains at d = 2 in 0.506 s, 300 at d = 10 in 0.613 s); as
# feed numbers (Scene.feed_number, jaxdem.protocol.scales.feed_number) 0.21 at both
HALF_FEED = {2.0: 118.0, 10.0: 245.0}


def _fast(**changes):
    """The fast protocol's contact (the paper's softened by SOFT, restitution kept)."""
    def build(scene: Scene) -> Scene:
        return soften(scene, SOFT).replace(**changes)
    return build


def _fast_cons(**changes):
    """The fast protocol with the conservative tangential spring (the engine's default)."""
    return _fast(tangential_spring="conservative", **changes)


def _paper(**changes):
    return lambda scene: scene.replace(**changes)


def _paper_cons(**changes):
    """The paper's contact with the conservative tangential spring."""
    return _paper(tangential_spring="conservative", **changes)


def _fed(build, fraction: float):
    """``build``'s scene fed at ``fraction`` of the top insertion's room-limited rate."""
    return lambda scene: build(scene).replace(
        feed_rate=2.0 * fraction * HALF_FEED[scene.aspect_ratio])


WIDE = 20.0  # [d] the paper's box width, for the box-width row


def _wider(scene: Scene) -> int:
    """Grains that fill a box ``WIDE`` d wide as deep as ``scene``'s fills its own."""
    return round(scene.n_grains * WIDE / scene.box_width_factor)


# name -> (what it changes, scene transform applied to the reference scene)
ROWS = {
    "paper": ("reference: the paper's contact, released at the top of the box", _paper()),
    "fast": (f"k_n / {SOFT:g}, damping / {SOFT:g}^0.4 (restitution kept)", _fast()),
    "fast-noquench": ("fast, no quench: the vibrations decay by contact damping alone",
                      _fast(quench_damping=1.0)),
    "fast-unscaled": (f"k_n / {SOFT:g}, damping kept (restitution rises)",
                      lambda s: soften(s, SOFT, scale_damping=False)),
    "fast-damped": (f"k_n / {SOFT:g}, gamma_t = 3000 1/s (the old quick grid: e 0.4-0.8)",
                    _fast(gamma_t=3000.0)),
    "fast-surface2": ("fast, dropped 2 w above the surface (not from the top)",
                      _fast(insertion="surface", drop_height=2.0)),
    "fast-surface10": ("fast, dropped 10 w above the surface", _fast(insertion="surface",
                                                                    drop_height=10.0)),
    "fast-relax1e-4": ("fast, relaxed at 1e-4 of the peak kinetic energy",
                       _fast(relax_threshold=1e-4)),
    "fast-dt12": ("fast, dt = t_c / 12", _fast(dt_fraction=12.0)),
    "soft10": ("k_n / 10, damping / 10^0.4", lambda s: soften(s, 10.0)),
    "paper-fall": ("paper's contact; the fall from the top reproduced 3 w above the surface, "
                   "feed 1000/s (4x), quench 0.1 s after all have landed", _paper(**FALL)),
    "fast-fall": (f"k_n / {SOFT:g} (restitution kept) and the insertion, feed and quench of "
                  "paper-fall", _fast(**FALL)),
    "paper-quench": ("paper's contact; quench (contact damping x 100) 0.05 s after all "
                     "have landed at the latest", _paper(quench_after=LOCAL["quench_after"])),
    "paper-local": ("paper's contact; quench 0.05 s after all have landed at the latest, "
                    "with local damping 0.7 (Cundall)", _paper(**LOCAL)),
    "paper-fall-local": ("paper's contact; the insertion and feed of paper-fall, the quench of "
                         "paper-local", _paper(**{**FALL, **LOCAL})),
    "paper-cons": ("paper's contact with the conservative tangential spring (the engine's "
                   "default since it was found to pump energy)",
                   _paper(tangential_spring="conservative")),
    "paper-local-cons": ("paper-local with the conservative tangential spring (the fast "
                         "protocol at cohesive points until dt10 was adopted)",
                         _paper(tangential_spring="conservative", **LOCAL)),
    "fast-cons": ("fast with the conservative tangential spring (the fast protocol without "
                  "cohesion)", _fast(tangential_spring="conservative")),
    "fast-local-cons": ("fast-cons with the cohesive quench of paper-local (0.05 s after all "
                        "have landed, local damping 0.7)",
                        _fast(tangential_spring="conservative", **LOCAL)),
    "paper-local-cons-dt10": ("paper-local-cons at dt = t_c / 10 (twice the paper's step; "
                              "the fast protocol at cohesive points)",
                              _paper(tangential_spring="conservative", dt_fraction=10.0, **LOCAL)),
    "paper-cons-dt10": ("paper-cons at dt = t_c / 10 (the step of the fast protocol at "
                        "cohesive points), without cohesion",
                        _paper(tangential_spring="conservative", dt_fraction=10.0)),
    "soft10-cons": ("fast-cons softened 10x instead of 50x: the deepest impact overlap 1 % of w "
                    "instead of 1.9 %", lambda s: soften(s, 10.0).replace(
                        tangential_spring="conservative")),
    "paper-cons-w20": (f"paper-cons in a box {WIDE:g} d wide, {WIDE / 8:g}x the grains (the same "
                       "pile depth): the reference of fast-cons-w20",
                       lambda s: _paper(tangential_spring="conservative", box_width_factor=WIDE,
                                        n_grains=_wider(s))(s)),
    "fast-cons-damped": ("fast-cons with gamma_t = 3000 1/s and no quench (the damping of "
                         "sweeps/quick-damped.toml: restitution 0.4-0.8 instead of 0.99)",
                         _fast_cons(gamma_t=3000.0, quench_damping=1.0)),
    "fast-cons-surface2": ("fast-cons dropped 2 w above the surface instead of released at the "
                           "top of the box (the insertion of sweeps/quick-damped.toml)",
                           _fast_cons(insertion="surface", drop_height=2.0)),
    "fast-cons-surface10": ("fast-cons dropped 10 w above the surface instead of released at "
                            "the top of the box",
                            _fast_cons(insertion="surface", drop_height=10.0)),
    "fast-cons-surface2-slow": ("fast-cons-surface2 fed at 500 grains/s instead of 5000: "
                                "arrivals spaced in time",
                                _fast_cons(insertion="surface", drop_height=2.0, feed_rate=500.0)),
    "fast-cons-fall": ("fast-cons with the insertion, feed and quench of paper-fall (grains "
                       "enter 3 w above the surface at the speed of the fall from the top)",
                       _fast_cons(**FALL)),
    "paper-local-cons-dt10-v05": ("paper-local-cons-dt10 with every grain released at "
                                  f"{RELEASE:g} m/s downwards: the fall from 2.5 w higher, "
                                  "and a faster room-limited feed",
                                  _paper(tangential_spring="conservative", dt_fraction=10.0,
                                         release_speed=RELEASE, **LOCAL)),
    "paper-local-cons-dt10-halffeed": ("paper-local-cons-dt10 fed at half the rate the room "
                                       "check lets through (measured: 237/s at d = 2, 489/s at "
                                       "d = 10 in the 8 d box)",
                                       _fed(_paper_cons(dt_fraction=10.0, **LOCAL), 0.5)),
    "fast-cons-halffeed": ("fast-cons fed at half the rate the room check lets through",
                           _fed(_fast_cons(), 0.5)),
    "fast-cons-fall-halffeed": ("fast-cons-fall fed at the rate of fast-cons-halffeed",
                                _fed(_fast_cons(**FALL), 0.5)),
    "paper-cons-halffeed": ("paper-cons fed at half the rate the room check lets through: the "
                            "reference of fast-cons-halffeed", _fed(_paper_cons(), 0.5)),
    "paper-cons-quarterfeed": ("paper-cons fed at a quarter of the rate the room check lets "
                               "through: the reference of fast-cons-quarterfeed",
                               _fed(_paper_cons(), 0.25)),
    "paper-local-cons-dt10-quarterfeed": ("paper-local-cons-dt10 fed at a quarter of the rate "
                                          "the room check lets through: the fast protocol at "
                                          "cohesive points at the feed of fast-cons-quarterfeed",
                                          _fed(_paper_cons(dt_fraction=10.0, **LOCAL), 0.25)),
    "fast-cons-quarterfeed": ("fast-cons fed at a quarter of the rate the room check lets "
                              "through", _fed(_fast_cons(), 0.25)),
    "fast-cons-quarterfeed-1s": ("fast-cons-quarterfeed relaxed within the paper's 1 s of the "
                                 "last landing instead of 0.4 s (the fast preset's allowance "
                                 "since it feeds at a feed number of 0.1)",
                                 _fed(_fast_cons(max_relax_time=1.0), 0.25)),
    "fast-cons-eighthfeed": ("fast-cons fed at an eighth of the rate the room check lets "
                             "through", _fed(_fast_cons(), 0.125)),
    "fast-cons-v05": (f"fast-cons with every grain released at {RELEASE:g} m/s downwards",
                      _fast_cons(release_speed=RELEASE)),
    "fast-cons-w20": (f"fast-cons in a box {WIDE:g} d wide, {WIDE / 8:g}x the grains (the same "
                      "pile depth)", lambda s: _fast(tangential_spring="conservative",
                                                     box_width_factor=WIDE,
                                                     n_grains=_wider(s))(s)),
}


def scene_for(row: str, d: float, bo: float, seed: int) -> Scene:
    base = Scene(aspect_ratio=d, bond_number=bo, n_grains=GRAINS[d], seed=seed, **PAPER)
    return ROWS[row][1](base)


def run_name(d, bo, seed) -> str:
    bond = "0" if bo == 0 else f"1e{int(round(np.log10(bo)))}"
    return f"d{d:g}_bo{bond}_s{seed}"


def _one(row: str, d: float, bo: float, seed: int, core, out_dir: str) -> str:
    folder = os.path.join(out_dir, row)
    os.makedirs(folder, exist_ok=True)
    stem = os.path.join(folder, run_name(d, bo, seed))
    result, config = stem + ".h5", stem + ".toml"
    if os.path.exists(result) and os.path.exists(stem + ".json"):
        return f"{row} {run_name(d, bo, seed)}: done before"
    scene = scene_for(row, d, bo, seed)
    with open(config, "w") as f:
        f.write(scene.to_toml())
    cmd = [sys.executable, "-m", "jaxdem", "deposit", "--config", config, "--out", result,
           "--no-progress"]
    if os.path.exists(result + ".ckpt"):
        cmd.append("--resume")
    if core is not None and _has_taskset():
        cmd = ["taskset", "-c", str(core)] + cmd
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    previous = _sidecar(stem).get("wall_seconds_total", 0.0) if "--resume" in cmd else 0.0
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        with open(stem + ".partial.json", "w") as f:
            json.dump(dict(wall_seconds_total=previous + wall), f)
        return f"{row} {run_name(d, bo, seed)}: exit {proc.returncode}: {proc.stderr.strip()[-300:]}"
    info = dict(row=row, aspect=d, bond=bo, seed=seed, wall_seconds_total=previous + wall,
                cores=1 if core is not None else os.cpu_count(),
                log=proc.stdout.strip()[-400:].replace(os.path.dirname(HERE) + os.sep, ""))
    tmp = stem + ".json.tmp"
    with open(tmp, "w") as f:
        json.dump(info, f, indent=1)
    os.replace(tmp, stem + ".json")
    return f"{row} {run_name(d, bo, seed)}: {wall:.0f} s: {proc.stdout.strip()[-200:]}"


def _sidecar(stem: str) -> dict:
    for path in (stem + ".json", stem + ".partial.json"):
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)
    return {}


def _has_taskset() -> bool:
    from shutil import which

    return which("taskset") is not None


def run(rows, points, seeds, jobs: int, out_dir: str):
    tasks = [(r, d, bo, s) for s in seeds for r in rows for d, bo in points]
    # whole seeds first (a stopped run leaves complete sets), within a seed the
    # references, then the costliest (d = 10, cohesive) so the tail is short
    tasks.sort(key=lambda t: (t[3], t[0] != "paper", -t[1], -t[2]))
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_one, *t, (i % jobs) if jobs > 1 else None, out_dir)
                   for i, t in enumerate(tasks)]
        for fut in futures:
            print(fut.result(), flush=True)


# ---- the table ------------------------------------------------------------------------


def observables(path: str) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        m = f["measure"]
        hist = m["principal_hist"][0]
        bins = m["principal_bins"][:]
        centres = 0.5 * (bins[:-1] + bins[1:])
        vertical = float(np.sum(hist[np.abs(centres - np.pi / 2) < np.pi / 6]) * (np.pi / len(hist)))
        # f(theta) within one bin of the vertical: standing rods (the report's finding 4)
        o_bins = m["orientation_bins"][:]
        o_centres = 0.5 * (o_bins[:-1] + o_bins[1:])
        o_hist = m["orientation_hist"][0]
        near = np.abs(o_centres - np.pi / 2) < (o_bins[1] - o_bins[0])
        standing = float(np.mean(o_hist[near]))
        return dict(phi=float(m["packing_fraction"][0]), S=float(m["order"][0]), standing=standing,
                    vertical=vertical, z=float(m["coordination"][0]),
                    f_theta=m["orientation_hist"][0].tolist(),
                    relaxed=bool(f["relaxed"][0]), steps=int(f["steps"][0]),
                    kinetic=_first(m, "kinetic_energy_ratio"), force=_first(m, "force_residual"))


def _first(group, name):
    return float(group[name][0]) if name in group else None


def collect(out_dir: str) -> dict:
    """{(row, d, bo): [per-seed observables with wall time]}"""
    found = {}
    for row in ROWS:
        folder = os.path.join(out_dir, row)
        if not os.path.isdir(folder):
            continue
        for name in sorted(os.listdir(folder)):
            if not name.endswith(".json") or name.endswith(".partial.json"):
                continue
            with open(os.path.join(folder, name)) as f:
                info = json.load(f)
            obs = observables(os.path.join(folder, name[:-5] + ".h5"))
            obs["wall"] = info["wall_seconds_total"]
            found.setdefault((row, info["aspect"], info["bond"]), []).append(obs)
    return found


def _mean_sd(values) -> str:
    v = np.asarray(values, float)
    if len(v) == 1:
        return f"{v[0]:.3f}"
    return f"{np.mean(v):.3f} ± {np.std(v, ddof=1):.3f}"


def _least_at_rest(runs) -> str:
    """The seed furthest from rest at its end: its kinetic energy over the peak and its
    largest net force without the dashpots, in weights (``-`` for files without them)."""
    if any(o.get("kinetic") is None for o in runs):
        return "-"
    worst = max(runs, key=lambda o: (o["force"], o["kinetic"]))
    return f"{worst['kinetic']:.1e}, {worst['force']:.2g}"


def table(found: dict) -> str:
    lines = ["| row | what it changes | d | Bo_g | seeds | phi | S | f(pi/2) | vertical share | z | "
             "relaxed | least at rest: KE / peak, net force [m g] | steps | wall per run [s] | "
             "cost vs paper |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    paper_wall = {(d, bo): np.mean([o["wall"] for o in runs])
                  for (row, d, bo), runs in found.items() if row == "paper"}
    for (row, d, bo), runs in sorted(found.items(), key=lambda kv: (list(ROWS).index(kv[0][0]),
                                                                    kv[0][1], kv[0][2])):
        wall = np.mean([o["wall"] for o in runs])
        ratio = f"{wall / paper_wall[(d, bo)]:.2f}" if (d, bo) in paper_wall else "-"
        bond = "0" if bo == 0 else f"1e{int(round(np.log10(bo)))}"
        lines.append(
            f"| {row} | {ROWS[row][0]} | {d:g} | {bond} | {len(runs)} | "
            f"{_mean_sd([o['phi'] for o in runs])} | {_mean_sd([o['S'] for o in runs])} | "
            f"{_mean_sd([o['standing'] for o in runs])} | "
            f"{_mean_sd([o['vertical'] for o in runs])} | {_mean_sd([o['z'] for o in runs])} | "
            f"{sum(o['relaxed'] for o in runs)}/{len(runs)} | {_least_at_rest(runs)} | "
            f"{int(np.mean([o['steps'] for o in runs]))} | {wall:.0f} | {ratio} |")
    return "\n".join(lines)


def figure(found: dict, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(POINTS), figsize=(4 * len(POINTS), 3.2), sharey=True)
    for ax, (d, bo) in zip(axes, POINTS):
        for row in ROWS:
            runs = found.get((row, d, bo))
            if not runs:
                continue
            f = np.mean([o["f_theta"] for o in runs], axis=0)
            theta = (np.arange(len(f)) + 0.5) * np.pi / len(f)
            ax.plot(theta, f, lw=2.5 if row == "paper" else 1.2,
                    color="k" if row == "paper" else None, label=f"{row} ({len(runs)})")
        ax.set_title(f"d = {d:g}, Bo_g = {bo:g}")
        ax.set_xlabel("theta [rad]")
    axes[0].set_ylabel("f(theta), mean over seeds")
    for ax in axes:
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--rows", default="paper,fast")
    r.add_argument("--points", default="all", help="all or indices into POINTS, e.g. 0,2")
    r.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    r.add_argument("--jobs", type=int, default=1)
    t = sub.add_parser("table")
    for p in (r, t):
        p.add_argument("--out", default=OUT)
    args = parser.parse_args(argv)
    if args.command == "run":
        rows = args.rows.split(",")
        for row in rows:
            if row not in ROWS:
                parser.error(f"--rows: unknown row {row!r} (known: {', '.join(ROWS)})")
        points = POINTS if args.points == "all" else [POINTS[int(i)] for i in args.points.split(",")]
        run(rows, points, [int(s) for s in args.seeds.split(",")], args.jobs, args.out)
        return
    found = collect(args.out)
    text = table(found)
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write(text + "\n")
    figure(found, os.path.join(args.out, "orientation.png"))
    print(text)


if __name__ == "__main__":
    main()
