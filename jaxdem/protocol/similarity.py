"""Similarity rules: a softer contact that keeps the paper's dimensionless groups.

A Hertz contact with a dashpot, ``m x'' = -k x^(3/2) - gamma m x'`` (SPEC 2), is
self-similar. With the time scale ``t0 = (m / k)^(2/5) v^(-1/5)`` of an impact at
speed ``v`` and the length ``x0 = v t0``, it reads ``X'' = -X^(3/2) - (gamma t0) X'``:
the restitution coefficient depends on ``gamma t0`` alone. Softening ``k_n`` by a
factor ``s`` lengthens every contact by ``s^(2/5)``; damping rates divided by
``s^(2/5)`` keep ``gamma t0``, hence the normal restitution at every impact speed.
The tangential spring ``k_t = (k_t / k_n) k_n sqrt(delta)`` and its dashpot scale
the same way, so the tangential restitution is kept too, and so are ``mu``,
``k_t / k_n``, ``Bo_g`` and ``d_c / w``. The time step follows the contact time
(``dt = t_c / dt_fraction``), so a run costs ``s^(2/5)`` fewer steps.

What softening does change is the depth of the overlaps: under a fixed force
``F`` (weight, cohesion) ``delta = (F / k_n)^(2/3)`` grows as ``s^(2/3)``, in an
impact as ``s^(2/5)``. The bound on overlaps (1 % of ``w`` by SPEC 1) limits
``s``: :func:`largest_softening`.
"""

from __future__ import annotations

from typing import NamedTuple

from .scales import OVERLAP_RULE, time_step
from .scene import ConfigError, Scene

CONTACT_TIME_EXPONENT = 0.4  # t_c grows as s^(2/5) when k_n is divided by s


def soften(scene: Scene, factor: float, scale_damping: bool = True) -> Scene:
    """The scene with ``k_n`` divided by ``factor`` and its damping rates (and an
    explicit ``dt``) rescaled so that every impact keeps its restitution.

    Args:
        scene: the contact to soften (the paper's: ``k_n = 1e3`` N/m^1.5).
        factor: ``s > 0``; ``s > 1`` is softer (``k_n / s``), ``s < 1`` stiffer.
        scale_damping: divide ``gamma_t`` by ``s^(2/5)`` (the ratio
            ``gamma_n / gamma_t`` is kept); ``False`` keeps the damping rates and
            so changes the restitution (a trade to measure, not a similarity).
    Returns:
        A new :class:`Scene`; ``mu``, ``kt_over_kn``, ``bond_number``,
        ``cohesion_range``, masses and geometry are unchanged.
    """
    if not factor > 0:
        raise ConfigError(f"factor: the softening factor must be > 0, got {factor!r}")
    stretch = factor**CONTACT_TIME_EXPONENT
    changes = dict(k_n=scene.k_n / factor)
    if scale_damping:
        changes["gamma_t"] = scene.gamma_t / stretch
    if scene.dt > 0:
        changes["dt"] = scene.dt * stretch
    return scene.replace(**changes)


class SofteningLimit(NamedTuple):
    factor: float  # largest s keeping the deepest expected overlap under the bound
    overlap_at_scene: float  # deepest expected overlap of the given scene [w]
    bound: float  # the overlap bound [w]


def largest_softening(scene: Scene, bound: float = OVERLAP_RULE) -> SofteningLimit:
    """Largest softening ``s`` for which the deepest expected overlap of ``scene``
    (an impact at the protocol's largest speed with cohesion and weight engaged at
    once, :func:`jaxdem.protocol.scales.time_step`) stays below ``bound`` [w].

    The overlap grows monotonically with ``s``; found by bisection on ``log s``.
    ``factor < 1`` means the scene already breaks the bound (it must be stiffened).
    """
    depth = lambda s: time_step(soften(scene, s)).max_overlap  # noqa: E731
    here = depth(1.0)
    low, high = 1.0, 1.0
    if here > bound:
        while depth(low) > bound:
            low /= 2.0
    else:
        while depth(high) <= bound:
            high *= 2.0
            if high > 1e12:
                return SofteningLimit(float("inf"), here, bound)
    low, high = (low, 2.0 * low) if here > bound else (high / 2.0, high)
    for _ in range(60):
        mid = (low * high) ** 0.5
        low, high = (mid, high) if depth(mid) <= bound else (low, mid)
    return SofteningLimit(low, here, bound)
