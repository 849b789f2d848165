"""Peak memory and wall time of one gradient through a rollout, with and without
``jax.checkpoint`` (jaxdem.calibrate.rollout.rollout).

The system: a loose random configuration of ``--grains`` rods settling under
gravity in the box (the packing calibration's set-up, one seed), the gradient
of the centre-of-mass volume fraction with respect to ``log(mu)``. Each
configuration (horizon x checkpointing) runs in a fresh subprocess, which
reports

- XLA's compiled memory analysis (``temp`` = buffers live during the program,
  the residuals of reverse mode among them),
- the process's peak resident memory (``ru_maxrss``), its growth over the
  resident memory just before compiling (compilation itself takes some
  hundreds of MiB) and the part of it reached only while the gradient ran,
- compile time and the best of ``--repeat`` gradient evaluations.

Run::

    python benchmarks/calibration.py                  # 1,000 and 10,000 steps
    python benchmarks/calibration.py --steps 1000 3000 10000 --grains 16

Report, not assert. On a shared machine the times are noisy; memory is not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time


def _rss_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def child(args) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxdem import calibrate as C
    from jaxdem.calibrate.rollout import rollout
    from jaxdem.protocol.model import box_walls, grain_constants, prepare_configuration

    scene = C.PACKING_SCENE.replace(bond_number=0.0, dtype=args.dtype)
    pos, ang, height = C.loose_configuration(scene, args.grains, 0.4, seed=0)
    _, _, reduced = grain_constants(scene)
    k = scene.k_n * math.sqrt(scene.width)
    g = scene.gravity / scene.width
    v = math.sqrt(2.0 * g * height)
    dt = 2.94 * (1.25 * 0.5 * reduced / k) ** 0.4 * v**-0.2 / 15.0
    top = height + scene.aspect_ratio + 2.0
    sim = prepare_configuration(scene, pos, ang, walls=box_walls(scene, top), gravity=True,
                                dt=dt, extent=top)
    ckpt = None if args.checkpoint == "none" else (
        "sqrt" if args.checkpoint == "sqrt" else int(args.checkpoint))

    def loss(log_mu, params, state):
        p = params.replace(mu=jnp.exp(log_mu))
        r = rollout(sim.model, p, state, args.steps, checkpoint_every=ckpt, rebuild_every=20)
        return C.proxy_volume_fraction(p, state, r.state)[0], r.stale | r.overflow

    fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
    x = jnp.asarray(math.log(0.5), sim.params.mu.dtype)
    rss0 = _rss_mib()
    t0 = time.perf_counter()
    compiled = fn.lower(x, sim.params, sim.state).compile()
    compile_s = time.perf_counter() - t0
    peak_compile = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    mem = compiled.memory_analysis()
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        (value, invalid), grad = compiled(x, sim.params, sim.state)
        jax.block_until_ready(grad)
        times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    from jaxdem.calibrate.rollout import segment_length

    return dict(steps=args.steps, checkpoint=args.checkpoint,
                segment=segment_length(args.steps, ckpt, 20), grains=args.grains,
                compile_s=compile_s, grad_s=min(times),
                temp_mib=getattr(mem, "temp_size_in_bytes", float("nan")) / 2**20,
                peak_rss_mib=peak, rss_growth_mib=peak - rss0,
                run_growth_mib=peak - peak_compile, value=float(value),
                grad=float(grad), invalid=bool(invalid), device=str(jax.devices()[0]))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, nargs="+", default=[1000, 10000])
    p.add_argument("--checkpoints", nargs="+", default=["none", "sqrt"],
                   help="'none', 'sqrt' or a segment length in steps")
    p.add_argument("--grains", type=int, default=8)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--checkpoint", default="none", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        args.steps = args.steps[0]
        print("RESULT " + json.dumps(child(args)), flush=True)
        return 0
    rows = []
    for steps in args.steps:
        for ckpt in args.checkpoints:
            cmd = [sys.executable, os.path.abspath(__file__), "--child", "--steps", str(steps),
                   "--checkpoint", ckpt, "--grains", str(args.grains), "--dtype", args.dtype,
                   "--repeat", str(args.repeat)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
            if out.returncode or not lines:
                print(f"steps={steps} checkpoint={ckpt}: failed\n{out.stderr[-2000:]}",
                      file=sys.stderr)
                continue
            rows.append(json.loads(lines[0][len("RESULT "):]))
            print(f"done: steps={steps} checkpoint={ckpt}", file=sys.stderr, flush=True)
    print(f"\nOne gradient of the centre-of-mass volume fraction w.r.t. log(mu), "
          f"{args.grains} rods settling, {args.dtype}, {rows[0]['device'] if rows else '?'}\n")
    print("| steps | checkpoint | segment | compile [s] | gradient [s] | XLA temp [MiB] "
          "| peak RSS [MiB] | RSS growth [MiB] | of which after compile [MiB] | gradient |")
    print("|---:|:---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['steps']} | {r['checkpoint']} | {r['segment'] or '-'} | {r['compile_s']:.1f} "
              f"| {r['grad_s']:.2f} | {r['temp_mib']:.1f} | {r['peak_rss_mib']:.0f} "
              f"| {r['rss_growth_mib']:.0f} | {r['run_growth_mib']:.0f} | {r['grad']:.6g}"
              f"{' (stale/overflow!)' if r['invalid'] else ''} |")
    print("\ncommand: python benchmarks/calibration.py " + " ".join(argv or sys.argv[1:]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
