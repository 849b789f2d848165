"""Does a small, strongly cohesive deposition at the paper's contact become static?

The scene of the contact-laws issue's test 6: 40 rods, d = 10, Bo_g = 1e4, the
fast preset (which keeps the paper's contact at Bo_g > 0), the quench switched on
0.05 s after the last grain's first impact, 0.8 s allowed for relaxation,
walls cohesive or not. Each seed is one deposition (2-9 minutes on one core);
the table gives the step it ended at, whether it relaxed (kinetic energy, net
force without the dashpots, :func:`jaxdem.engine.deposition.progress`), the largest net
force measured again from the final state, the packing's volume fraction, order
``S`` and coordination, and the wall time. ``--local-damping ALPHA`` sets Cundall's
local damping of the quench (:attr:`jaxdem.Scene.quench_local_damping`; default: the
fast preset's, 0.7 at this Bo_g; 0 for the contact quench alone), ``--quench-damping``
its contact damping factor.

    python benchmarks/cohesive_relaxation.py --seeds 0 1 2 [--no-wall-cohesion] [--local-damping 0]
"""

from __future__ import annotations

import argparse
import time


from jaxdem import Runner
from jaxdem.analysis.measure import measure
from jaxdem.protocol.model import prepare_deposition
from jaxdem.protocol.presets import preset_scene
from jaxdem.run.runner import index


def run(seed: int, wall_cohesion: bool, quench_after: float = 0.05, limit: float = 0.8,
        local_damping=None, quench_damping=None):
    scene = preset_scene("fast", aspect_ratio=10.0, bond_number=1e4, n_grains=40,
                         quench_after=quench_after, max_relax_time=limit,
                         wall_cohesion=wall_cohesion, seed=seed,
                         feed_rate=5000.0)  # the preset's feed when this was measured
    if local_damping is not None:
        scene = scene.replace(quench_local_damping=local_damping)
    if quench_damping is not None:
        scene = scene.replace(quench_damping=quench_damping)
    sim = prepare_deposition(scene)
    runner = Runner.from_simulation(sim, chunk_steps=20000)
    t0 = time.perf_counter()
    runner.run_deposition()
    wall = time.perf_counter() - t0
    state = index(runner.state, 0)
    m = measure(runner.model, runner.params, runner.state)
    return dict(seed=seed, steps=int(state.step), relaxed=bool(state.feed.relaxed),
                ke=float(m["kinetic_energy_ratio"][0]), force=float(m["force_residual"][0]),
                alpha=scene.quench_local_damping,
                phi=float(m["packing_fraction"][0]), order=float(m["order"][0]),
                z=float(m["coordination"][0]), settle=int(state.feed.settle_step), wall=wall)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--no-wall-cohesion", action="store_true")
    ap.add_argument("--local-damping", type=float, default=None, metavar="ALPHA",
                    help="Cundall's alpha of the quench (default: the fast preset's)")
    ap.add_argument("--quench-damping", type=float, default=None, metavar="FACTOR",
                    help="contact damping factor of the quench (default: the fast preset's)")
    args = ap.parse_args(argv)
    walls = not args.no_wall_cohesion
    print(f"quench_damping {args.quench_damping or 'fast preset'}")
    print("| seed | walls cohesive | local damping | quench from step | steps | relaxed | "
          "KE / peak | net force [m g] | phi | S | z | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        r = run(seed, walls, local_damping=args.local_damping, quench_damping=args.quench_damping)
        print(f"| {r['seed']} | {walls} | {r['alpha']:g} | {r['settle']:,} | "
              f"{r['steps']:,} | {r['relaxed']} | {r['ke']:.1e} | {r['force']:.2g} | "
              f"{r['phi']:.3f} | {r['order']:+.3f} | {r['z']:.2f} | {r['wall']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
