"""The SayCan gold plans on the floating body, through the task's own goal check."""

from __future__ import annotations

import pytest

from ctm_mcp.evaluation.floating_oracle import run_task, wilson
from ctm_mcp.evaluation.tasks import get_task


@pytest.mark.slow     # a fetch like it runs over MCP in the default suite (tests/server/test_floating_server.py)
def test_a_fetch_task_succeeds_on_the_floating_body():
    # Task 1: "bring me an open can": the pepsi from the table to the user's tray, walked, carried and set down.
    episode = run_task(get_task(1))
    assert [c.tool for c in episode.calls] == ["move_to", "grasp", "move_to", "place"]
    assert all(c.success for c in episode.calls), episode.calls
    assert episode.success and episode.visited[0] == "user" and "table" in episode.visited


@pytest.mark.slow
def test_a_throw_away_task_drops_the_object_into_the_trash_can():
    episode = run_task(get_task(4))
    assert episode.success, episode.calls


def test_the_interval_is_over_tasks_and_inside_zero_one():
    lo, hi = wilson(3, 5)
    assert 0.0 <= lo < 0.6 < hi <= 1.0
    assert wilson(0, 0) == (0.0, 1.0)


@pytest.mark.slow
def test_a_two_handed_delivery_sets_both_down_without_falling():
    # Task 23: a coke in the right hand and a pepsi in the left, both set down at the user's tray. A finger wrapped
    # below the can touched the tray before the can did, and the hand task pressing on pushed the body back off its
    # feet (the place fell); the set-down now stops where the hand or the object first touches anything.
    episode = run_task(get_task(23))
    assert all(c.success for c in episode.calls), episode.calls
    assert episode.success
