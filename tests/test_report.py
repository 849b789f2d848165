"""The findings report (jaxdem.report) on constructed result files: no simulation.

Each file is a grid of points with analytic distributions: ``f(theta) =
(1 + a cos 2 theta) / pi`` (so ``S = a / 2``) and a major principal stress
direction ``P(phi) = (1 - b cos 2 phi) / pi`` (``b > 0``: vertical).
"""

import io as textio
import json
import math

import jax.monitoring
import numpy as np
import pytest

from jaxdem import cli, report
from jaxdem.io import results as io

GRID_D = (2.0, 5.0, 10.0)
GRID_BO = (0.0, 1e3, 1e4)
FLAT = {0.0: 0.8, 1e3: 0.4, 1e4: 0.1}  # a at d = 10: flat rods, flatter with Bo_g
VERTICAL = {0.0: 0.6, 1e3: 0.3, 1e4: 0.05}  # b: principal stress vertical at Bo_g = 0


def binned(amplitude: float, n_bins: int = 18, sign: float = 1.0) -> np.ndarray:
    """Bin averages of ``(1 + sign amplitude cos 2 x) / pi`` on [0, pi), (n_bins,) [1/rad]."""
    edges = np.linspace(0.0, math.pi, n_bins + 1)
    width = math.pi / n_bins
    mean_cos = (np.sin(2 * edges[1:]) - np.sin(2 * edges[:-1])) / (2 * width)
    return (1 + sign * amplitude * mean_cos) / math.pi


def point(d, bo, n=6000, **over) -> dict:
    """One grid point that agrees with every finding, with ``over`` replacing values."""
    i = GRID_BO.index(bo) if bo in GRID_BO else 1
    p = dict(d=d, bo=bo, n=n, phi=0.85 - 0.01 * d - 0.05 * i, relaxed=True,
             a=FLAT.get(bo, 0.3) if d == 10 else 0.3 - 0.1 * i, b=VERTICAL.get(bo, 0.3),
             hs=np.nan, sm=np.nan)
    if d == 10 and bo == 0:
        p.update(hs=1.0, sm=100.0)
    if d == 10 and bo == 1e4:
        p.update(hs=0.5, sm=50.0)
    p.update(over)
    return p


def grid(ds=GRID_D, bos=GRID_BO, n=6000, changes=None) -> list:
    """All points of ``ds x bos``; ``changes[(d, bo)]`` replaces values of one point."""
    changes = changes or {}
    return [point(d, bo, n, **changes.get((d, bo), {})) for d in ds for bo in bos]


def write(path, points, bulk=None) -> str:
    """A result file of ``points`` (:func:`point` dicts); ``bulk`` adds a bulk region [w]."""
    b, slots = len(points), max(p["n"] for p in points)
    active = np.arange(slots)[None, :] < np.array([p["n"] for p in points])[:, None]
    position = np.zeros((b, slots, 2))
    position[..., 0] = np.linspace(0.0, 10.0, slots)
    m = {
        "packing_fraction": [p["phi"] for p in points], "order": [p["a"] / 2 for p in points],
        "orientation_hist": np.stack([binned(p["a"]) for p in points]),
        "orientation_bins": np.linspace(0, math.pi, 19),
        "principal_hist": np.stack([binned(p["b"], sign=-1.0) for p in points]),
        "principal_bins": np.linspace(0, math.pi, 19),
        "janssen_sigma_m": [p["sm"] for p in points],
        "janssen_hs_over_w": [p["hs"] for p in points],
        "n_grains": [p["n"] for p in points],
        "density_profile": np.full((b, 4), 0.8), "density_depth": np.linspace(0, 1, 4),
        "pressure_profile": np.ones((b, 4)), "pressure_depth": np.linspace(0.1, 0.4, 4),
    }
    if bulk is not None:
        m["bulk_region"] = np.tile(np.asarray(bulk, float), (b, 1))
    io.write_result(str(path), config="[grid]\n", aspect=[p["d"] for p in points],
                    bond=[p["bo"] for p in points], position=position, angle=np.zeros((b, slots)),
                    active=active, relaxed=[p["relaxed"] for p in points], steps=np.ones(b),
                    dt=1e-5, wall_seconds=1.0, width=1e-3,
                    measurements={k: np.asarray(v) for k, v in m.items()})
    return str(path)


def verdicts(path) -> dict:
    return {f.number: f for f in report.findings(report.read(path))}


def test_every_finding_passes_and_the_command_prints_six_pass(tmp_path, capsys):
    path = write(tmp_path / "pass.h5", grid())
    assert cli.main(["report", path]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == 6 and all("| PASS: " in r for r in rows), out
    assert "findings: 6 PASS, 0 FAIL, 0 UNDECIDED of 6" in out


FAILS = {
    1: {(10.0, 0.0): dict(phi=0.95)},  # phi rises with d at Bo_g = 0
    2: {(5.0, 1e4): dict(phi=0.9)},  # phi rises with Bo_g at d = 5
    3: {(10.0, 0.0): dict(a=0.3)},  # S = 0.15 < 0.25
    4: {(10.0, 1e4): dict(a=0.9)},  # fewer standing rods under cohesion
    5: {(10.0, 1e4): dict(b=0.9)},  # principal stress more vertical under cohesion
    6: {(10.0, 1e4): dict(hs=1.5)},  # h_s/W larger under cohesion
}


@pytest.mark.parametrize("number", sorted(FAILS))
def test_a_failing_finding_prints_fail_in_its_row(tmp_path, capsys, number):
    path = write(tmp_path / "fail.h5", grid(changes=FAILS[number]))
    assert verdicts(path)[number].verdict == "FAIL"
    report.print_report(path, stream=textio.StringIO())
    assert report.main([path]) == 0
    out = capsys.readouterr().out.splitlines()
    row = [line for line in out if line.startswith(f"| {number} |")]
    assert len(row) == 1 and "| FAIL: " in row[0]


def test_a_grid_without_long_rods_leaves_3_to_6_undecided(tmp_path):
    found = verdicts(write(tmp_path / "short.h5", grid(ds=(2.0, 5.0))))
    assert found[1].verdict == found[2].verdict == "PASS"
    for k in (3, 4, 5, 6):
        assert found[k].verdict == "UNDECIDED" and "d=10" in found[k].reason, found[k]


def test_too_few_grains_is_undecided_with_the_grain_count(tmp_path):
    found = verdicts(write(tmp_path / "few.h5", grid(n=40)))
    for k in (1, 2, 3, 4, 5):
        assert found[k].verdict == "UNDECIDED", found[k]
    assert "N = 40" in found[1].reason and "se" in found[3].reason


@pytest.mark.parametrize("phi", [np.nan, 0.8])
def test_a_tiny_shaped_grid_names_what_it_cannot_decide(tmp_path, phi):
    points = grid(ds=(2.0, 3.0), bos=(0.0, 1e3), n=40,
                  changes={k: dict(phi=phi) for k in [(2.0, 0.0), (2.0, 1e3), (3.0, 0.0),
                                                      (3.0, 1e3)]})
    found = verdicts(write(tmp_path / "tiny.h5", points))
    assert all(f.verdict == "UNDECIDED" for f in found.values())
    why = "NaN" if np.isnan(phi) else "N = 40"
    assert why in found[1].reason and why in found[2].reason
    assert all("d=10" in found[k].reason for k in (3, 4, 5, 6))


def test_unrelaxed_and_unresolved_points_are_undecided(tmp_path):
    found = verdicts(write(tmp_path / "open.h5", grid(changes={
        (10.0, 0.0): dict(relaxed=False), (10.0, 1e4): dict(hs=np.nan)})))
    assert found[3].verdict == "UNDECIDED" and "did not relax" in found[3].reason
    assert found[6].verdict == "UNDECIDED"


def test_janssen_unresolved_is_undecided(tmp_path):
    found = verdicts(write(tmp_path / "shallow.h5", grid(changes={(10.0, 1e4): dict(hs=np.nan)})))
    assert found[6].verdict == "UNDECIDED" and "not resolved" in found[6].reason


def test_repeated_points_pool_and_bulk_grains_count(tmp_path):
    points = grid(n=3000)
    assert all(f.verdict == "PASS" for f in verdicts(write(tmp_path / "x2.h5", points + points))
               .values())
    data = report.read(write(tmp_path / "bulk.h5", grid(ds=(2.0,), bos=(0.0,), n=100),
                             bulk=[0.0, 5.0, -1.0, 1.0]))
    p = report.grid_points(data)[(2.0, 0.0)]
    assert p.n == 100 and p.n_bulk == 50


def test_json_output(tmp_path, capsys):
    path = write(tmp_path / "pass.h5", grid())
    out = tmp_path / "findings.json"
    assert report.main([path, "--json", str(out)]) == 0
    content = json.loads(out.read_text())
    assert [f["verdict"] for f in content["findings"]] == ["PASS"] * 6
    assert content["summary"].startswith("findings: 6 PASS")


@pytest.fixture
def compiles():
    """The jax compilations while the test runs (the report must do none)."""
    events = []

    def listener(event, duration, **kwargs):
        if event.startswith("/jax/core/compile"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    yield events
    jax.monitoring.unregister_event_duration_listener(listener)


def test_bad_input_exits_2_with_one_line_and_compiles_nothing(tmp_path, capsys, compiles):
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    bare = tmp_path / "bare.h5"
    io.write_result(str(bare), config="", aspect=[2.0], bond=[0.0], position=np.zeros((1, 2, 2)),
                    angle=np.zeros((1, 2)), active=np.ones((1, 2), bool), relaxed=[True],
                    steps=[1], dt=1e-5, wall_seconds=0.0, width=1e-3)
    good = write(tmp_path / "pass.h5", grid(ds=(2.0,), bos=(0.0,)))
    cases = [([str(tmp_path / "missing.h5")], "missing.h5"), ([str(junk)], "junk.h5"),
             ([str(bare)], "bare.h5"), ([good, "--json", str(tmp_path / "a" / "b" / "c.json")],
                                        "--json"), ([], "file")]
    for argv, named in cases:
        assert cli.main(["report"] + argv) == 2, argv
        out, err = capsys.readouterr()
        assert out == "" and len(err.strip().splitlines()) == 1 and named in err, (argv, err)
    assert compiles == []
