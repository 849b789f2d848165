"""Restitution of the paper's contact and of its softened variants, at the
protocol's impact speeds (the README's similarity table).

    python benchmarks/restitution_table.py [--out benchmarks/results/restitution.md]

Each entry is one two-body impact integrated by the engine (float64, no gravity,
``dt = t_c / 200``; :mod:`jaxdem.protocol.restitution`): the normal restitution
``e_n`` of a head-on impact at each speed, and the tangential restitution
``e_t`` (``-1`` smooth, ``+1`` perfectly rough) of a 30 degree oblique impact,
the median of three step sizes (one run's ``e_t`` jumps by up to 2 % with the
step on which the Coulomb cap releases). Grain-grain: two rods tip to tip;
grain-wall: a standing rod onto the floor. Impact speeds: 0.5-1 m/s for a drop
of 2-10 w onto the surface, 3-4 m/s for the fall from the top of the small boxes
of ``benchmarks/protocol_fidelity.py``, 5 m/s for the paper's 6000-grain boxes.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from jaxdem.protocol.restitution import restitution  # noqa: E402
from jaxdem.protocol.similarity import soften  # noqa: E402
from jaxdem.protocol.scene import Scene  # noqa: E402

SPEEDS = (0.5, 1.0, 3.0, 5.0)
OBLIQUE_SPEEDS = (0.1, 1.0)
CONTACTS = {
    "paper (k_n 1e3, gamma_t 100)": lambda s: s,
    "softened 10 (k_n 100, gamma_t 39.8)": lambda s: soften(s, 10.0),
    "softened 50 (k_n 20, gamma_t 20.9)": lambda s: soften(s, 50.0),
    "k_n 20, damping kept (gamma_t 100)": lambda s: soften(s, 50.0, scale_damping=False),
    "k_n 20, gamma_t 3000 (old quick grid)": lambda s: soften(s, 50.0).replace(gamma_t=3000.0),
}


def tangential(scene, speed, target):
    runs = [restitution(scene, speed, target, incidence=math.radians(30.0), steps_per_contact=n)
            for n in (200, 400, 800)]
    return sorted(r.tangential for r in runs)[1]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(HERE, "results", "restitution.md"))
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)  # the soft variants break the 1 % rule
    head = ("| contact | d | target | " + " | ".join(f"e_n {v:g} m/s" for v in SPEEDS) + " | "
            + " | ".join(f"e_t {v:g} m/s" for v in OBLIQUE_SPEEDS) + " |")
    lines = [head, "|" + "---|" * (3 + len(SPEEDS) + len(OBLIQUE_SPEEDS))]
    for name, build in CONTACTS.items():
        for d in (2.0, 10.0):
            scene = build(Scene(aspect_ratio=d, dtype="float64"))
            for target in ("grain", "wall"):
                e_n = [restitution(scene, v, target).normal for v in SPEEDS]
                e_t = [tangential(scene, v, target) for v in OBLIQUE_SPEEDS]
                lines.append(f"| {name} | {d:g} | {target} | "
                             + " | ".join(f"{e:.4f}" for e in e_n) + " | "
                             + " | ".join(f"{e:+.3f}" for e in e_t) + " |")
                print(lines[-1], flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
