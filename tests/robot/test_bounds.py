"""Bounds on what a caller controls, at the robot layer: frames of any size from one fixed framebuffer (the same
pixels a renderer made for that size gives), scene specs refused before they are expanded, rebuilds that can be
halted, and telemetry that keeps firing after a divergence sends time back."""

from __future__ import annotations

import threading
import time

import mujoco
import numpy as np
import pytest

from ctm_mcp.robot import InvalidArgumentError, KitchenRobot, ResetCancelledError
from ctm_mcp.robot.scene_spec import MAX_COUNT, MAX_OBJECTS, MAX_SPEC_CHARS, SceneSpecError, parse_scene_spec


@pytest.fixture(scope="module")
def robot() -> KitchenRobot:
    return KitchenRobot("coke on table, sponge on table, robot at table")


@pytest.mark.parametrize("width, height", [(64, 64), (320, 240), (200, 100), (640, 480)])
def test_a_frame_is_what_a_renderer_of_that_size_gives(robot, width, height):
    frame = robot.look("head", width, height)
    reference = mujoco.Renderer(robot.sim.model, height=height, width=width)
    try:
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            reference.scene.flags[flag] = False
        reference.update_scene(robot.sim.data, camera="head")
        rgb = reference.render()
        reference.enable_depth_rendering()
        reference.update_scene(robot.sim.data, camera="head")
        depth = reference.render()
    finally:
        reference.close()
    assert frame.rgb.shape == (height, width, 3) and frame.depth.shape == (height, width)
    assert np.array_equal(frame.rgb, rgb) and np.array_equal(frame.depth, depth)
    assert "coke" in frame.visible


def test_the_largest_frame_renders_and_a_larger_one_is_refused(robot):
    assert robot.look("head", 1280, 960).rgb.shape == (960, 1280, 3)
    for w, h in ((1281, 960), (1280, 961), (15, 64), (64, 0)):
        with pytest.raises(InvalidArgumentError, match="must be an integer"):
            robot.look("head", w, h)
    with pytest.raises(InvalidArgumentError, match="unknown camera"):
        robot.look("wrist", 64, 64)


@pytest.mark.parametrize("text, limit", [
    ("100000000 cokes on table", "MAX_COUNT"),
    (f"{MAX_COUNT + 1} cokes on table", "MAX_COUNT"),
    ("9" * 3000 + " cokes on table", "MAX_COUNT"),
    (", ".join(["ten cokes on table"] * 4), "MAX_OBJECTS"),
    ("coke on table, " * (MAX_SPEC_CHARS // 10), "MAX_SPEC_CHARS"),
])
def test_hostile_specs_are_refused_before_expansion(text, limit):
    t0 = time.perf_counter()
    with pytest.raises(SceneSpecError, match=limit) as err:
        parse_scene_spec(text)
    assert time.perf_counter() - t0 < 0.1
    assert len(str(err.value)) <= SceneSpecError.MAX_MESSAGE_CHARS


def test_the_limits_still_allow_the_saycan_scenes():
    assert len(parse_scene_spec(f"{MAX_COUNT} cokes on table").objects) == MAX_COUNT
    spec = ", ".join(["three cokes on table", "three pepsis on far counter", "three sponges on close counter"])
    assert len(parse_scene_spec(spec).objects) == 9 <= MAX_OBJECTS


def test_a_rebuild_is_halted_by_request_stop_and_the_old_world_stays(robot):
    before = robot.scene_text
    timer = threading.Timer(0.3, robot.request_stop)
    t0 = time.perf_counter()
    timer.start()
    with pytest.raises(ResetCancelledError, match="cancelled"):
        robot.reset("water bottle in right hand, sponge in left hand", 0)
    assert time.perf_counter() - t0 < 2.0
    assert robot.scene_text == before and robot.look("head", 64, 64).rgb.shape == (64, 64, 3)
    robot.clear_stop()


def test_a_rebuild_over_its_budget_is_halted(robot):
    before = robot.scene_text
    t0 = time.perf_counter()
    with pytest.raises(ResetCancelledError, match="budget"):
        robot.reset("water bottle in right hand", 0, budget_s=0.2)
    assert time.perf_counter() - t0 < 2.0
    assert robot.scene_text == before


def test_observers_keep_firing_after_time_goes_back(robot):
    ticks: list[float] = []
    robot.sim.add_observer(0.01, lambda sim: ticks.append(sim.time_s))
    snap = robot.snapshot()
    robot.sim.settle(0.5, monitor=False)
    robot.restore(snap)                       # what a divergence does: time goes back to the last good state
    n = len(ticks)
    robot.sim.settle(0.1, monitor=False)
    assert len(ticks) - n >= 9, "the observer stayed silent after the restore"
