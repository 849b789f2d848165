"""Insertion modes: ``"fall"`` reproduces the fall from the top band of ``"top"``.

A grain released at rest at height ``H`` (its lowest point) passes ``h`` at
``sqrt(2 g (H - h))`` and reaches the floor at ``sqrt(2 g H)``: by hand, and the same
whether the engine simulates the whole fall (``"top"``) or starts it ``drop_height``
above the surface (``"fall"``).
"""

import math

import pytest

import jaxdem as jd
from jaxdem.protocol.model import prepare_deposition
from jaxdem.run.runner import Runner
from jaxdem.protocol.scales import box_geometry, feed_number, feed_rate, release_height
from jaxdem.protocol.scene import ConfigError

BASE = dict(aspect_ratio=2.0, n_grains=1, insert_speed=0.0, box_height=60.0, drop_height=3.0,
            dtype="float64", chunk_steps=500, max_relax_time=1.0, k_n=50.0, gamma_t=30.0)


def _flight(scene, chunks):
    """Lowest point [w] and vertical velocity [m/s] of the one grain after each of
    ``chunks`` (numbers of 500-step chunks), checked to be still in the air."""
    runner = Runner.from_simulation(prepare_deposition(scene), chunk_steps=500)
    out, done = [], 0
    for n in chunks:
        runner.advance(500 * (n - done))
        done = n
        g = runner.state.grains
        assert int(runner.state.touching[0, 0]) == 0, "the grain landed"
        lowest = (float(g.position[0, 0, 1]) - scene.half_length * abs(math.sin(float(g.angle[0, 0])))
                  - scene.radius)
        out.append((lowest, float(g.velocity[0, 0, 1]) * scene.width, done * 500 * float(runner.params.dt[0])))
    return out


def test_fall_insertion_is_the_top_insertions_fall_started_lower():
    top = jd.Scene(insertion="top", **BASE)
    fall = top.replace(insertion="fall")
    g, w, release = top.gravity, top.width, 60.0
    speed = lambda lowest: -math.sqrt(2 * g * (release - lowest) * w)  # noqa: E731
    # released at rest with its lowest point at 60 w: y(t) = 60 w - g t^2 / 2
    (y_top, v_top, t_top), = _flight(top, [60])
    assert y_top == pytest.approx(release - 0.5 * g * t_top**2 / w, abs=1e-3)
    # inserted 3 w above the empty floor at the fall's speed, then on the same curve
    v_in = speed(3.0)
    for y, v, t in _flight(fall, [1, 2]):
        assert y == pytest.approx(3.0 + (v_in * t - 0.5 * g * t * t) / w, abs=1e-3)
        assert v == pytest.approx(speed(y), rel=1e-3)
    assert v_top == pytest.approx(speed(y_top), rel=1e-3)
    print(f"\n[measured] top: {v_top:.4f} m/s at {y_top:.2f} w (by hand {speed(y_top):.4f}); "
          f"fall: {v:.4f} m/s at {y:.2f} w (by hand {speed(y):.4f})")


def test_release_speed_is_a_fall_from_higher_up():
    """Released from the top band at ``v0`` downwards: ``y(t) = H - v0 t - g t^2 / 2``,
    the fall from ``v0^2 / (2 g)`` above the band (by hand); a ``"fall"`` insertion of
    the same scene passes each height at that fall's speed."""
    v0 = 0.4  # [m/s]
    top = jd.Scene(insertion="top", release_speed=v0, **BASE)
    g, w, release = top.gravity, top.width, 60.0
    (y, v, t), = _flight(top, [30])
    assert y == pytest.approx(release - (v0 * t + 0.5 * g * t * t) / w, abs=1e-3)
    assert v == pytest.approx(-(v0 + g * t), rel=1e-4)
    speed = lambda lowest: -math.sqrt(v0 * v0 + 2 * g * (release - lowest) * w)  # noqa: E731
    for y, v, t in _flight(top.replace(insertion="fall"), [1, 2]):
        assert v == pytest.approx(speed(y), rel=1e-3)


def test_fall_insertion_geometry_and_validation():
    fall = jd.Scene(insertion="fall", **BASE)
    band, top = box_geometry(fall)
    assert band == 3.0 and release_height(fall) == 60.0 and top > 60.0
    with pytest.raises(ConfigError, match="insertion"):
        jd.Scene(insertion="drop")


def test_fall_insertion_feeds_faster_than_the_top_band_allows():
    """The band a grain passes at speed clears sooner: the same requested feed gets
    the grains in sooner than from rest at the top of the box (a box 4 d wide,
    where the room check limits the feed)."""
    common = dict(BASE, n_grains=15, feed_rate=5000.0, box_height=0.0, max_relax_time=0.0,
                  box_width_factor=4.0)
    fall = Runner.from_simulation(prepare_deposition(jd.Scene(insertion="fall", **common)),
                                  chunk_steps=500)
    while int(fall.state.feed.inserted[0]) < 15:
        fall.advance(500)
    end = int(fall.state.feed.feed_end_step[0])
    top = Runner.from_simulation(prepare_deposition(jd.Scene(insertion="top", **common)),
                                 chunk_steps=500)
    top.advance(2 * 500 * (end // 500 + 1))
    print(f"\n[measured] 15 grains inserted by step {end} (fall); "
          f"{int(top.state.feed.inserted[0])} by step {int(top.steps[0])} (top)")
    assert int(top.state.feed.inserted[0]) < 15


def test_feed_number_is_the_rise_of_the_fed_area_in_units_of_sqrt_g_d_w():
    """``feed_number = Q A / (W sqrt(g d w))``, by hand: d = 10 rods 5 mm wide (area
    ``(9 + pi/4) w^2``) in a box 8 d = 0.4 m wide, g = 10 m/s^2 (``sqrt(g d w)`` =
    ``sqrt(0.5)`` m/s): 0.1 is 115.6 grains/s. The same number feeds d = 2 grains in a
    box 20 d wide at the rate that raises their area as fast, and the deposition's
    insertion interval is the one of that rate given in grains per second."""
    rods = jd.Scene(aspect_ratio=10.0, box_width_factor=8.0, feed_number=0.1)
    by_hand = 0.1 * 0.4 * math.sqrt(0.5) / ((9.0 + math.pi / 4.0) * 5e-3 ** 2)
    assert feed_rate(rods) == pytest.approx(by_hand, rel=1e-12)
    assert by_hand == pytest.approx(115.6, abs=0.05)
    assert feed_number(rods) == pytest.approx(0.1, rel=1e-12)
    disks = jd.Scene(aspect_ratio=2.0, box_width_factor=20.0, feed_number=0.1, n_grains=4)
    rise = feed_rate(disks) * disks.grain_area * 5e-3 ** 2 / (40.0 * 5e-3)  # [m/s]
    assert rise == pytest.approx(0.1 * math.sqrt(10.0 * 2.0 * 5e-3), rel=1e-12)
    as_rate = disks.replace(feed_number=0.0, feed_rate=feed_rate(disks))
    assert (int(prepare_deposition(disks).params.feed_interval)
            == int(prepare_deposition(as_rate).params.feed_interval) > 1)
    # the default low rate, stated as a feed number: 0.079 at d = 2, 0.017 at d = 10
    assert feed_number(jd.Scene(aspect_ratio=2.0)) == pytest.approx(
        0.25 * (1.0 + math.pi / 4.0) / (math.sqrt(2.0) * 2.0 ** 2), rel=1e-12)
