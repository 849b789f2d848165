"""The scene: every physical and numerical parameter of a deposition, with units.

A :class:`Scene` is a frozen dataclass validated on construction, before anything
is compiled. Its TOML form is a flat table of the same field names. Units are SI
for physical inputs (metres, seconds, kilograms, newtons); lengths that describe
the geometry of the packing are in grain widths ``w`` (marked ``[w]``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, fields

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """Bad input: the message is one line naming the field."""


INTEGRATORS = ("verlet", "gear")
INSERTIONS = ("top", "surface", "fall")
COHESION_SHARING = ("pair", "contact")
TANGENTIAL_SPRINGS = ("conservative", "elongation")  # jaxdem.engine.contact.tangential_force
DTYPES = ("float32", "float64")


@dataclass(frozen=True)
class Scene:
    """A 2D deposition of spherocylinders in a box with a bottom and two side walls.

    Physical fields (SI unless marked ``[w]``, grain widths):
        aspect_ratio: ``d``, length / width, >= 1 (1 is a disk).
        bond_number: ``Bo_g = F_c / (m g)``, >= 0.
        n_grains: number of grains deposited.
        width: ``w`` [m], the grain width and the length unit of positions.
        density: areal density [kg/m^2].
        k_n: Hertz normal stiffness [N/m^1.5], ``F = k_n delta^1.5``.
        kt_over_kn: tangential stiffness ratio; ``F_t = -kt_over_kn k_n sqrt(delta) xi``.
        tangential_spring: how the spring's elongation ``xi`` follows the motion:
            ``"conservative"`` (the spring's energy changes only by the tangential
            force's work) or ``"elongation"`` (``dxi/dt = v_t``: gains energy when the
            overlap grows under a stretched spring); see
            :func:`jaxdem.engine.contact.tangential_force`.
        gamma_t: tangential damping [1/s], ``F = -gamma_t m_eff v_t``.
        gamma_n_over_gamma_t: normal damping ratio.
        mu: Coulomb friction coefficient, grain-grain and grain-wall.
        cohesion_range: ``d_c`` [w], cohesion acts while the surface gap is below it.
        cohesion_sharing: ``"pair"`` (``F_c`` once per pair, at its closest
            contact points: a smooth minimum of the gaps) or ``"contact"`` (``F_c``
            at each contact point: a rod lying on a rod is held at both ends).
        wall_cohesion: walls attract grains like grains do.
        gravity: ``g`` [m/s^2].
        box_width_factor: box width ``W = box_width_factor * d`` [w].
        box_height: height of the insertion band above the bottom [w]; 0 picks it
            from the expected pile height.
    Deposition:
        feed_rate: grains inserted per second; 0 picks ``feed_number``'s rate, or the
            default low rate where that is 0 too.
        feed_number: the feed as a dimensionless number (0: not used; set it or
            ``feed_rate``, not both): the grain area fed per second and unit box
            width, over ``sqrt(g d w)``, ``Q A / (W sqrt(g d w))`` with ``Q`` grains per
            second of area ``A``. It is the speed at which the pile's solid area
            rises, in units of the speed of a fall through a grain length (up to
            ``sqrt 2``), so the same number feeds boxes of every width and grains of
            every shape alike. Grains released at rest from the top band of a box 8 d
            wide enter at most at about 0.42 (the room check's limit, measured at d =
            2 and 10); the README's fidelity table measures how ``S`` at d = 10 depends
            on it (:func:`jaxdem.protocol.scales.feed_number`).
        insertion: ``"top"`` (released at rest from a band at the top of the box,
            as the paper), ``"surface"`` (at rest, a fixed ``drop_height`` above
            the current surface) or ``"fall"`` (``drop_height`` above the surface,
            moving down at the speed of a fall from the top band: each grain's
            flight below that height, and its impact, are the ``"top"`` ones; the
            fall through the empty box is not simulated and the band, where the
            grains are fast, clears sooner, so the room check lets a faster feed
            through).
        drop_height: [w], for ``insertion = "surface"`` and ``"fall"``.
        insert_speed: largest random initial speed [m/s].
        release_speed: downward speed added to every grain at insertion [m/s].
            From the top band it is the fall from ``v^2 / (2 g)`` higher, and the
            band, where grains would start at rest, clears sooner, so the room check
            lets a faster feed through (a faster feed: see the README's fidelity
            table); with ``"fall"`` the speed at the drop height is that fall's.
        relax_threshold: relaxed when mean kinetic energy < threshold x its
            value during feeding (the largest mean kinetic energy of the run).
        max_relax_time: simulated time allowed for relaxation [s], counted from the
            step at which every grain has landed (touched something since its
            insertion: in a tall box the last grain's fall is not relaxation time),
            at the latest from the feed's end plus twice the longest fall.
        quench_damping: once the deposit has settled (fed, every grain touching,
            kinetic energy below ``quench_threshold`` of its peak), the contact
            damping rates are multiplied by this factor (>= 1): a nearly elastic
            pile (the paper's restitution, 0.99) otherwise keeps a few rods rocking
            and vibrations that take longer to decay than the whole deposition.
            Contact damping acts on relative velocities at contacts only: a rod
            still toppling is not held back as a drag on every grain would be.
            1 (default, the paper's protocol): no quench.
        quench_threshold: kinetic energy (fraction of its peak) below which the
            quench starts; it must be above ``relax_threshold``.
        quench_after: [s] the quench also starts this long after every grain has
            landed (the first step after the feed's end at which every grain has
            touched something since its insertion, :attr:`jaxdem.engine.state.Feed.landed_step`), whatever the kinetic
            energy (0, default: no time trigger). A cohesive pile of nearly
            elastic grains rings on its bonds (kinetic energy at 1e-3 to 1e-1 of
            its peak for seconds) and never meets the threshold.
        quench_local_damping: Cundall's local non-viscous damping during the quench
            (0 <= alpha < 1; 0, default: none): each component of a grain's net
            force and its torque is scaled by ``1 - alpha sign(F v)`` (``v`` the
            velocity or angular velocity of that component), the scheme of PFC and
            YADE for reaching static equilibrium. It removes the fraction of each
            oscillation's energy that ``alpha`` sets, whatever the mode, so it
            damps what contact damping cannot: bonded clusters rocking and rolling
            as rigid bodies. A grain still accelerating under an unbalanced force
            keeps ``1 - alpha`` of it (a toppling rod slows, it does not creep as
            under a viscous drag, whose terminal speed falls with the drag). In
            an explicit configuration (``prepare_configuration``: no feed) it acts
            from the first step.
        seed: PRNG seed; the same seed reproduces a run exactly.
    Numerics:
        integrator: ``"verlet"`` (velocity Verlet) or ``"gear"`` (fifth-order
            predictor-corrector).
        dt: time step [s]; 0 picks ``t_c / dt_fraction``.
        dt_fraction: contact time over time step for the automatic ``dt``.
        dtype: ``"float32"`` or ``"float64"``.
        skin: Verlet-list skin [w].
        neighbor_capacity: neighbours per grain held by the list; 0 picks it
            from the shape, and it grows on overflow.
        chunk_steps: steps per compiled chunk between host checks.
        checkpoint_seconds: wall time between checkpoints of a long run [s].
    """

    aspect_ratio: float = 3.0
    bond_number: float = 0.0
    n_grains: int = 300
    width: float = 5e-3
    density: float = 4e-6
    k_n: float = 1e3
    kt_over_kn: float = 0.1
    tangential_spring: str = "conservative"
    gamma_t: float = 1e2
    gamma_n_over_gamma_t: float = 3.0
    mu: float = 0.5
    cohesion_range: float = 1e-4
    cohesion_sharing: str = "contact"
    wall_cohesion: bool = True
    gravity: float = 10.0
    box_width_factor: float = 20.0
    box_height: float = 0.0
    feed_rate: float = 0.0
    feed_number: float = 0.0
    insertion: str = "top"
    drop_height: float = 10.0
    insert_speed: float = 0.1
    release_speed: float = 0.0
    relax_threshold: float = 1e-6
    max_relax_time: float = 1.0
    quench_damping: float = 1.0
    quench_threshold: float = 1e-3
    quench_after: float = 0.0
    quench_local_damping: float = 0.0
    seed: int = 0
    integrator: str = "verlet"
    dt: float = 0.0
    dt_fraction: float = 20.0
    dtype: str = "float32"
    skin: float = 0.2
    neighbor_capacity: int = 0
    chunk_steps: int = 2000
    checkpoint_seconds: float = 300.0

    def __post_init__(self):
        _validate(self)

    # ---- derived geometry, in widths -------------------------------------------------
    @property
    def half_length(self) -> float:
        """Core half-length ``a`` [w]."""
        return 0.5 * (self.aspect_ratio - 1.0)

    @property
    def radius(self) -> float:
        """Disk radius ``R`` [w]."""
        return 0.5

    @property
    def grain_area(self) -> float:
        """Grain area [w^2]."""
        return (self.aspect_ratio - 1.0) + math.pi / 4.0

    @property
    def box_width(self) -> float:
        """``W`` [w]."""
        return self.box_width_factor * self.aspect_ratio

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)

    # ---- TOML ---------------------------------------------------------------------
    def to_toml(self) -> str:
        return dump_toml(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict, where: str = "scene") -> "Scene":
        return cls(**coerce_fields(cls, data, where))

    @classmethod
    def from_toml(cls, text: str, where: str = "scene") -> "Scene":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{where}: not valid TOML: {exc}") from None
        return cls.from_dict(data, where)


def coerce_fields(cls, data: dict, where: str) -> dict:
    """Check keys and types of ``data`` against the dataclass ``cls``.

    Unknown keys and wrong types raise :class:`ConfigError` naming the field.
    Integers are accepted for float fields; floats with integral value for ints.
    """
    known = {f.name: f for f in fields(cls)}
    out = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"{where}: unknown key '{key}'")
        out[key] = _coerce(key, value, known[key].type)
    return out


def _coerce(name, value, type_name):
    type_name = str(type_name)
    if type_name == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if type_name == "int":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        if isinstance(value, float) and not (math.isfinite(value) and value == int(value)):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return int(value)
    if type_name == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if type_name == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    return value


def _require(ok: bool, message: str):
    if not ok:
        raise ConfigError(message)


def _validate(s: Scene):
    for f in fields(s):
        v = getattr(s, f.name)
        kind = str(f.type)
        if kind == "float":
            _require(isinstance(v, (int, float)) and not isinstance(v, bool),
                     f"{f.name}: expected a number, got {v!r}")
            _require(math.isfinite(v), f"{f.name}: must be finite, got {v!r}")
        elif kind == "int":
            _require(isinstance(v, int) and not isinstance(v, bool),
                     f"{f.name}: expected an integer, got {v!r}")
        elif kind == "bool":
            _require(isinstance(v, bool), f"{f.name}: expected true or false, got {v!r}")
        elif kind == "str":
            _require(isinstance(v, str), f"{f.name}: expected a string, got {v!r}")
    _require(s.aspect_ratio >= 1.0, f"aspect_ratio: must be >= 1 (1 is a disk), got {s.aspect_ratio}")
    _require(s.bond_number >= 0.0, f"bond_number: must be >= 0, got {s.bond_number}")
    _require(s.n_grains >= 1, f"n_grains: must be >= 1, got {s.n_grains}")
    for name in ("width", "density", "k_n", "gravity", "box_width_factor", "dt_fraction",
                 "skin", "relax_threshold"):
        _require(getattr(s, name) > 0.0, f"{name}: must be > 0, got {getattr(s, name)}")
    for name in ("kt_over_kn", "gamma_t", "gamma_n_over_gamma_t", "mu", "cohesion_range",
                 "box_height", "feed_rate", "feed_number", "insert_speed", "release_speed",
                 "max_relax_time", "dt", "checkpoint_seconds"):
        _require(getattr(s, name) >= 0.0, f"{name}: must be >= 0, got {getattr(s, name)}")
    _require(s.feed_rate == 0.0 or s.feed_number == 0.0,
             f"feed_number: set feed_rate ({s.feed_rate} grains/s) or feed_number, not both")
    _require(s.quench_damping >= 1.0, f"quench_damping: must be >= 1, got {s.quench_damping}")
    _require(s.quench_after >= 0.0, f"quench_after: must be >= 0 [s], got {s.quench_after}")
    _require(0.0 <= s.quench_local_damping < 1.0,
             f"quench_local_damping: must be in [0, 1), got {s.quench_local_damping}")
    _require(s.quench_threshold > 0.0, f"quench_threshold: must be > 0, got {s.quench_threshold}")
    _require(s.quench_damping == 1.0 or s.quench_threshold > s.relax_threshold,
             f"quench_threshold: must be above relax_threshold ({s.relax_threshold}), "
             f"got {s.quench_threshold}")
    _require(s.drop_height > 0.0, f"drop_height: must be > 0, got {s.drop_height}")
    _require(s.box_width_factor * s.aspect_ratio > s.aspect_ratio + 1.0,
             f"box_width_factor: box narrower than a grain ({s.box_width_factor} x d)")
    _require(s.integrator in INTEGRATORS, f"integrator: must be one of {INTEGRATORS}, got {s.integrator!r}")
    _require(s.insertion in INSERTIONS, f"insertion: must be one of {INSERTIONS}, got {s.insertion!r}")
    _require(s.tangential_spring in TANGENTIAL_SPRINGS,
             f"tangential_spring: must be one of {TANGENTIAL_SPRINGS}, "
             f"got {s.tangential_spring!r}")
    _require(s.cohesion_sharing in COHESION_SHARING,
             f"cohesion_sharing: must be one of {COHESION_SHARING}, got {s.cohesion_sharing!r}")
    _require(s.dtype in DTYPES, f"dtype: must be one of {DTYPES}, got {s.dtype!r}")
    _require(s.neighbor_capacity >= 0, f"neighbor_capacity: must be >= 0, got {s.neighbor_capacity}")
    _require(s.chunk_steps >= 1, f"chunk_steps: must be >= 1, got {s.chunk_steps}")
    _require(s.seed >= 0, f"seed: must be >= 0, got {s.seed}")


def dump_toml(data: dict) -> str:
    """Write a flat (or one-level nested) dict of scalars and lists as TOML."""
    lines, tables = [], []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for name, table in tables:
        lines.append("")
        lines.append(f"[{name}]")
        for key, value in table.items():
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")
