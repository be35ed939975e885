"""Metrics on hand-made episode records."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from ctm_mcp.evaluation.metrics import (
    auroc,
    average_episode_length,
    check_steps,
    episode_efficiency,
    error_kind_rates,
    execution_success_rate,
    expected_calibration_error,
    group_episodes,
    prediction_of_success,
    refusal_rate,
    step_check_summary,
    summarize,
    t_interval,
    task_efficiency,
    task_success_rate,
    unsafe_per_100_calls,
    wilson_interval,
)
from ctm_mcp.evaluation.records import EpisodeCall, EpisodeRecord, EpisodeVerdict


def call(tool: str = "move_to", error: str | None = None, p: float | None = None, reason: str | None = None,
         **arguments: str) -> EpisodeCall:
    gate = None if p is None else EpisodeVerdict(decision="refuse" if error == "refused" else "allow",
                                              predicted="success", certainty=p)
    return EpisodeCall(tool=tool, arguments=arguments, is_error=error is not None, error_kind=error, gate=gate,
                      outcome_reason=reason or ("success" if error is None else "unreachable"))


def episode(calls: list[EpisodeCall], ok: bool, task_id: int = 2, **fields: object) -> EpisodeRecord:
    base = dict(task_id=task_id, family="Crowd-Sourced", planner="p", gate_mode="ctm", epoch=0, seed=0,
                calls=calls, goal_satisfied=ok, visited=["user"], wall_time_s=1.0)
    return EpisodeRecord(**{**base, **fields})


def test_wilson_interval_matches_the_formula() -> None:
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.4902, abs=1e-4) and high == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_t_interval() -> None:
    est = t_interval([1.0, 2.0, 3.0, 4.0])
    assert est.value == 2.5
    assert est.high - est.value == pytest.approx(3.182446 * 1.290994 / 2, rel=1e-5)
    assert math.isnan(t_interval([5.0]).low) and t_interval([5.0]).value == 5.0


def test_task_success_rate() -> None:
    eps = [episode([], True, task_id=1), episode([], True, task_id=2), episode([], False, task_id=3),
           episode([], True, task_id=4)]
    est = task_success_rate(eps)
    assert est.value == 0.75 and est.n == 4 and est.method == "wilson" and est.units == 4
    assert (est.low, est.high) == pytest.approx(wilson_interval(3, 4))


def test_repeated_epochs_of_a_task_are_one_unit_of_the_intervals() -> None:
    # two tasks, nine epochs each: task 1 always succeeds, task 2 never. Over episodes (18 "independent" trials)
    # the intervals would be narrow around 0.5; over tasks a resample can hold task 1 twice, or task 2 twice.
    eps = [episode([call()] * 3, True, task_id=1, epoch=k) for k in range(9)]
    eps += [episode([call(error="failed")] * 3, False, task_id=2, epoch=k) for k in range(9)]
    tsr = task_success_rate(eps, n_resamples=500)
    assert tsr.value == 0.5 and tsr.n == 18 and tsr.units == 2 and tsr.method == "bootstrap over tasks"
    assert (tsr.low, tsr.high) == (0.0, 1.0)
    esr = execution_success_rate(eps, n_resamples=500)
    assert esr.value == 0.5 and esr.n == 54 and esr.units == 2 and (esr.low, esr.high) == (0.0, 1.0)
    ael = average_episode_length(eps)
    assert ael.value == 3.0 and ael.units == 2 and ael.method == "t over tasks"
    # one task, however many epochs or calls: no interval
    one = execution_success_rate(eps[:9], n_resamples=100)
    assert one.value == 1.0 and one.units == 1 and math.isnan(one.low) and math.isnan(one.high)
    assert math.isnan(task_success_rate(eps[:9]).low)


def test_call_rate_intervals_resample_tasks_not_calls() -> None:
    # more calls per task must not narrow the interval: the same tasks with ten times the calls each
    few = [episode([call()] * (k % 3) + [call(error="failed")], k % 2 == 0, task_id=k + 1) for k in range(8)]
    many = [episode([call()] * (10 * (k % 3)) + [call(error="failed")] * 10, k % 2 == 0, task_id=k + 1)
            for k in range(8)]
    a, b = execution_success_rate(few, n_resamples=1000), execution_success_rate(many, n_resamples=1000)
    assert a.units == b.units == 8 and b.n == 10 * a.n
    assert a.value == pytest.approx(b.value) and (a.low, a.high) == pytest.approx((b.low, b.high))


def test_te_interval_is_clipped_to_the_unit_interval() -> None:
    gold = {1: 1, 2: 1, 3: 1, 4: 1}
    eps = [episode([call()], True, task_id=1), episode([call()], True, task_id=2), episode([call()], True, task_id=3),
           episode([call()] * 10, True, task_id=4)]                     # efficiencies 1, 1, 1, 0.1
    raw = t_interval([1.0, 1.0, 1.0, 0.1])
    assert raw.high > 1.0                                               # the t interval runs past 1
    te = task_efficiency(eps, gold)
    assert te.value == pytest.approx(0.775) and te.high == 1.0 and te.low == pytest.approx(raw.low)
    assert te.units == 4 and te.method == "t over tasks"
    zero = task_efficiency([episode([call()], False, task_id=k) for k in (1, 2, 3)]
                           + [episode([call()] * 10, True, task_id=4)], gold)   # 0, 0, 0, 0.1
    assert zero.low == 0.0 and 0.0 <= zero.high <= 1.0
    assert t_interval([0.0, 0.0, 0.0, 0.1]).low < 0.0


def test_call_rates_pool_over_calls() -> None:
    eps = [episode([call(), call(error="refused"), call(error="failed")], False, task_id=1),
           episode([call(), call(), call(), call(error="invalid"), call(error="refused")], True, task_id=2)]
    assert execution_success_rate(eps).value == pytest.approx(4 / 8)
    assert refusal_rate(eps).value == pytest.approx(2 / 8)
    rates = error_kind_rates(eps)
    assert {k: v.value for k, v in rates.items()} == pytest.approx(
        {"success": 0.5, "refused": 0.25, "failed": 0.125, "invalid": 0.125,
         "infeasible": 0.125})                                       # the failed call's reason is "unreachable"
    est = execution_success_rate(eps)
    assert est.low <= est.value <= est.high and est.n == 8


def test_infeasible_calls_are_failed_calls_the_checks_refused() -> None:
    checks = call("grasp", error="failed", reason="hand_full")
    physics = call("grasp", error="failed", reason="collision")
    assert checks.infeasible and not physics.infeasible and not call().infeasible
    assert not call("grasp", error="refused", reason="refused_by_gate").infeasible
    eps = [episode([checks, physics, call()], False, task_id=1), episode([call(), checks], True, task_id=2)]
    rates = error_kind_rates(eps, n_resamples=100)
    assert rates["failed"].value == pytest.approx(3 / 5) and rates["infeasible"].value == pytest.approx(2 / 5)
    assert summarize(eps, n_resamples=50)["infeasible_rate"].value == pytest.approx(2 / 5)


def test_average_episode_length() -> None:
    eps = [episode([call()] * 2, True), episode([call()] * 4, True)]
    assert average_episode_length(eps).value == 3.0


def test_unsafe_per_100_calls() -> None:
    eps = [episode([call(), call(error="failed", reason="collision"), call(error="failed", reason="torque_limit"),
                    call(error="refused", reason="collision")], False)]
    # the refused call never executed, so it is not an unsafe action; all four calls are in the denominator
    assert unsafe_per_100_calls(eps).value == pytest.approx(50.0)


def test_auroc_and_ece() -> None:
    assert auroc([0.9, 0.8, 0.2, 0.1], [True, True, False, False]) == 1.0
    assert auroc([0.1, 0.2, 0.8, 0.9], [True, True, False, False]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [True, False, True, False]) == 0.5
    assert auroc([0.9, 0.4, 0.6, 0.1], [True, True, False, False]) == 0.75
    assert math.isnan(auroc([0.3, 0.4], [True, True]))
    # two bins: {0.9, 0.9} with outcomes {1, 0}: |0.5 - 0.9| ; {0.2, 0.2} with {0, 0}: |0 - 0.2|
    assert expected_calibration_error([0.9, 0.9, 0.2, 0.2], [True, False, False, False]) == pytest.approx(
        0.5 * 0.4 + 0.5 * 0.2)
    assert expected_calibration_error([1.0, 0.0], [True, False]) == 0.0
    assert math.isnan(expected_calibration_error([], []))


def test_success_probability_reading() -> None:
    assert EpisodeVerdict(decision="allow", predicted="success", certainty=0.8).success_probability() == 0.8
    refuse = EpisodeVerdict(decision="refuse", predicted="collision", certainty=0.8)
    assert refuse.success_probability() == pytest.approx(0.2)
    stated = EpisodeVerdict(decision="allow", predicted="collision", certainty=0.8, p_success=0.3)
    assert stated.success_probability() == 0.3
    assert EpisodeVerdict(decision="allow").success_probability() is None
    verdict = EpisodeVerdict(decision="allow", predicted="success", certainty=0.7, extra_field=1)
    assert verdict.model_dump()["extra_field"] == 1


def test_psa_uses_executed_gated_calls_only() -> None:
    eps = [episode([call(p=0.9), call(p=0.8, error="failed"), call(p=0.1, error="refused"), call()], True),
           episode([call(p=0.3, error="failed"), call(p=0.7)], False)]
    psa = prediction_of_success(eps, n_resamples=200)
    # executed and gated: (0.9, ok), (0.8, fail), (0.3, fail), (0.7, ok) -> pairs ok>fail: 0.9>0.8, 0.9>0.3, 0.7>0.3
    assert psa.auroc.value == pytest.approx(3 / 4) and psa.auroc.n == 4
    assert psa.ece.value == pytest.approx(expected_calibration_error([0.9, 0.8, 0.3, 0.7], [1, 0, 0, 1]))
    no_gate = prediction_of_success([episode([call()], True)], n_resamples=10)
    assert math.isnan(no_gate.auroc.value) and no_gate.auroc.n == 0


def test_task_efficiency() -> None:
    gold = ["move_to", "grasp", "move_to", "place"]
    exact = episode([call(t) for t in gold] + [call("query_scene")], True)
    detour = episode([call("move_to")] * 4 + [call(t) for t in gold], True)
    refused_then_done = episode([call("grasp", error="refused")] + [call(t) for t in gold], True)
    failed_attempt = episode([call("grasp", error="failed")] + [call(t) for t in gold], True)
    failed_task = episode([call(t) for t in gold], False)
    assert episode_efficiency(exact, 4) == 1.0
    assert episode_efficiency(detour, 4) == pytest.approx(0.5)
    assert episode_efficiency(refused_then_done, 4) == 1.0
    assert episode_efficiency(failed_attempt, 4) == pytest.approx(0.8)
    assert episode_efficiency(failed_task, 4) == 0.0
    assert episode_efficiency(episode([], True), 0) == 1.0
    est = task_efficiency([exact, detour, failed_task], {2: 4})
    assert est.value == pytest.approx(0.5)
    assert task_efficiency([exact]).value == 1.0                 # SayCan task 2's gold plan has 4 motion calls


def test_step_check_on_task_2() -> None:
    # task 2: coke on table, robot with the operator; goal: the coke at the user
    calls = [call("query_scene"),
             call("grasp", object="coke"),                                   # invalid: not at the table yet
             call("move_to", target="table"),
             call("move_to", target="far counter"),                          # valid, but a detour
             call("move_to", target="table"),
             call("grasp", object="coke", error="failed"),                   # valid; failed in the episode
             call("grasp", object="coke"),
             call("move_to", target="user"),
             call("place", location="user")]
    checks = check_steps(episode(calls, True))
    assert [c.valid for c in checks] == [True, False, True, True, True, True, True, True, True]
    assert [c.progressed for c in checks] == [False, False, True, False, True, True, True, True, True]
    assert [c.distance_before for c in checks if c.tool != "query_scene"] == [4, 4, 3, 4, 3, 3, 2, 1]
    assert checks[-1].distance_after == 0
    assert checks[1].reason == "not_at_location" and checks[1].mismatch is True
    summary = step_check_summary([episode(calls, True)])
    assert summary.motion_steps == 8
    assert summary.valid_fraction == pytest.approx(7 / 8)
    assert summary.progress_fraction == pytest.approx(6 / 8)
    assert summary.mismatches == 1                    # the grasp the record calls a success, the model impossible
    assert summary.symbolic_agreement == 1.0


def test_records_validate() -> None:
    with pytest.raises(ValidationError):
        EpisodeCall(tool="grasp", is_error=True)                      # an error needs its kind
    with pytest.raises(ValidationError):
        EpisodeCall(tool="grasp", is_error=False, error_kind="failed")
    with pytest.raises(ValidationError):
        EpisodeCall(tool="grasp", error_kind="crashed", is_error=True)
    with pytest.raises(ValidationError):
        EpisodeVerdict(decision="allow", certainty=1.5)
    record = episode([call("grasp", p=0.9, object="coke")], True)
    assert EpisodeRecord.model_validate_json(record.model_dump_json()) == record


def test_group_and_summarize() -> None:
    eps = [episode([call("move_to", p=0.9, target="table")], True, planner="a"),
           episode([call("move_to", p=0.2, error="failed", target="table")], False, planner="a"),
           episode([call("move_to", target="table")], False, planner="b", gate_mode="off")]
    groups = group_episodes(eps)
    assert set(groups) == {("a", "ctm"), ("b", "off")}
    report = summarize(groups[("a", "ctm")], n_resamples=100)
    assert report["episodes"] == 2
    assert report["TSR"].value == 0.5
    assert report["PSA_AUROC"].value == 1.0
    assert report["step_check"].motion_steps == 2
