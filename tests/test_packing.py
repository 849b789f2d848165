"""Volume fraction from the covered area: lattices with known fractions, profile, vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.analysis.packing import (covered_areas, grain_length, packing, samples_along,
                                     surface_height)
from jaxdem.protocol.shapes import contains_point
from jaxdem.engine.state import Grains


def make_grains(position, angle, half_length, n_slots=None, radius=0.5, dtype=np.float32):
    """Grains pytree for geometry-only measurements (inactive slots parked far away)."""
    position = np.asarray(position, dtype).reshape(-1, 2)
    n = position.shape[0]
    n_slots = n_slots or n
    pad = n_slots - n
    f = lambda x, fill: jnp.asarray(np.concatenate([np.asarray(x, dtype),  # noqa: E731
                                                    np.full((pad,) + np.shape(x)[1:], fill,
                                                            dtype)]))
    z = np.zeros(n, dtype)
    return Grains(
        position=f(position, -50.0), angle=f(np.broadcast_to(angle, (n,)), 0.3),
        velocity=f(np.zeros((n, 2)), 0.0), angular_velocity=f(z, 0.0),
        acceleration=f(np.zeros((n, 2)), 0.0), angular_acceleration=f(z, 0.0),
        half_length=f(np.broadcast_to(half_length, (n,)), 4.0),
        radius=f(np.full(n, radius), radius), mass=f(np.ones(n), 1.0),
        inertia=f(np.ones(n), 1.0),
        active=jnp.asarray(np.arange(n_slots) < n))


def rod_lattice(aspect, px, py, nx, ny, x0, y0):
    """Horizontal rods on a rectangular lattice: centres ``(x0 + i px, y0 + j py)``."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    pos = np.stack([x0 + px * i.ravel(), y0 + py * j.ravel()], -1)
    return pos, np.zeros(len(pos)), np.full(len(pos), 0.5 * (aspect - 1.0))


def stadium_area(a, r=0.5):
    return 4 * a * r + np.pi * r * r


packing_jit = jax.jit(packing, static_argnames=("n_bins", "n_along", "n_columns"))


def test_rod_lattice_bulk_fraction_is_exact():
    # d = 3 rods, box W = 60: bulk region x in [3, 57] (16 periods of 3.375), y from
    # 2L = 6 to the surface minus 2L = 44.75: 31 periods of 1.25.
    # The lattice is shifted so the region's edges cut through grains.
    aspect, px, py, ny = 3.0, 3.375, 1.25, 40
    pos, ang, half = rod_lattice(aspect, px, py, 17, ny, 2.0, 1.5)
    grains = make_grains(pos, ang, half)
    n_along = samples_along(grains.half_length, grains.active)
    assert n_along >= 30  # w / 10 along a rod of length 3
    result = packing_jit(grains, jnp.float32(60.0), n_bins=20, n_along=n_along)
    exact = stadium_area(1.0) / (px * py)
    x0, x1, y0, y1 = np.asarray(result.region)
    assert (x0, x1, y0) == pytest.approx((3.0, 57.0, 6.0))
    assert (y1 - y0) / py == pytest.approx(31.0, abs=1e-4)
    assert float(result.bulk) == pytest.approx(exact, rel=5e-3)
    assert float(result.bulk) == pytest.approx(exact, rel=1e-3)  # in fact much closer


def test_rod_lattice_any_window_of_whole_periods():
    pos, ang, half = rod_lattice(3.0, 3.375, 1.25, 17, 30, 2.0, 1.5)
    grains = make_grains(pos, ang, half)
    rects = jnp.asarray([[3.1, 3.1 + 8 * 3.375, 4.37, 4.37 + 12 * 1.25],
                         [10.0, 10.0 + 3.375, 7.7, 7.7 + 1.25]], jnp.float32)
    rect_area, _ = covered_areas(grains, rects, jnp.asarray([0.0, 60.0]), jnp.asarray([0.0, 40.0]),
                                 4, 32)
    exact = stadium_area(1.0) / (3.375 * 1.25)
    window = np.asarray((rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2]))
    np.testing.assert_allclose(np.asarray(rect_area) / window, exact, rtol=5e-3)


def test_disk_lattice_bulk_fraction_is_exact():
    # disks (d = 1) on a square lattice of pitch 1.2 in a box W = 20: region x in [1, 19]
    # (15 periods), y from 2 to surface - 2 = 17 periods; phi = (pi / 4) / 1.44
    pos, ang, half = rod_lattice(1.0, 1.2, 1.2, 16, 20, 0.7, 1.1)
    grains = make_grains(pos, ang, half)
    result = packing_jit(grains, jnp.float32(20.0), n_bins=10, n_along=16)
    x0, x1, y0, y1 = np.asarray(result.region)
    assert (y1 - y0) / 1.2 == pytest.approx(17.0, abs=1e-4)
    assert float(result.bulk) == pytest.approx(np.pi / 4 / 1.44, rel=5e-3)


def test_tilted_lattice_matches_grid_sampling_with_contains_point():
    # a random-angle, non-overlapping arrangement: the per-grain samples give the
    # area a direct w / 20 grid over the region measures with contains_point
    rng = np.random.default_rng(0)
    pos, _, half = rod_lattice(3.0, 3.4, 3.4, 10, 8, 1.8, 1.8)
    ang = rng.uniform(0, np.pi, len(pos))
    grains = make_grains(pos, ang, half)
    rect = np.array([2.3, 30.1, 3.7, 24.2])
    (area,), _ = covered_areas(grains, jnp.asarray(rect[None], jnp.float32),
                               jnp.asarray([0.0, 34.0]), jnp.asarray([0.0, 28.0]), 4, 32)
    h = 0.05
    gx, gy = np.meshgrid(np.arange(rect[0] + h / 2, rect[1], h),
                         np.arange(rect[2] + h / 2, rect[3], h))
    inside = np.zeros(gx.shape, bool)
    for k in range(len(pos)):
        inside |= np.asarray(contains_point(gx, gy, pos[k, 0], pos[k, 1], ang[k], half[k], 0.5))
    reference = inside.sum() * h * h
    assert float(area) == pytest.approx(reference, rel=3e-3)


def test_profile_adds_up_and_shows_the_lattice():
    aspect, px, py = 3.0, 3.375, 1.25
    pos, ang, half = rod_lattice(aspect, px, py, 17, 40, 2.0, 0.625)
    grains = make_grains(pos, ang, half, n_slots=len(pos) + 7)  # padded slots ignored
    result = packing_jit(grains, jnp.float32(60.0), n_bins=25, n_along=32)
    y_max = float(result.y_max)
    assert y_max == pytest.approx(0.625 + 39 * py + 0.5, rel=1e-6)
    x0, x1 = np.asarray(result.region)[:2]
    total = float(jnp.sum(result.profile)) * (x1 - x0) * y_max / 25
    # the bands cover the whole height: the profile integrates to the area in [x0, x1]
    _, band = covered_areas(grains, jnp.zeros((1, 4)), result.region[:2],
                            jnp.asarray([0.0, y_max]), 1, 32)
    assert total == pytest.approx(float(band[0]), rel=1e-5)
    assert float(band[0]) == pytest.approx(40 * 16 * stadium_area(1.0), rel=2e-3)
    # bands 2 w high span 1.6 periods of 1.25 w: each band scatters around phi by less
    # than the share of a partial period
    np.testing.assert_allclose(np.asarray(result.profile), stadium_area(1.0) / (px * py),
                               rtol=0.15)
    np.testing.assert_allclose(np.asarray(result.height), (np.arange(25) + 0.5) / 25, rtol=1e-6)


def test_surface_and_exclusions():
    pos, ang, half = rod_lattice(2.0, 2.5, 1.5, 8, 6, 1.5, 0.75)
    pos[3, 1] += 4.0  # one grain sticking out: y_max follows it, the surface does not
    grains = make_grains(pos, ang, half)
    lowest, mean = surface_height(grains, jnp.float32(20.0), 8)
    assert float(lowest) == pytest.approx(0.75 + 5 * 1.5 + 0.5, rel=1e-6)
    assert float(mean) > float(lowest)
    assert float(grain_length(grains)) == pytest.approx(2.0)
    result = packing_jit(grains, jnp.float32(20.0), n_bins=8, n_along=32, n_columns=8)
    assert float(result.y_max) == pytest.approx(float(jnp.max(grains.position[:, 1])) + 0.5)
    shallow = packing_jit(make_grains(pos[:8], ang[:8], half[:8]), jnp.float32(20.0), n_bins=8,
                          n_along=32, n_columns=8)
    assert np.isnan(float(shallow.bulk))  # one layer: no bulk left after the exclusions


def test_surface_under_a_bridging_rod_and_beside_a_wall():
    """Columns (2 w) narrower than a rod (10 w): a horizontal rod bridging a hole
    sets the top of every column it spans, not only its centre's; a low grain
    beside a side wall (inside the excluded side layer) is not the surface."""
    # a d = 10 rod (core 9 w, radius 0.5) lying at y = 10 over x in [10, 20];
    # under it, at x = 12.5, a disk on the floor; a row of rods at y = 10 elsewhere
    pos = [[15.0, 10.0], [12.5, 0.5], [25.0, 10.0], [35.0, 10.0], [6.0, 10.0],
           [1.0, 0.5]]  # the last: a disk on the floor against the left wall
    half = [4.5, 0.0, 4.5, 4.5, 3.5, 0.0]
    grains = make_grains(pos, 0.0, half)
    lowest, _ = surface_height(grains, jnp.float32(40.0), 20, margin=10.0)
    assert float(lowest) == pytest.approx(10.5, rel=1e-6)
    # without the margin the disk by the wall is the lowest column top
    lowest, _ = surface_height(grains, jnp.float32(40.0), 20)
    assert float(lowest) == pytest.approx(1.0, rel=1e-6)


def test_samples_along_gives_tenth_of_a_width():
    assert samples_along(np.array([4.5, 4.5]), np.array([True, True])) >= 100  # d = 10
    assert samples_along(np.array([4.5, 0.5]), np.array([False, True])) == 32  # d = 2 -> 20 -> 32


def test_vmap_equals_one_at_a_time():
    rng = np.random.default_rng(5)
    scenes = []
    for k in range(3):
        pos, _, half = rod_lattice(2.0, 2.6, 2.6, 7, 6, 1.5, 1.4 + 0.1 * k)
        scenes.append(make_grains(pos, rng.uniform(0, np.pi, len(pos)), half))
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scenes)
    widths = jnp.asarray([19.0, 19.5, 20.0], jnp.float32)
    batched = jax.jit(jax.vmap(lambda g, w: packing(g, w, 10, 32)))(stacked, widths)
    for k in range(3):
        one = packing_jit(scenes[k], widths[k], n_bins=10, n_along=32)
        for a, b in zip(batched, one):
            np.testing.assert_allclose(np.asarray(a)[k], np.asarray(b), rtol=1e-5, atol=1e-6)


def test_float64_follows_the_inputs():
    with jax.enable_x64(True):
        pos, ang, half = rod_lattice(3.0, 3.375, 1.25, 17, 40, 2.0, 1.5)
        grains = make_grains(pos, ang, half, dtype=np.float64)
        result = packing(grains, jnp.float64(60.0), 20, 32)
        assert result.bulk.dtype == jnp.float64 and result.profile.dtype == jnp.float64
        assert float(result.bulk) == pytest.approx(stadium_area(1.0) / (3.375 * 1.25), rel=1e-3)
