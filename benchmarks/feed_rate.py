"""How fast the top insertion feeds when the room check limits it, against the release speed.

    python benchmarks/feed_rate.py --aspect 2 --speeds 0 0.25 0.5 1.0
    python benchmarks/feed_rate.py --aspect 10 --speeds 0 0.5 1.0

The scene is the fidelity table's ``fast-cons`` point at ``Bo_g = 0`` (seed 1, W = 8 d,
120 grains at d = 2, 300 at d = 10, asked for 5000 grains/s), grains released from the
band at the top of the box with ``Scene.release_speed`` downwards. The run stops once
every grain is in (or after 2 s simulated) and prints the simulated time the feed took
and the rate it amounts to: the rate the room check lets through, since the band only
clears as fast as its grains fall out of it. ``protocol_fidelity.HALF_FEED`` is half
of the rates at rest.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from protocol_fidelity import scene_for  # noqa: E402

from jaxdem.protocol.model import prepare_deposition  # noqa: E402
from jaxdem.run.runner import Runner  # noqa: E402

CHUNK = 4000  # steps between looks at the feed


def feed_time(d: float, speed: float, limit: float = 2.0):
    """(grains, simulated seconds to insert them all, seconds to insert half, the extra
    fall ``v^2 / (2 g)`` the speed amounts to [w])."""
    scene = scene_for("fast-cons", d, 0.0, 1).replace(release_speed=speed)
    runner = Runner.from_simulation(prepare_deposition(scene), chunk_steps=CHUNK)
    dt = float(runner.params.dt[0])
    half = None
    while int(runner.state.feed.inserted[0]) < scene.n_grains and int(runner.steps[0]) * dt < limit:
        runner.advance(CHUNK)
        if half is None and int(runner.state.feed.inserted[0]) >= scene.n_grains // 2:
            half = int(runner.steps[0]) * dt
    extra = speed * speed / (2.0 * scene.gravity) / scene.width
    return scene.n_grains, int(runner.steps[0]) * dt, half, extra


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--aspect", type=float, default=2.0, choices=(2.0, 10.0))
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.0, 0.5])
    args = ap.parse_args(argv)
    print("| d | release speed [m/s] | extra fall v^2/2g [w] | grains | feed [s] | rate [1/s] "
          "| half in [s] |")
    print("|---|---|---|---|---|---|---|")
    for v in args.speeds:
        n, t, half, extra = feed_time(args.aspect, v)
        print(f"| {args.aspect:g} | {v:g} | {extra:.1f} | {n} | {t:.3f} | {n / t:.0f} | {half:.3f} |",
              flush=True)


if __name__ == "__main__":
    main()
