"""The engine reproduces the reference trajectories to round-off.

``tests/data/trajectories.npz`` holds the states of the scenes of
``tests/trajectory_scenes.py`` after their steps, written by the engine before
the speed work (commit 31ee2df) and re-written at the two changes of physics since
(the cohesion switch's debt, the conservative tangential spring; the module
``trajectory_scenes`` says by how much each moved them). Changes made for speed must leave the physics
alone: positions within 1e-9 w after the run (round-off of float64, grown by
the contacts over 1,000-3,000 steps), and the same contacts and rebuilds.
"""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import trajectory_scenes  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "trajectories.npz")
TOLERANCE = {"position": 1e-9, "angle": 1e-9}  # [w], [rad]


@pytest.mark.parametrize("name", sorted(trajectory_scenes.STEPS))
def test_trajectory_matches_the_reference(name):
    reference = np.load(DATA)
    now = trajectory_scenes.run(name)
    active = reference[f"{name}/active"]
    np.testing.assert_array_equal(now["active"], active)
    np.testing.assert_array_equal(now["touching"], reference[f"{name}/touching"])
    assert int(now["rebuilds"]) == int(reference[f"{name}/rebuilds"])
    for key, tol in TOLERANCE.items():
        diff = np.max(np.abs(now[key][active] - reference[f"{name}/{key}"][active]))
        assert diff < tol, f"{name}: {key} differs by {diff:.3g} from the reference"
    speed = np.max(np.abs(reference[f"{name}/velocity"][active]))
    np.testing.assert_allclose(now["velocity"][active], reference[f"{name}/velocity"][active],
                               rtol=0, atol=1e-6 * speed)
