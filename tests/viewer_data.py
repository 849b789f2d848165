"""A small result file with frames written by hand (no simulation): what the
viewer tests (export, movie) read."""

import numpy as np

from jaxdem.io import frames, results as io
from jaxdem.protocol.scene import Scene

SCENE = Scene(aspect_ratio=3.0, n_grains=6, box_width_factor=4.0)
N = 6  # grain slots


def frame_list(k: int = 3, seed: int = 0) -> list:
    """``k`` frames: grain ``j`` of frame ``f`` is active when ``j <= f + 3``, one contact."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(k):
        active = np.arange(N) <= f + 3
        out.append({
            "step": 100 * (f + 1),
            "position": np.where(active[:, None], rng.uniform(1, 11, (N, 2)), -10.0)
            .astype(np.float32),
            "angle": rng.uniform(0, np.pi, N).astype(np.float32),
            "velocity": rng.normal(size=(N, 2)).astype(np.float32),
            "angular_velocity": rng.normal(size=N).astype(np.float32),
            "active": active, "pressure": rng.uniform(0, 2, N).astype(np.float32),
            "contact_pair": np.array([[0, 1], [1, N]], np.int32),
            "contact_point": np.array([[2.0, 2.0], [3.0, 0.0]], np.float32),
            "contact_force": np.array([1e-3, 2e-3], np.float32)})
    return out


def write(path: str, k: int = 3, with_frames: bool = True) -> list:
    """A one-point result at ``path`` whose final state is the last frame."""
    fl = frame_list(k)
    last = fl[-1]
    io.write_result(
        path, config=SCENE, aspect=[SCENE.aspect_ratio], bond=[0.0],
        position=last["position"][None], angle=last["angle"][None],
        active=last["active"][None], relaxed=[True], steps=[last["step"]], dt=1e-5,
        wall_seconds=1.0, width=SCENE.width,
        frames=frames.pack([fl], [1e-5], [100]) if with_frames else None)
    return fl
