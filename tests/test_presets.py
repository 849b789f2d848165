"""Presets: ``jaxdem deposit`` runs the fast protocol unless told otherwise, the
paper's parameters are one option away, and both say what a run will cost."""

import math

import numpy as np
import pytest

from jaxdem import cli
from jaxdem.protocol.model import prepare_deposition
from jaxdem.protocol.presets import SOFTENING, preset_fields, preset_scene, projection
from jaxdem.run.runner import Runner
from jaxdem.protocol.scene import ConfigError
from jaxdem.run.sweep_file import parse_sweep


def parse(*argv):
    return cli.scene_from_args(cli.build_parser().parse_args(["deposit", "--out", "x.h5", *argv]))


def test_fast_preset_is_the_papers_contact_softened_with_its_restitution():
    paper, fast = preset_scene("paper"), preset_scene("fast")
    assert paper.k_n == 1e3 and paper.gamma_t == 1e2 and paper.box_width_factor == 20.0
    assert fast.k_n == pytest.approx(paper.k_n / SOFTENING)
    assert fast.gamma_t == pytest.approx(paper.gamma_t / SOFTENING**0.4)
    for name in ("mu", "kt_over_kn", "gamma_n_over_gamma_t", "cohesion_range", "insertion",
                 "relax_threshold", "dt_fraction", "density", "width"):
        assert getattr(fast, name) == getattr(paper, name), name
    assert fast.quench_damping > 1.0 and paper.quench_damping == 1.0
    with pytest.raises(ConfigError, match="preset"):
        preset_fields("quick")


def test_fast_preset_keeps_the_papers_contact_where_grains_cohere(tmp_path):
    """Softening deepens a cohesive bond's well as s^(2/3) (the resting overlap under
    the pull): with cohesion the fast protocol keeps the paper's contact, on every
    path that builds a scene (Python, command line, sweep file)."""
    paper = preset_scene("paper")
    for bond in (1e3, 1e4):
        fast = preset_scene("fast", bond_number=bond)
        assert (fast.k_n, fast.gamma_t) == (paper.k_n, paper.gamma_t)
        assert fast.box_width_factor == 8.0 and fast.quench_damping > 1.0
        # a cohesive pile rings on its bonds: its quench starts on time, with local damping
        assert fast.quench_after > 0 and fast.quench_local_damping > 0
        # ... and twice the paper's step (the fidelity rows paper-local-cons and -dt10)
        assert fast.dt_fraction == 10.0 and paper.dt_fraction == 20.0
        assert parse("--bond", str(bond)) == fast
    assert preset_scene("fast", bond_number=0.0).k_n == pytest.approx(paper.k_n / SOFTENING)
    assert preset_scene("fast", bond_number=0.0).quench_local_damping == 0.0
    assert preset_scene("fast", bond_number=1e4, k_n=50.0).k_n == 50.0  # a field still wins
    sweep = parse_sweep('[scene]\npreset = "fast"\nn_grains = 20\n[grid]\nbond_number = [0, 1e4]\n')
    assert [s.k_n for s in sweep.scenes] == [pytest.approx(paper.k_n / SOFTENING), paper.k_n]
    assert sweep.scenes[1] == preset_scene("fast", n_grains=20, bond_number=1e4)


def test_command_line_starts_from_the_fast_preset_unless_told(tmp_path):
    assert parse() == preset_scene("fast")
    assert parse("--preset", "paper", "--aspect", "5") == preset_scene("paper", aspect_ratio=5.0)
    config = tmp_path / "s.toml"
    config.write_text('preset = "paper"\nn_grains = 50\n')
    assert parse("--config", str(config), "--mu", "0.3") == preset_scene("paper", n_grains=50,
                                                                         mu=0.3)
    assert parse("--config", str(config), "--preset", "fast") == preset_scene("fast", n_grains=50)
    bad = tmp_path / "bad.toml"
    bad.write_text('preset = "quick"\n')
    with pytest.raises(ConfigError, match="preset"):
        parse("--config", str(bad))


def test_a_feed_given_in_one_form_replaces_the_other_on_every_path(tmp_path):
    """The fast preset feeds by a feed number; a rate given on the command line, in a
    scene file, in a sweep file or to ``preset_scene`` replaces it, and a number given
    over a file's rate replaces that rate (a scene takes one form of the feed, not
    both)."""
    from jaxdem.protocol.presets import FEED_NUMBER
    from jaxdem.protocol.scales import feed_number, feed_rate

    fast = preset_scene("fast", aspect_ratio=10.0)
    assert fast.feed_rate == 0.0 and feed_number(fast) == pytest.approx(FEED_NUMBER)
    by_rate = preset_scene("fast", aspect_ratio=10.0, feed_rate=50.0)
    assert by_rate.feed_number == 0.0 and feed_rate(by_rate) == 50.0
    assert parse("--aspect", "10", "--feed-rate", "50") == by_rate
    config = tmp_path / "s.toml"
    config.write_text("aspect_ratio = 10.0\nfeed_rate = 50.0\n")
    assert parse("--config", str(config)) == by_rate
    by_number = preset_scene("fast", aspect_ratio=10.0, feed_number=0.2)
    assert by_number.feed_rate == 0.0 and feed_number(by_number) == pytest.approx(0.2)
    assert parse("--config", str(config), "--feed-number", "0.2") == by_number
    assert parse("--aspect", "10", "--feed-number", "0.2") == by_number
    sweep = parse_sweep('[scene]\npreset = "fast"\nfeed_rate = 50.0\n'
                        '[grid]\naspect_ratio = [2, 10]\n')
    assert sweep.scenes[1] == by_rate
    assert [feed_rate(s) for s in sweep.scenes] == [50.0, 50.0]
    default = parse_sweep('[scene]\npreset = "fast"\n[grid]\naspect_ratio = [2, 10]\n')
    assert [round(feed_rate(s), 1) for s in default.scenes] == [56.7, 115.6]
    with pytest.raises(ConfigError, match="feed_number"):
        preset_scene("paper", feed_rate=50.0, feed_number=0.1)


def test_projection_of_the_papers_grid_point_and_of_a_fast_run():
    paper = projection(preset_scene("paper", aspect_ratio=2.0, n_grains=6000))
    fast = projection(preset_scene("fast", aspect_ratio=3.0, n_grains=300))
    assert paper.steps > 5e7  # the slow feed over a 600 w fall at dt ~ 6e-7 s
    # the fast preset at d = 3 without cohesion: 300 grains fed at a feed number of 0.1
    # (65 grains/s, 4.6 s), the fall and 1 s of allowance at dt = t_c / 20 of the 50x
    # softened contact (3.3e-6 s): about 1.9e6 steps
    assert 1.5e6 < fast.steps < 2.5e6
    assert paper.wall > 300 * fast.wall
    assert math.isclose(paper.wall, paper.steps * 6000 / 0.5e6, rel_tol=1e-9)


def test_fast_and_paper_contact_report_the_same_deposit():
    """Smoke test: a few grains on the fast protocol and the same scene with the
    paper's contact (stiffness and damping) agree on what they report.

    Five grains alone on the floor do not relax in 0.05 s with either contact: a
    rod bouncing with the paper's restitution (0.99) comes to rest only after about
    ``2 v / (g (1 - e))``, 20 s at 1 m/s; in a pile, friction and collisions
    between grains dissipate far faster (the statistical comparison is
    ``benchmarks/protocol_fidelity.py``)."""
    # fed at 5000 grains/s (the five enter at once) to keep the test short
    common = dict(aspect_ratio=2.0, n_grains=5, seed=4, max_relax_time=0.05, chunk_steps=5000,
                  feed_rate=5000.0)
    fast = preset_scene("fast", **common)
    paper = fast.replace(k_n=1e3, gamma_t=1e2)
    reports = []
    for scene in (fast, paper):
        runner = Runner.from_simulation(prepare_deposition(scene), chunk_steps=scene.chunk_steps)
        runner.run_deposition()
        st = runner.state
        reports.append(dict(active=int(np.sum(st.grains.active)), box=float(runner.params.box_width[0]),
                            relaxed=bool(st.feed.relaxed[0]), settled=bool(st.feed.settled[0])))
    print(f"\n[measured] fast {reports[0]}, paper contact {reports[1]}")
    assert reports[0] == reports[1]
    assert reports[0]["active"] == 5 and reports[0]["box"] == 16.0


def test_overlap_warning_names_cohesion_only_where_grains_cohere():
    # the fast preset's softened contact overlaps ~2 % of w at the fall from the top of
    # the box: the warning names the impact, and cohesion only at a cohesive point
    from jaxdem.protocol.scales import time_step, warn_unstable
    for bond, cohesive in ((0.0, False), (1e4, True)):
        scene = preset_scene("fast", aspect_ratio=10.0, n_grains=31, bond_number=bond,
                             k_n=2.0)
        with pytest.warns(RuntimeWarning, match="deepest expected overlap") as caught:
            warn_unstable(scene, time_step(scene))
        text = str(caught[0].message)
        assert "impact" in text and ("cohesion" in text) == cohesive, text
