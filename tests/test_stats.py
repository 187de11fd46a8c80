"""Paired bootstrap intervals of the prediction table (bevenv.eval.stats), by hand."""

import numpy as np
import pytest

from bevenv.eval.stats import bootstrap_mean, episode_weights, paired_bootstrap


def test_a_constant_per_agent_difference_has_that_interval_exactly():
    rng = np.random.default_rng(0)
    counts = np.array([3.0, 1.0, 4.0, 2.0])
    b = rng.uniform(1, 3, (3, 4)) * counts  # three seeds, four episodes
    a = b + 0.5 * counts  # every agent 0.5 worse on every seed
    d = paired_bootstrap(a, b, counts, seed=1)
    assert d.absolute.value == pytest.approx(0.5)
    assert d.absolute.low == pytest.approx(0.5) and d.absolute.high == pytest.approx(0.5)
    assert not d.holds_zero and d.n_episodes == 4 and d.n_seeds == 3


def test_equal_rows_differ_by_zero_and_that_holds_zero():
    counts = np.array([2.0, 5.0, 1.0])
    a = np.array([[2.0, 9.0, 1.5], [1.0, 7.0, 0.5]])
    d = paired_bootstrap(a, a.copy(), counts)
    assert d.absolute.value == 0.0 and d.absolute.low == 0.0 and d.absolute.high == 0.0 and d.holds_zero
    assert d.percent.value == 0.0


def test_two_opposite_episodes_give_the_hand_worked_distribution():
    # One seed, two one-agent episodes with differences +1 and -1: a replicate draws {1,1} (+1),
    # {2,2} (-1) or one of each (0), with chances 1/4, 1/4, 1/2; the 95 % interval is [-1, 1].
    a, b, counts = np.array([[3.0, 1.0]]), np.array([[2.0, 2.0]]), np.array([1.0, 1.0])
    d = paired_bootstrap(a, b, counts, replicates=4000, seed=3)
    assert d.absolute.value == 0.0 and (d.absolute.low, d.absolute.high) == (-1.0, 1.0) and d.holds_zero
    weights = episode_weights(np.zeros(2), 4000, np.random.default_rng(3))
    both_first = np.mean(weights[:, 0] == 2)
    assert both_first == pytest.approx(0.25, abs=0.03) and np.mean(weights[:, 0] == 1) == pytest.approx(0.5, abs=0.03)


def test_seeds_are_resampled_and_paired_by_index():
    # One episode, two seeds with differences +1 and +3 (A - B): seed draws give 1, 2 or 3
    # with chances 1/4, 1/2, 1/4: interval [1, 3] around 2.
    a, b, counts = np.array([[2.0], [5.0]]), np.array([[1.0], [2.0]]), np.array([1.0])
    d = paired_bootstrap(a, b, counts, replicates=4000)
    assert d.absolute.value == 2.0 and (d.absolute.low, d.absolute.high) == (1.0, 3.0)
    # pairing by index: swapping B's seeds pairs +0 and +4 instead, a wider interval
    swapped = paired_bootstrap(a, b[::-1], counts, replicates=4000)
    assert (swapped.absolute.low, swapped.absolute.high) == (0.0, 4.0)
    # A training-free side (one "seed") is the same in every replicate
    ref = paired_bootstrap(a, np.array([[1.0]]), counts, replicates=4000)
    assert ref.absolute.value == 2.5 and (ref.absolute.low, ref.absolute.high) == (1.0, 4.0)


def test_the_statistic_weights_agents_and_the_percent_is_against_b():
    # Episode 1: 1 agent at 4; episode 2: 3 agents at 0 -> mean 1 (not the episode mean 2).
    d = paired_bootstrap(np.array([[4.0, 0.0]]), np.array([[1.0, 1.5]]), np.array([1.0, 3.0]))
    assert d.absolute.value == pytest.approx(1.0 - 2.5 / 4) and d.percent.value == pytest.approx(100 * (1.0 / 0.625 - 1))


def test_strata_keep_their_episode_counts():
    strata = np.array(["Town", "Town", "Town", "Roundabout"])
    weights = episode_weights(strata, 500, np.random.default_rng(0))
    assert np.all(weights[:, :3].sum(1) == 3) and np.all(weights[:, 3] == 1)


def test_the_same_seed_gives_the_same_interval_and_another_seed_other_replicates():
    rng = np.random.default_rng(5)
    counts = rng.integers(1, 6, 12).astype(float)
    a, b = rng.uniform(0, 3, (3, 12)) * counts, rng.uniform(0, 3, (3, 12)) * counts
    assert paired_bootstrap(a, b, counts, seed=7) == paired_bootstrap(a, b, counts, seed=7)
    assert paired_bootstrap(a, b, counts, seed=7) != paired_bootstrap(a, b, counts, seed=8)
    m = bootstrap_mean(a, counts, seed=7)
    assert m.low <= m.value <= m.high and m == bootstrap_mean(a, counts, seed=7)


def test_bad_shapes_and_unpairable_seeds_are_refused():
    with pytest.raises(ValueError, match="seeds pair by index"):
        paired_bootstrap(np.ones((3, 2)), np.ones((2, 2)), np.ones(2))
    with pytest.raises(ValueError, match="one count and one stratum per episode"):
        paired_bootstrap(np.ones((1, 3)), np.ones((1, 3)), np.ones(2))
    with pytest.raises(ValueError, match="no scored agent"):
        paired_bootstrap(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(2))
