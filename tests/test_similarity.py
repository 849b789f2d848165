"""Similarity rules: a softened contact with rescaled damping keeps the paper's
restitution (normal and tangential, grain-grain and grain-wall), measured by the
engine on two-body impacts (float64), and the overlap bound limits the softening.

Measured (``pytest tests/test_similarity.py -s`` prints them), paper's contact
against ``soften(paper, 50)`` (``k_n = 20``, ``gamma_t = 20.9`` 1/s), t_c / 200:

    d   target  speed [m/s]  e_n paper  e_n soft   (unscaled damping)
    2   grain   0.5          0.9963     0.9963     0.983
    2   grain   3.0          0.9974     0.9974
    10  wall    0.5          0.9904     0.9905     0.956
    10  wall    3.0          0.9933     0.9933
"""

import math

import pytest

from jaxdem.protocol.restitution import restitution
from jaxdem.protocol.similarity import largest_softening, soften
from jaxdem.protocol.scales import time_step
from jaxdem.protocol.scene import ConfigError, Scene

CASES = [(2.0, "grain"), (10.0, "wall")]
SPEEDS = (0.5, 1.0, 3.0)  # [m/s] drops of 2-10 w onto the surface, falls from the top


@pytest.mark.parametrize("aspect,target", CASES)
def test_softened_contact_keeps_the_papers_restitution(aspect, target):
    paper = Scene(aspect_ratio=aspect, dtype="float64")
    soft = soften(paper, 50.0)
    for speed in SPEEDS:
        e_paper = restitution(paper, speed, target).normal
        e_soft = restitution(soft, speed, target).normal
        print(f"\n[measured] d={aspect:g} {target} {speed} m/s: e_n paper {e_paper:.4f}, "
              f"softened {e_soft:.4f}")
        assert 0.98 < e_paper < 1.0  # the paper's nearly elastic contact
        assert e_soft == pytest.approx(e_paper, rel=1e-2)
        assert abs(e_soft - e_paper) < 2e-4  # the similarity is exact up to the step
    # the test can tell a wrong rule: damping left unscaled lowers e by more than 1 %
    e_unscaled = restitution(soften(paper, 50.0, scale_damping=False), SPEEDS[0], target).normal
    assert e_unscaled < e_paper - 1e-2


def test_softened_contact_keeps_the_tangential_restitution_of_slow_impacts():
    """Oblique impacts keep ``e_t`` while the overlap is small against the grain.

    At 0.1 m/s (30 degrees, rod onto the floor) paper and softened agree within 1 %;
    at 1 m/s tip to tip the softened contact's deeper overlap (its tip turns further
    during the longer contact) gives a lower e_t: the similarity is exact for the
    force law, not for the geometry. The README's table has both.
    """
    paper = Scene(aspect_ratio=3.0, dtype="float64")
    angle = math.radians(30.0)

    def median(scene):
        # e_t of one run jumps by up to 2 % between step sizes (the step on which the
        # Coulomb cap releases): the median of three step sizes is stable
        runs = [restitution(scene, 0.1, "wall", incidence=angle, steps_per_contact=n)
                for n in (200, 400, 800)]
        return sorted(runs, key=lambda r: r.tangential)[1]

    ref, soft = median(paper), median(soften(paper, 50.0))
    print(f"\n[measured] oblique rod onto the floor, 30 deg, 0.1 m/s: e_t paper "
          f"{ref.tangential:.4f}, softened {soft.tangential:.4f}; e_n {ref.normal:.4f} / "
          f"{soft.normal:.4f}")
    assert 0.0 < ref.tangential < 1.0  # friction reverses part of the tangential slip
    assert soft.tangential == pytest.approx(ref.tangential, rel=1e-2)
    assert soft.normal == pytest.approx(ref.normal, rel=1e-2)
    assert soft.contact_time == pytest.approx(ref.contact_time * 50.0**0.4, rel=0.1)


def test_soften_keeps_the_dimensionless_groups():
    paper = Scene(aspect_ratio=5.0, bond_number=1e3, dt=4e-7)
    soft = soften(paper, 32.0)
    assert soft.k_n == pytest.approx(paper.k_n / 32.0)
    assert soft.gamma_t == pytest.approx(paper.gamma_t / 4.0)  # 32^0.4 = 4
    assert soft.dt == pytest.approx(paper.dt * 4.0)
    for name in ("mu", "kt_over_kn", "bond_number", "cohesion_range", "gamma_n_over_gamma_t",
                 "density", "width", "aspect_ratio"):
        assert getattr(soft, name) == getattr(paper, name), name
    auto = soften(paper.replace(dt=0.0), 32.0)
    assert time_step(auto).dt == pytest.approx(time_step(paper.replace(dt=0.0)).dt * 4.0, rel=0.05)
    with pytest.raises(ConfigError, match="factor"):
        soften(paper, 0.0)


def test_largest_softening_meets_the_overlap_bound():
    scene = Scene(aspect_ratio=2.0, n_grains=200, box_width_factor=8.0)
    limit = largest_softening(scene)
    at = time_step(soften(scene, limit.factor)).max_overlap
    beyond = time_step(soften(scene, 1.01 * limit.factor)).max_overlap
    assert limit.factor > 1.0
    assert at <= limit.bound < beyond
    # the paper's strongest cohesion at d = 10 is at its bound already: no room to soften
    sticky = Scene(aspect_ratio=10.0, bond_number=1e4, n_grains=300, box_width_factor=8.0)
    assert largest_softening(sticky).factor < 1.5
