"""Derived scales of a scene: grain constants, box geometry, the time step and the
overlaps it is built on, and what float32 can resolve.

Internal units as in :mod:`jaxdem.protocol.model`: lengths in widths ``w``, time in s,
mass in kg, so the Hertz stiffness is ``k_n sqrt(w)`` and gravity ``g / w``.

The time step follows SPEC 3 with two corrections: a contact at a rod's tip
also turns the rod, so the effective mass of a contact is the reduced mass
``1 / (1/m + a^2/I)`` of each body, not ``m`` (for d = 10 it is 0.29 m); and the
oscillation period is taken at the deepest overlap a contact reaches (an impact
with cohesion engaged at once), not the static cohesive overlap.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

from ..engine.deposition import RELAX_FORCE
from .scene import ConfigError, Scene
from .shapes import stadium_area, stadium_inertia


class TimeStep(NamedTuple):
    contact_time: float  # t_c [s]
    impact_duration: float  # Hertz collision at the largest impact speed [s]
    oscillation_period: float  # at the largest expected overlap [s]
    dt: float  # chosen step [s]
    stable_dt: float  # above this a step is refused as unstable (warned) [s]
    impact_speed: float  # [m/s]
    max_overlap: float  # largest expected overlap [w]


def grain_constants(scene: Scene):
    """Mass [kg], inertia [kg w^2], reduced tip mass [kg] of one grain."""
    a, r = scene.half_length, scene.radius
    density_w = scene.density * scene.width**2  # kg per w^2
    mass = density_w * stadium_area(a, r)
    inertia = stadium_inertia(a, r, density_w)
    reduced = 1.0 / (1.0 / mass + a * a / inertia)
    return mass, inertia, reduced


def release_height(scene: Scene) -> float:
    """Height [w] of the band at the top of the box grains are released from at rest
    (``insertion = "top"``, and the fall ``"fall"`` reproduces): ``box_height``, or
    ``d + 4`` above the expected pile."""
    if scene.box_height > 0:
        return scene.box_height
    phi = 0.25 if scene.bond_number > 0 else 0.45
    pile = scene.n_grains * scene.grain_area / (scene.box_width * phi)
    return pile + scene.aspect_ratio + 4.0


def box_geometry(scene: Scene):
    """Insertion height (``"surface"``, ``"fall"``: above the surface) and grid top [w]."""
    phi = 0.25 if scene.bond_number > 0 else 0.45
    pile = scene.n_grains * scene.grain_area / (scene.box_width * phi)
    if scene.insertion == "surface":
        band = scene.drop_height
        top = pile + scene.drop_height + scene.aspect_ratio + 2.0
    elif scene.insertion == "fall":
        band = scene.drop_height
        top = release_height(scene) + scene.aspect_ratio + 2.0
    else:
        band = release_height(scene)
        top = band + scene.aspect_ratio + 2.0
    return band, top


FALL_MARGIN = 2.0  # the relaxation allowance's backstop: this many longest falls


def fall_steps(scene: Scene, dt: float) -> int:
    """Steps of ``FALL_MARGIN`` falls from rest at the grid's top to the floor: how long
    after the feed's end the last grain has landed at the latest (its first impact; the
    relaxation allowance counts from there, :func:`jaxdem.engine.deposition.progress`)."""
    top = box_geometry(scene)[1] * scene.width
    return math.ceil(FALL_MARGIN * math.sqrt(2.0 * top / scene.gravity) / dt)


def _fall_speed(scene: Scene) -> float:
    """``sqrt(g d w)`` [m/s], the feed number's unit of speed."""
    return math.sqrt(scene.gravity * scene.aspect_ratio * scene.width)


def feed_rate(scene: Scene) -> float:
    """Grains inserted per second: ``Scene.feed_rate``; or ``Scene.feed_number``'s rate,
    ``feed_number W sqrt(g d w) / A``; or the default low rate of a quarter of a row of
    grains (``W / d``) per fall time over one grain length."""
    if scene.feed_rate > 0:
        return scene.feed_rate
    w = scene.width
    if scene.feed_number > 0:
        return (scene.feed_number * scene.box_width * w * _fall_speed(scene)
                / (scene.grain_area * w * w))
    return 0.25 * (scene.box_width / scene.aspect_ratio) / math.sqrt(
        2.0 * scene.aspect_ratio * w / scene.gravity)


def feed_number(scene: Scene) -> float:
    """The scene's scheduled feed as a feed number, ``Q A / (W sqrt(g d w))`` (see
    :class:`Scene`): what :func:`feed_rate` schedules, which the room check may hold
    back (an 8 d box released from the top band takes at most about 0.42)."""
    w = scene.width
    return (feed_rate(scene) * scene.grain_area * w * w
            / (scene.box_width * w * _fall_speed(scene)))


def dynamic_overlap(k: float, force: float, m_pair: float, speed: float) -> float:
    """Deepest overlap [w] of a Hertz contact hit at ``speed`` [w/s] under a force
    ``force`` [kg w/s^2] engaged at once (cohesion plus weight).

    Energy balance ``(2/5) k delta^(5/2) = force delta + m_pair speed^2 / 2``: a
    suddenly engaged force alone overshoots its static overlap
    ``(force / k)^(2/3)`` by ``2.5^(2/3) = 1.84``.
    """
    low, high = 0.0, 1.0
    excess = lambda d: 0.4 * k * d**2.5 - force * d - 0.5 * m_pair * speed * speed  # noqa: E731
    while excess(high) < 0:
        high *= 2.0
    for _ in range(100):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if excess(mid) < 0 else (low, mid)
    return high


def time_step(scene: Scene) -> TimeStep:
    """Contact time and default ``dt`` (SPEC 3, with rotation in the effective mass).

    The oscillation period is taken at the deepest overlap a contact reaches:
    an impact at the largest expected speed with cohesion and weight engaged at
    once (:func:`dynamic_overlap`), not the static cohesive overlap.
    """
    w, g = scene.width, scene.gravity
    k = scene.k_n * math.sqrt(w)
    mass, _, reduced = grain_constants(scene)
    m_pair = 0.5 * reduced
    band, top = box_geometry(scene)
    fall = scene.drop_height if scene.insertion == "surface" else release_height(scene)
    v0 = scene.release_speed / w  # [w/s]
    v = math.sqrt(2.0 * (g / w) * fall + v0 * v0) + math.sqrt(2.0) * scene.insert_speed / w
    impact = 2.94 * (1.25 * m_pair / k) ** 0.4 * v**-0.2
    d_max = dynamic_overlap(k, (scene.bond_number + 1.0) * mass * (g / w), m_pair, v)
    period = 2.0 * math.pi * math.sqrt(m_pair / (1.5 * k * math.sqrt(d_max)))
    t_c = min(impact, period)
    dt = scene.dt if scene.dt > 0 else t_c / scene.dt_fraction
    return TimeStep(t_c, impact, period, dt, t_c / 10.0, v * w, d_max)


def float32_spacing(top: float) -> float:
    """Distance between neighbouring float32 numbers near ``top`` [w]."""
    return 2.0 ** (math.floor(math.log2(max(top, 1.0))) - 23)


def resting_overlap(scene: Scene) -> float:
    """Overlap under one grain's weight, ``(m g / k_n)^(2/3)`` [w]."""
    mass, _, _ = grain_constants(scene)
    return (mass * (scene.gravity / scene.width) / (scene.k_n * math.sqrt(scene.width))) ** (2 / 3)


def relax_force(scene: Scene, top: float) -> float:
    """Largest net force [m g] a relaxed grain may feel: ``RELAX_FORCE`` (1e-2), or in
    float32 the force noise of round-off, ``10 x spacing / resting overlap`` at the
    top of the box (a contact's stiffness times the coordinate spacing, over the
    weight, for a few contacts), whichever is larger."""
    if scene.dtype != "float32":
        return RELAX_FORCE
    return max(RELAX_FORCE, 10.0 * float32_spacing(top) / resting_overlap(scene))


def check_precision(scene: Scene, top: float):
    """float32 must resolve overlaps and the cohesion range at the top of the box.

    Refuses (``ConfigError``) a float32 scene whose coordinate spacing at the top
    of the box exceeds a quarter of the cohesion range, or 1e-4 w. Warns when the
    spacing exceeds a twentieth of the resting overlap under one grain's weight:
    the packing geometry is then fine, but the static contact forces (stresses,
    force balance) are not resolved.
    """
    if scene.dtype != "float32":
        return
    spacing = float32_spacing(top)
    need = scene.cohesion_range / 4.0 if scene.bond_number > 0 else 1e-4
    if spacing > need:
        raise ConfigError(
            f"dtype: float32 spacing {spacing:.2g} w at height {top:.0f} w cannot resolve "
            f"{'the cohesion range' if scene.bond_number > 0 else 'overlaps'} "
            f"({need:.2g} w); use dtype = \"float64\"")
    rest = resting_overlap(scene)
    if spacing > rest / 20.0:
        warnings.warn(
            f"dtype: float32 spacing {spacing:.2g} w at height {top:.0f} w is above 1/20 of the "
            f"resting overlap {rest:.2g} w: positions and packing are resolved, contact forces "
            "and stresses are not; use dtype = \"float64\" for stress measurements",
            RuntimeWarning, stacklevel=3)


OVERLAP_RULE = 0.01  # [w] the deepest expected overlap should stay below 1 % of a width
_SOFT_WARNED = set()  # scenes warned about the overlap rule (once per process and scene)


def warn_unstable(scene: Scene, ts: TimeStep, dt: float = 0.0):
    """Warn when the time step (``dt`` if given, else ``Scene.dt``) exceeds the stable
    limit, and when the deepest expected overlap breaks the 1 % rule (SPEC 1)."""
    if ts.max_overlap > OVERLAP_RULE and scene not in _SOFT_WARNED:
        _SOFT_WARNED.add(scene)
        cause = "an impact at the largest expected speed" + (
            " with cohesion engaged at once" if scene.bond_number > 0 else "")
        warnings.warn(
            f"k_n: the deepest expected overlap {ts.max_overlap:.2g} w ({cause}) exceeds "
            f"1 % of a width: grains are softer than hard grains", RuntimeWarning, stacklevel=3)
    dt = dt or scene.dt
    if dt > 0 and dt > ts.stable_dt:
        warnings.warn(
            f"dt: {dt:.3g} s is above the stable limit {ts.stable_dt:.3g} s "
            f"(contact time {ts.contact_time:.3g} s / 10)", RuntimeWarning, stacklevel=3)
