"""A diverging simulation is detected, restored to the last good snapshot, and reported."""

from __future__ import annotations

import numpy as np
import pytest

from ctm_mcp.robot import KitchenRobot, Reason, SimulationDivergedError


def test_nan_in_the_physics_is_caught_and_rolled_back():
    robot = KitchenRobot("coke on table", seed=0)
    sim = robot.sim
    sim.mark_good()
    good = sim.snapshot()
    sim.data.qvel[sim.object_dadr["coke"]] = np.nan
    with pytest.raises(SimulationDivergedError, match="restored"):
        sim.step(10)
    assert np.array_equal(sim.snapshot().physics, good.physics)


@pytest.mark.filterwarnings("ignore:invalid value encountered")
def test_a_skill_reports_divergence_as_an_outcome():
    robot = KitchenRobot("nav only", seed=0)
    sim = robot.sim
    sim.add_observer(0.2, lambda s: s.data.qvel.__setitem__(0, np.inf) if s.time_s > 0.5 else None)
    outcome = robot.navigate(target="table")
    assert outcome.reason == Reason.DIVERGED and not outcome.success
    assert np.isfinite(sim.data.qpos).all()
