"""Named protocols: the paper's parameters and the fast protocol that keeps their
dimensionless groups, and what a run of each is projected to cost.

``Scene()`` is the paper's contact and insertion (its field defaults). The fast
protocol is, without cohesion, the paper's contact softened 50 times by the
similarity rules (:func:`jaxdem.protocol.similarity.soften`: ``k_n = 20``
N/m^1.5, damping rates divided by ``50^(2/5) = 4.78``, so the restitution of
every impact is the paper's, 0.99+), and with cohesion the paper's contact
itself (:func:`contact_softening`); in both, grains released at the top of the
box as in the paper, a box 8 d wide instead of 20 d whose side walls do not attract
grains, a feed number of 0.1 (``Scene.feed_number``, ``FEED_NUMBER``), relaxation
to 1e-6 of the peak kinetic energy within the paper's 1 s of the last grain's landing
(the fall from the top of the box is not counted), then a quench (contact damping x 100
once settled) until the pile is static. A cohesive pile never meets the quench's kinetic
threshold (its bonds ring), so with cohesion the quench starts 0.05 s after every
grain has landed (touched something since its insertion) at the latest and adds
Cundall's local damping, and the step is ``t_c / 10`` instead of the paper's ``t_c /
20`` (``COHESIVE``). What each of these trades does to the paper's observables is
measured in ``benchmarks/protocol_fidelity.py`` (the README's fidelity table).

    preset_scene("fast", aspect_ratio=10.0, bond_number=1e4)
    preset_scene("paper", n_grains=6000)
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .scales import box_geometry, feed_rate, time_step
from .scene import ConfigError, Scene
from .similarity import soften

SOFTENING = 50.0  # the fast protocol's k_n = 1e3 / 50 = 20 N/m^1.5 (non-cohesive points)

PAPER = dict(k_n=1e3, kt_over_kn=0.1, gamma_t=1e2, gamma_n_over_gamma_t=3.0,
             cohesion_range=1e-4, gravity=10.0, box_width_factor=20.0, insertion="top",
             feed_rate=0.0, relax_threshold=1e-6, max_relax_time=1.0, dt_fraction=20.0,
             quench_damping=1.0, dtype="float64")

# what the fast protocol changes besides the contact (same at every point). The side
# walls do not attract grains (the paper's do): in a box 8 d wide, grains released at
# the top stick to cohesive walls on their way down and bridge the box (a d = 10, Bo_g =
# 1e4 pile of 294 rods grew into the insertion band); every fidelity row ran so.
#
# The feed: a feed number of 0.1, about a quarter of what the room check lets through at
# the top band of an 8 d box (0.42 at d = 2 and 10). The order of long rods follows the
# feed down to about that rate and no further (fidelity rows fast-cons, -halffeed,
# -quarterfeed, -eighthfeed at d = 10 without cohesion: S +0.33, +0.54, +0.65, +0.66; the
# paper's contact +0.04, +0.42, +0.58 over the first three), so at 0.1 the packing no longer
# depends on the feed, and it brings every cohesive d = 10 fidelity pile to rest (3 of 3,
# 0 of 3 room-limited). The other way to flat long rods, the paper's 20 d box at the
# room-limited feed (paper-cons-w20: S +0.31), costs as many rod-steps, only just meets
# S >= 0.25, and was not measured with cohesion. The relaxation allowance is the paper's
# 1 s (PAPER), no longer 0.4 s: at a feed number of 0.1 the quick grid's d = 10 pile
# without cohesion came to rest 0.2 s after the 0.4 s.
FEED_NUMBER = 0.1
FAST_PROTOCOL = dict(box_width_factor=8.0, feed_rate=0.0, feed_number=FEED_NUMBER,
                     quench_damping=100.0, wall_cohesion=False)

# what the fast protocol adds where grains cohere (Bo_g > 0): the quench at the latest
# 0.05 s after every grain has landed (Feed.landed_step), with Cundall's local damping 0.7
# beside the contact damping. Measured on 40 rods, d = 10, Bo_g = 1e4, the paper's contact,
# three seeds (benchmarks/cohesive_relaxation.py): static 3 of 3 (217,000-436,000 steps
# after the quench started) against 0 of 3 with the contact quench alone (0.10-0.22 m g at
# the limit); with the elongation spring of before, 2 of 3 (README, Protocols). quench_after counted
# before from the feed's end plus the longest fall from the insertion band: 0.40 s in a
# tall box of 300 rods at d = 10, which put the trigger after the 0.4 s allowance (then
# counted from the feed's end too; it counts from the last landing since).
# dt = t_c / 10 at cohesive points: the fidelity rows paper-local-cons (t_c / 20) and
# paper-local-cons-dt10 agree within their seed scatter at d = 2 (3 seeds each) and d = 10
# (2 and 3 seeds), in half the steps (README, fidelity table); one impact's e_n is unchanged
# to 1e-3, its e_t moves from +0.14 to +0.21 at d = 2, 1 m/s (+0.12 at t_c / 200).
# Without cohesion the softened contact is long already and keeps the paper's t_c / 20.
COHESIVE = dict(quench_after=0.05, quench_local_damping=0.7, dt_fraction=10.0)


def contact_softening(name: str, bond_number: float) -> float:
    """The factor ``s`` by which a preset softens the paper's contact at ``bond_number``.

    ``"fast"``: ``SOFTENING`` without cohesion, 1 (the paper's contact) with it. A
    cohesive contact is not self-similar: the work to pull a bond apart from rest is
    ``F_c (0.9 d_c + 0.6 delta_eq)`` with ``delta_eq = (F_c / k_n)^(2/3)`` the resting
    overlap under the pull, which for the paper's grains is 10-40 times ``d_c``, so
    the well deepens as ``s^(2/3)``. Measured at d = 2, Bo_g = 1e4 (README, fidelity
    table): 10x softened, phi 0.566 +- 0.077 against the paper contact's 0.653 +-
    0.014 (three seeds, none static); 50x softened, the pile still rings at its limit
    (phi 0.48, one seed).
    """
    return SOFTENING if name == "fast" and bond_number == 0 else 1.0


def preset_fields(name: str, bond_number: float = 0.0) -> dict:
    """The Scene fields a preset sets at ``bond_number`` (a copy)."""
    if name not in PRESETS:
        raise ConfigError(f"preset: expected one of {tuple(PRESETS)}, got {name!r}")
    fields = dict(PRESETS[name])
    if name == "fast" and bond_number > 0:
        fields.update(COHESIVE)
    factor = contact_softening(name, bond_number)
    if factor != 1.0:
        soft = soften(Scene(**fields), factor)
        fields.update(k_n=soft.k_n, gamma_t=soft.gamma_t)
    return fields


PRESETS = {"paper": PAPER, "fast": dict(PAPER, **FAST_PROTOCOL)}

# the two forms of a scene's feed (Scene: set one, not both)
_FEED_FORMS = (("feed_rate", "feed_number"), ("feed_number", "feed_rate"))


def overridden(preset: dict, fields: dict) -> dict:
    """A preset's fields with ``fields`` over them. A feed given in one form (grains per
    second or feed number) replaces the preset's feed in the other form too."""
    merged = {**preset, **fields}
    for form, other in _FEED_FORMS:
        if form in fields and other not in fields:
            merged[other] = 0.0
    return merged


def preset_scene(name: str, **fields) -> Scene:
    """A :class:`Scene` from a preset, ``fields`` overriding it."""
    bond = fields.get("bond_number", 0.0)
    bond = bond if isinstance(bond, (int, float)) else 0.0  # Scene names a bad value
    return Scene(**overridden(preset_fields(name, bond), fields))


# ---- what a run costs ---------------------------------------------------------------

# float64 rod-steps per second of one deposition on the 2-core machine the README
# measures on (benchmarks/step.py: float32 0.6-0.86 M rod-steps/s over N = 1,000-6,000,
# divided by the measured float64 cost 1.46x); float32 runs about 1.46x faster
ROD_STEPS_PER_SECOND = 0.5e6
_FLOAT32_GAIN = 1.46
_ROOM_LIMITED_FEED = 250.0  # [grains/s] insertions the room check lets through in an 8 d box
# ... when the grains enter at the speed of the fall ("fall": 120 grains at d = 2 in 0.078 s)
_ROOM_LIMITED_FALL_FEED = 1500.0


class Projection(NamedTuple):
    steps: int  # projected steps to the end of relaxation
    simulated: float  # [s] feed, fall and relaxation
    wall: float  # [s] at ROD_STEPS_PER_SECOND (a projection, not a measurement)


def projection(scene: Scene) -> Projection:
    """Projected steps and wall time of one deposition: feeding at the scene's rate
    (or the room-limited one, whichever is lower), the fall from the insertion band,
    and the whole relaxation allowance ``max_relax_time`` (an upper bound)."""
    ts = time_step(scene)
    w, g = scene.width, scene.gravity
    room = _ROOM_LIMITED_FALL_FEED if scene.insertion == "fall" else _ROOM_LIMITED_FEED
    rate = min(feed_rate(scene), room * scene.box_width_factor / 8.0)
    band, _ = box_geometry(scene)
    fall = math.sqrt(2.0 * band * w / g)
    simulated = scene.n_grains / rate + fall + scene.max_relax_time
    steps = int(math.ceil(simulated / ts.dt))
    speed = ROD_STEPS_PER_SECOND * (_FLOAT32_GAIN if scene.dtype == "float32" else 1.0)
    return Projection(steps, simulated, steps * scene.n_grains / speed)
