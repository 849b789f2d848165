"""``jaxdem plot RESULT.h5 --movie OUT.mp4|OUT.gif``: the deposition as it happens.

One movie frame per frame of the result (:mod:`jaxdem.io.frames`; a result
without frames gives its final state as a one-frame movie): grains drawn as
stadia, coloured by orientation (``theta`` mod pi, cyclic colour map) or by
grain pressure ``tr sigma_i`` [N/m], the box walls in grey, and the simulated
time and the number of grains in the title. The frame size in pixels is
``--size WxH`` (even numbers: H.264 needs them). MP4 is written through
``imageio-ffmpeg`` (which ships its own ffmpeg; H.264), GIF through Pillow.

Host-only (numpy, matplotlib's Agg canvas); never imports jax.
"""

from __future__ import annotations

import os
import re

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from .protocol.scene import ConfigError

SUFFIXES = (".mp4", ".gif")
DPI = 100


def parse_size(text: str) -> tuple:
    """``"WxH"`` as ``(W, H)`` pixels, both even and >= 64; ConfigError naming --size."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m or int(m.group(1)) < 64 or int(m.group(2)) < 64 or int(m.group(1)) % 2 \
            or int(m.group(2)) % 2:
        raise ConfigError(f"size (--size): expected WxH in pixels, even and >= 64 (e.g. 800x600), "
                          f"got {text!r}")
    return int(m.group(1)), int(m.group(2))


def colour_values(frames: list, color: str):
    """Per-frame arrays of the colour quantity (active grains) and its limits."""
    if color == "pressure":
        values = [np.asarray(f["pressure"], float)[f["active"]] for f in frames]
        finite = np.concatenate([v[np.isfinite(v)] for v in values] + [np.zeros(1)])
        top = float(np.percentile(finite, 99)) if finite.size > 1 else 1.0
        return values, (0.0, top if top > 0 else 1.0), "viridis", r"grain pressure tr$\sigma_i$ [N/m]"
    values = [np.mod(np.asarray(f["angle"], float)[f["active"]], np.pi) for f in frames]
    return values, (0.0, np.pi), "twilight", r"orientation $\theta$ [rad]"


def render(view: dict, frames: list, j: int, values, clim, cmap, label, size) -> np.ndarray:
    """Movie frame ``j`` as an (H, W, 3) uint8 image."""
    from .plot import stadium_polygons

    f = frames[j]
    act = np.asarray(f["active"], bool)
    box_w, box_h = view["box"]
    fig = Figure(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI)
    ax = fig.add_axes([0.1, 0.1, 0.68, 0.82])  # equal aspect: the box is centred in it
    cax = fig.add_axes([0.84, 0.15, 0.03, 0.7])
    polys = stadium_polygons(np.asarray(f["position"])[act], np.asarray(f["angle"])[act],
                             np.full(int(act.sum()), view["half_length"]), view["radius"])
    coll = PolyCollection(polys, array=values[j], cmap=cmap, clim=clim, edgecolors="k",
                          linewidths=0.3)
    ax.add_collection(coll)
    ax.plot([0, 0, box_w, box_w], [box_h, 0, 0, box_h], color="0.3", lw=2.0)
    ax.set_xlim(-0.03 * box_w, 1.03 * box_w)
    ax.set_ylim(-0.03 * box_w, box_h)
    ax.set_aspect("equal")
    ax.set_xlabel(r"$x$ [$w$]")
    ax.set_ylabel(r"$y$ [$w$]")
    ax.set_title(f"t = {f['time']:.4f} s    {int(act.sum())} grains    "
                 rf"$d = {view['aspect']:g}$, $Bo_g = {view['bond']:g}$", fontsize=10)
    fig.colorbar(coll, cax=cax, label=label)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3]
    if image.shape[:2] != (size[1], size[0]):  # rounding of inches to pixels
        out = np.full((size[1], size[0], 3), 255, np.uint8)
        h, w = min(size[1], image.shape[0]), min(size[0], image.shape[1])
        out[:h, :w] = image[:h, :w]
        image = out
    return np.ascontiguousarray(image)


def write_movie(result_path: str, out: str, color: str = "orientation", point: int = 0,
                fps: float = 10.0, size=(800, 600)) -> int:
    """Draw ``point``'s frames of the result into ``out`` (.mp4 or .gif); returns the
    number of movie frames."""
    from .io.export import scene_view
    from .io.results import atomic_path, open_result

    view = scene_view(open_result(result_path), point)
    frames = view["frames"]
    values, clim, cmap, label = colour_values(frames, color)
    images = (render(view, frames, j, values, clim, cmap, label, size)
              for j in range(len(frames)))
    with atomic_path(out) as tmp:
        if out.lower().endswith(".gif"):
            from PIL import Image

            pictures = [Image.fromarray(im) for im in images]
            pictures[0].save(tmp, format="GIF", save_all=True, append_images=pictures[1:],
                             duration=max(int(round(1000.0 / fps)), 20), loop=0)
        else:
            import imageio_ffmpeg

            writer = imageio_ffmpeg.write_frames(
                tmp, size, fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=2,
                output_params=["-f", "mp4"], ffmpeg_log_level="error")
            writer.send(None)  # start ffmpeg
            try:
                for im in images:
                    writer.send(im)
            finally:
                writer.close()
    return len(frames)


def check(args) -> tuple:
    """Checks of ``plot --movie`` that need no work; (size,). ConfigError names the option."""
    import h5py

    from .io.outputs import check_output_file

    suffix = os.path.splitext(args.movie)[1].lower()
    if suffix not in SUFFIXES:
        raise ConfigError(f"movie (--movie): the file must end in .mp4 or .gif, got {args.movie}")
    needed = "imageio_ffmpeg" if suffix == ".mp4" else "PIL"
    import importlib.util

    if importlib.util.find_spec(needed) is None:
        package = "imageio-ffmpeg" if suffix == ".mp4" else "pillow"
        raise ConfigError(f"movie (--movie): {suffix} needs {package} "
                          "(pip install jaxdem[viewers])")
    size = parse_size(args.size)
    with h5py.File(args.file, "r") as f:
        n_points = int(f["aspect"].shape[0]) if f["aspect"].ndim else 1
    if not 0 <= args.point < n_points:
        raise ConfigError(f"point (--point): the result has {n_points} point(s) "
                          f"(0 to {n_points - 1}), got {args.point}")
    if not args.fps > 0:
        raise ConfigError(f"fps (--fps): must be > 0, got {args.fps}")
    check_output_file(args.movie, "movie")
    return (size,)


def main_movie(args) -> int:
    """``jaxdem plot FILE --movie OUT``: 0 written, 1 the write failed (ConfigError: 2)."""
    import sys

    from .io.outputs import reason

    (size,) = check(args)
    try:
        n = write_movie(args.file, args.movie, args.color, args.point, args.fps, size)
    except OSError as exc:
        print(f"jaxdem plot: cannot write {args.movie} ({reason(exc)})", file=sys.stderr)
        return 1
    print(f"wrote {args.movie} ({n} frames, {size[0]}x{size[1]})")
    return 0
