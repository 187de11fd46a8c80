"""The scaling benchmark's arithmetic: steady rates and one-off costs on hand-worked timings."""

from __future__ import annotations

import pytest

from bevenv.eval.bench_backend import RunTiming, one_off_s, steady_rate


def test_two_workers_in_lockstep_give_two_tasks_per_episode_time():
    # Each worker finishes an episode every 1 s, both starting at once: 2 tasks/s, no one-off.
    finished = [1, 1, 2, 2, 3, 3, 4, 4]
    assert steady_rate(finished, 2) == pytest.approx(2.0)  # (8 - 4) tasks between t=1 and t=3
    assert one_off_s(finished, 2) == pytest.approx(0.0)


def test_a_slow_start_is_a_one_off_cost_outside_the_steady_rate():
    # One worker, 0.5 s per task, its first task 2 s late (imports): the steady rate ignores it.
    finished = [2.5, 3.0, 3.5, 4.0, 4.5, 5.0]
    assert steady_rate(finished, 1) == pytest.approx(2.0)  # 4 tasks between t=2.5 and t=4.5
    assert one_off_s(finished, 1) == pytest.approx(5.0 - 6 / 2.0)  # 2 s beyond 6 tasks at 2/s
    run = RunTiming("ray", 1, tuple(finished), load=0.5)
    assert run.steady_per_min == pytest.approx(120.0) and run.end_to_end_per_min == pytest.approx(6 / 5.0 * 60)
    assert run.one_off_s == pytest.approx(2.0)


def test_a_drain_with_one_worker_idle_is_a_one_off_cost_too():
    # Two workers at 1 task/s each; the last task runs alone for 3 s after the others are done.
    finished = [1, 1, 2, 2, 3, 3, 6]
    assert steady_rate(finished, 2) == pytest.approx(1.5)  # 3 tasks between t=1 (2nd) and t=3 (5th)
    assert one_off_s(finished, 2) == pytest.approx(6 - 7 / 1.5)


def test_order_of_arrival_does_not_matter():
    assert steady_rate([3.0, 1.0, 2.0, 4.0], 1) == steady_rate([1.0, 2.0, 3.0, 4.0], 1) == pytest.approx(1.0)


def test_too_few_tasks_or_no_time_between_them_say_what_is_needed():
    with pytest.raises(ValueError, match="2 worker.* needs at least 6 tasks, got 5"):
        steady_rate([1, 2, 3, 4, 5], 2)
    with pytest.raises(ValueError, match="all finished at the same moment"):
        steady_rate([1, 1, 1, 1], 1)
