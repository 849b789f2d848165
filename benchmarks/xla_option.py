"""Compile time and step time with and without jaxdem's default XLA option.

An XLA option holds for a whole process, so each side runs in its own process
(``JAXDEM_XLA_DEFAULTS=0``: XLA's defaults; otherwise jaxdem's, see
``jaxdem/xla_options.py``), alternated ``--rounds`` times so that a load on the
machine slows both alike. Each process builds one scene of ``ab_step.py``,
compiles its chunk (persistent cache off), and times the best of 5 chunks.

    python benchmarks/xla_option.py                      # pile-1000, deposition-500-coh
    python benchmarks/xla_option.py --scenes pile-1000-coh --rounds 3 --steps 500

``--extra FLAGS`` compares jaxdem's defaults against jaxdem's defaults plus
``FLAGS`` instead (a candidate option, before it becomes a default):

    python benchmarks/xla_option.py --extra "--xla_cpu_experimental_ynn_fusion_type="
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def one(scene: str, steps: int) -> dict:
    sys.path.insert(0, HERE)
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    import jaxdem as jd
    from ab_step import SCENES, runner_for

    kind, n, d, bond, warm = SCENES[scene]
    r = runner_for(jd, kind, n, d, bond, warm)
    r.chunk_steps = steps
    r.advance(steps)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        r.advance(steps)
        best = min(best, time.perf_counter() - t0)
    return dict(ms_per_step=1e3 * best / steps, compile_s=r.compile_seconds,
                xla_flags=os.environ.get("XLA_FLAGS", ""))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="*", default=["pile-1000", "deposition-500-coh"])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--extra", default=None,
                    help="XLA flags added to jaxdem's defaults on the second side")
    ap.add_argument("--one", nargs=2, metavar=("SCENE", "STEPS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args.one[0], int(args.one[1]))))
        return
    print("| scene | XLA option | compile [s] (each round) | ms/step (each round) |")
    print("|---|---|---|---|")
    for scene in args.scenes:
        if args.extra is None:
            sides = (("XLA defaults", "0", ""), ("jaxdem default", "1", ""))
        else:
            sides = (("jaxdem default", "1", ""), (f"jaxdem default {args.extra}", "1", args.extra))
        rows = {label: [] for label, _, _ in sides}
        for _ in range(args.rounds):
            for label, value, extra in sides:
                env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
                env["JAXDEM_XLA_DEFAULTS"] = value
                if extra:
                    env["XLA_FLAGS"] = extra
                out = subprocess.run([sys.executable, __file__, "--one", scene, str(args.steps)],
                                     capture_output=True, text=True, env=env, check=True)
                rows[label].append(json.loads(out.stdout.strip().splitlines()[-1]))
        for label, runs in rows.items():
            compiles = ", ".join(f"{r['compile_s']:.2f}" for r in runs)
            steps = ", ".join(f"{r['ms_per_step']:.3f}" for r in runs)
            print(f"| {scene} | {label} | {compiles} | {steps} |", flush=True)


if __name__ == "__main__":
    main()
