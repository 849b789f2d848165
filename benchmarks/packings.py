"""Dense settled-like packings for benchmarks: brick-stacked horizontal rods.

Rows of horizontal rods one width apart (in light contact), each row shifted by
half a rod, with small random tilts so nothing is exactly parallel. Every rod
touches two rods above, two below and its row neighbours, like a settled
non-cohesive pile of elongated grains.
"""

from __future__ import annotations

import numpy as np


def brick_packing(n_grains: int, aspect_ratio: float, box_width_factor: float = 20.0,
                  overlap: float = 1e-3, gap: float = 0.05, tilt: float = 0.01, seed: int = 0):
    """Positions (N, 2) [w] and angles (N,) of a brick stack inside ``[0, W]``."""
    rng = np.random.default_rng(seed)
    d = aspect_ratio
    width = box_width_factor * d
    per_row = max(1, int((width - gap) // (d + gap)))
    pos = []
    r = 0
    while len(pos) < n_grains:
        shift = 0.5 * (d + gap) if r % 2 else 0.0
        for c in range(per_row):
            x = gap + 0.5 * d + c * (d + gap) + shift
            if x + 0.5 * d <= width - gap:
                pos.append((x, 0.5 - overlap + r * (1.0 - overlap)))
        r += 1
    pos = np.array(pos[:n_grains])
    angle = rng.uniform(-tilt, tilt, size=len(pos)) / d
    return pos, angle, width
