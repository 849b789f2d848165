"""Side-by-side step throughput of this engine against a baseline copy of it, in one process.

The baseline is another checkout's ``jaxdem`` package directory copied (or
linked) under a different name, e.g. ``jaxdem_base``, into a folder given as
``--base-path``. Both engines run the same float64 scenes; timed repeats are
interleaved (A, B, A, B, ...) so a loaded machine slows both alike, and the
result is the ratio of best times (baseline / this: > 1 is faster).

    python benchmarks/ab_step.py --base-path /some/dir --base-name jaxdem_base
    python benchmarks/ab_step.py ... --scenes pile-1000 deposition-500-coh
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

SCENES = {
    # name: (kind, N, d, Bo_g, warm-up steps)
    "pile-120-coh": ("pile", 120, 2.0, 1e4, 200),
    "pile-300-coh": ("pile", 300, 2.0, 1e4, 200),
    "pile-1000": ("pile", 1000, 2.0, 0.0, 200),
    "pile-1000-coh": ("pile", 1000, 2.0, 1e4, 200),
    "pile-1000-d10": ("pile", 1000, 10.0, 0.0, 200),
    "deposition-500": ("deposition", 500, 2.0, 0.0, 2000),
    "deposition-500-coh": ("deposition", 500, 2.0, 1e4, 2000),
    "deposition-120-coh": ("deposition", 120, 2.0, 1e4, 2000),
    "deposition-300-coh-d10": ("deposition", 300, 10.0, 1e4, 20000),
}


def _model_module(jd):
    """The package's model module, grouped (``protocol.model``) or flat (``model``, before
    the package was grouped by data flow), so a baseline of either layout compares."""
    try:
        return importlib.import_module(jd.__name__ + ".protocol.model")
    except ModuleNotFoundError:
        return importlib.import_module(jd.__name__ + ".model")


def runner_for(jd, kind, n, d, bond, warm):
    if kind == "pile":
        from packings import brick_packing
        pos, angle, width = brick_packing(n, d)
        scene = jd.Scene(aspect_ratio=d, n_grains=n, dtype="float64", bond_number=bond)
        top = float(pos[:, 1].max()) + d + 5.0
        walls = _model_module(jd).box_walls(scene, top)
        sim = jd.prepare_configuration(scene, pos, angle, walls=walls, extent=max(top, width) + 2)
    else:
        sim = jd.prepare_deposition(jd.preset_scene("fast", aspect_ratio=d, n_grains=n,
                                                    bond_number=bond, feed_rate=5000.0))
    runner = jd.Runner.from_simulation(sim, chunk_steps=warm)
    runner.advance(warm)
    return runner


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base-path", required=True)
    ap.add_argument("--base-name", default="jaxdem_base")
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.abspath(args.base_path))
    import jaxdem
    base = importlib.import_module(args.base_name)
    print("| scene | baseline ms/step | this ms/step | baseline / this |")
    print("|---|---|---|---|")
    for name in args.scenes:
        kind, n, d, bond, warm = SCENES[name]
        runners = {}
        for label, jd in (("base", base), ("this", jaxdem)):
            r = runner_for(jd, kind, n, d, bond, warm)
            r.chunk_steps = args.steps
            r.advance(args.steps)  # compile the timed chunk length
            runners[label] = r
        best = {label: float("inf") for label in runners}
        for _ in range(args.repeats):
            for label, r in runners.items():
                t0 = time.perf_counter()
                r.advance(args.steps)
                best[label] = min(best[label], time.perf_counter() - t0)
        b, t = (1e3 * best[k] / args.steps for k in ("base", "this"))
        print(f"| {name} | {b:.3f} | {t:.3f} | {b / t:.2f} |", flush=True)


if __name__ == "__main__":
    main()
