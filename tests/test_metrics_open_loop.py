"""Open-loop forecasting metrics: hand-worked values, invariants and input checks."""

from __future__ import annotations

import numpy as np
import pytest

from bevenv.eval.metrics import (
    METRICS,
    ade_per_mode,
    brier_min_fde,
    fde_per_mode,
    make_metric,
    min_ade,
    min_ade_at,
    min_fde,
    min_fde_at,
    misses,
    open_loop_metrics,
    top_k,
)

N, K, T = 5, 6, 30


def random_batch(seed: int = 0, n: int = N, k: int = K, t: int = T, scale: float = 2.0):
    """Truth as smooth random walks, modes as noisy copies, so errors span a few metres."""
    rng = np.random.default_rng(seed)
    truth = np.cumsum(rng.normal(0.0, 0.5, (n, t, 2)), axis=1)
    traj = truth[:, None] + np.cumsum(rng.normal(0.0, scale / np.sqrt(t), (n, k, t, 2)), axis=2)
    prob = rng.dirichlet(np.ones(k), n)
    return traj, prob, truth


def hand_case():
    """2 agents, 3 modes, 3 steps; every value below is worked out by hand.

    Agent 0, truth (0,0) (1,0) (2,0), p = [0.5, 0.3, 0.2]:
      m0 = truth except last step (2, 2.4): errors 0, 0, 2.4 -> ADE 0.8, FDE 2.4
      m1 = truth + (0, 1):                  errors 1, 1, 1   -> ADE 1.0, FDE 1.0
      m2 = truth + (3, 4):                  errors 5, 5, 5   -> ADE 5.0, FDE 5.0
      minADE_3 = 0.8 (m0), minFDE_3 = 1.0 (m1), MR_3 = 1.0 > 2 -> no miss
      brierFDE_3 = FDE(m1) + (1 - 0.3)^2 = 1 + 0.49 = 1.49
      K=1 is m0: minADE_1 = 0.8, minFDE_1 = 2.4, miss, brierFDE_1 = 2.4 + 0.5^2 = 2.65
    Agent 1, truth (0,0) (0,1) (0,2), p = [0.6, 0.15, 0.25]:
      m0 = truth + (3, 4):               errors 5, 5, 5     -> ADE 5.0, FDE 5.0
      m1 = (0,0) (0,1.5) (0,3.5):        errors 0, 0.5, 1.5 -> ADE 2/3, FDE 1.5
      m2 = truth + (0.6, 0.8):           errors 1, 1, 1     -> ADE 1.0, FDE 1.0
      minADE_3 = 2/3 (m1), minFDE_3 = 1.0 (m2), no miss
      brierFDE_3 = 1 + (1 - 0.25)^2 = 1.5625
      K=1 is m0: minADE_1 = 5, minFDE_1 = 5, miss, brierFDE_1 = 5 + 0.4^2 = 5.16
      K=2 keeps m0, m2: minADE_2 = 1, minFDE_2 = 1, brierFDE_2 = 1 + 0.75^2 = 1.5625
    """
    truth = np.array([[[0, 0], [1, 0], [2, 0]], [[0, 0], [0, 1], [0, 2]]], float)
    traj = np.repeat(truth[:, None], 3, axis=1).copy()
    traj[0, 0, 2] = [2, 2.4]
    traj[0, 1] += [0, 1]
    traj[0, 2] += [3, 4]
    traj[1, 0] += [3, 4]
    traj[1, 1] = [[0, 0], [0, 1.5], [0, 3.5]]
    traj[1, 2] += [0.6, 0.8]
    prob = np.array([[0.5, 0.3, 0.2], [0.6, 0.15, 0.25]])
    return traj, prob, truth


def test_hand_worked_values():
    traj, prob, truth = hand_case()
    np.testing.assert_allclose(min_ade(traj, prob, truth, k=3), [0.8, 2 / 3])
    np.testing.assert_allclose(min_fde(traj, prob, truth, k=3), [1.0, 1.0])
    np.testing.assert_array_equal(misses(traj, prob, truth, k=3), [False, False])
    np.testing.assert_allclose(brier_min_fde(traj, prob, truth, k=3), [1.49, 1.5625])

    np.testing.assert_allclose(min_ade(traj, prob, truth, k=1), [0.8, 5.0])
    np.testing.assert_allclose(min_fde(traj, prob, truth, k=1), [2.4, 5.0])
    np.testing.assert_array_equal(misses(traj, prob, truth, k=1), [True, True])
    np.testing.assert_allclose(brier_min_fde(traj, prob, truth, k=1), [2.65, 5.16])

    np.testing.assert_allclose(min_ade(traj, prob, truth, k=2), [0.8, 1.0])
    np.testing.assert_allclose(min_fde(traj, prob, truth, k=2), [1.0, 1.0])
    np.testing.assert_allclose(brier_min_fde(traj, prob, truth, k=2), [1.49, 1.5625])


def test_min_ade_and_min_fde_are_minimised_independently():
    traj, prob, truth = hand_case()
    ade, fde = ade_per_mode(traj, truth), fde_per_mode(traj, truth)
    # The ADE-best and FDE-best modes differ for both agents ...
    assert (ade.argmin(axis=1) != fde.argmin(axis=1)).all()
    # ... and each metric takes its own minimum, not the other's best mode.
    np.testing.assert_allclose(min_ade(traj, prob, truth, k=3), ade.min(axis=1))
    np.testing.assert_allclose(min_fde(traj, prob, truth, k=3), fde.min(axis=1))
    ade_of_fde_best = np.take_along_axis(ade, fde.argmin(axis=1)[:, None], axis=1)[:, 0]
    assert (min_ade(traj, prob, truth, k=3) < ade_of_fde_best).all()


def test_perfect_forecast_scores_zero():
    traj, prob, truth = random_batch(1)
    traj[:, 2] = truth  # mode 2 is exact and made the most probable
    prob[:, 2] += 2.0
    prob /= prob.sum(axis=1, keepdims=True)
    out = open_loop_metrics(traj, prob, truth)
    for name, values in out.items():
        if name.startswith("brierFDE"):
            np.testing.assert_array_equal(values, (1.0 - prob[:, 2]) ** 2, err_msg=name)
        else:
            np.testing.assert_array_equal(values, 0.0, err_msg=name)


def test_all_modes_perfect_brier_uses_most_probable():
    _, prob, truth = random_batch(2)
    traj = np.repeat(truth[:, None], K, axis=1)  # every mode ties at FDE 0
    np.testing.assert_array_equal(brier_min_fde(traj, prob, truth), (1.0 - prob.max(axis=1)) ** 2)


def test_minimum_is_below_every_mode():
    traj, prob, truth = random_batch(3)
    ade, fde = ade_per_mode(traj, truth), fde_per_mode(traj, truth)
    assert (min_ade(traj, prob, truth, k=K)[:, None] <= ade).all()
    assert (min_fde(traj, prob, truth, k=K)[:, None] <= fde).all()
    # More modes can only help.
    assert (min_ade(traj, prob, truth, k=K) <= min_ade(traj, prob, truth, k=1)).all()
    assert (min_fde(traj, prob, truth, k=K) <= min_fde(traj, prob, truth, k=1)).all()


def test_rigid_transform_changes_nothing():
    traj, prob, truth = random_batch(4)
    rng = np.random.default_rng(40)
    a = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    shift = rng.normal(0.0, 50.0, 2)
    before = open_loop_metrics(traj, prob, truth)
    after = open_loop_metrics(traj @ rot.T + shift, prob, truth @ rot.T + shift)
    for name in before:
        np.testing.assert_allclose(after[name], before[name], rtol=1e-9, atol=1e-9, err_msg=name)


def test_miss_rate_agrees_with_min_fde():
    traj, prob, truth = random_batch(5, n=400, scale=3.0)
    for k in (1, 3, 6):
        miss = misses(traj, prob, truth, k=k)
        np.testing.assert_array_equal(miss, min_fde(traj, prob, truth, k=k) > 2.0)
        assert miss.any() and not miss.all()  # the data exercises both outcomes
    np.testing.assert_array_equal(
        misses(traj, prob, truth, threshold=0.5), min_fde(traj, prob, truth) > 0.5
    )


def test_k1_is_most_probable_mode_and_k_all_is_plain_min():
    traj, prob, truth = random_batch(6)
    best = prob.argmax(axis=1)
    ade, fde = ade_per_mode(traj, truth), fde_per_mode(traj, truth)
    np.testing.assert_allclose(min_ade(traj, prob, truth, k=1), ade[np.arange(N), best])
    np.testing.assert_allclose(min_fde(traj, prob, truth, k=1), fde[np.arange(N), best])
    np.testing.assert_allclose(min_ade(traj, prob, truth, k=6), ade.min(axis=1))
    np.testing.assert_allclose(min_fde(traj, prob, truth, k=6), fde.min(axis=1))


def test_top_k_of_more_modes_keeps_most_probable():
    traj, prob, truth = random_batch(7, k=8)
    kept_traj, kept_prob = top_k(traj, prob, 6)
    order = np.argsort(-prob, axis=1)[:, :6]
    np.testing.assert_array_equal(kept_prob, np.take_along_axis(prob, order, axis=1))
    assert (np.diff(kept_prob, axis=1) <= 0).all()  # most probable first, not renormalised
    np.testing.assert_array_equal(kept_traj, traj[np.arange(N)[:, None], order])
    ade = ade_per_mode(traj, truth)
    np.testing.assert_allclose(
        min_ade(traj, prob, truth, k=6), np.take_along_axis(ade, order, axis=1).min(axis=1)
    )


def test_mode_order_does_not_matter():
    traj, prob, truth = random_batch(8)
    perm = np.random.default_rng(80).permutation(K)
    before = open_loop_metrics(traj, prob, truth)
    after = open_loop_metrics(traj[:, perm], prob[:, perm], truth)
    for name in before:
        np.testing.assert_allclose(after[name], before[name], err_msg=name)


def test_validity_mask():
    traj, prob, truth = hand_case()
    valid = np.array([[True, True, False], [True, False, True]])
    truth = truth.copy()
    truth[0, 2] = np.nan  # padding at an invalid step is ignored
    truth[1, 1] = np.inf
    # Agent 0 scored on steps 0-1, FDE at step 1: m0 errors 0, 0 -> ADE 0, FDE 0.
    # Agent 1 scored on steps 0 and 2: m1 errors 0, 1.5 -> ADE 0.75; m2 errors 1, 1 -> 1.
    np.testing.assert_allclose(min_ade(traj, prob, truth, valid, k=3), [0.0, 0.75])
    np.testing.assert_allclose(min_fde(traj, prob, truth, valid, k=3), [0.0, 1.0])
    # Agent 0's best FDE mode is now m0 (p 0.5): brier 0 + 0.25; agent 1 unchanged.
    np.testing.assert_allclose(brier_min_fde(traj, prob, truth, valid, k=3), [0.25, 1.5625])
    for values in open_loop_metrics(traj, prob, truth, valid, ks=(3,), horizons_s=()).values():
        assert np.isfinite(values).all()


def test_mask_on_tail_equals_truncation():
    traj, prob, truth = random_batch(9)
    valid = np.zeros((N, T), bool)
    valid[:, :17] = True
    masked = open_loop_metrics(traj, prob, truth, valid, horizons_s=())
    cut = open_loop_metrics(traj[:, :, :17], prob, truth[:, :17], horizons_s=())
    for name in masked:
        np.testing.assert_allclose(masked[name], cut[name], err_msg=name)


def test_agent_without_valid_step_raises():
    traj, prob, truth = random_batch(10)
    valid = np.ones((N, T), bool)
    valid[3] = False
    for fn in (min_ade, min_fde, misses, brier_min_fde, open_loop_metrics):
        with pytest.raises(ValueError, match=r"agents \[3\] have no valid ground-truth step"):
            fn(traj, prob, truth, valid)


def test_horizon_without_valid_step_is_nan_in_open_loop():
    traj, prob, truth = random_batch(11)
    valid = np.ones((N, T), bool)
    valid[1, :15] = False  # agent 1 has nothing to score in the first second
    out = open_loop_metrics(traj, prob, truth, valid)
    for name, values in out.items():
        if name.endswith("@1s"):
            assert np.isnan(values[1]) and np.isfinite(np.delete(values, 1)).all(), name
        else:
            assert np.isfinite(values).all(), name


@pytest.mark.parametrize("horizon_s", [1.0, 2.0, 3.0])
@pytest.mark.parametrize("k", [1, 6])
def test_horizon_equals_metric_on_truncated_arrays(horizon_s, k):
    traj, prob, truth = random_batch(12)
    valid = np.random.default_rng(120).random((N, T)) > 0.3
    valid[:, 0] = True
    n = int(round(horizon_s * 10))
    cut = (traj[:, :, :n], prob, truth[:, :n], valid[:, :n])
    ade = min_ade_at(traj, prob, truth, horizon_s, valid, k=k)
    fde = min_fde_at(traj, prob, truth, horizon_s, valid, k=k)
    np.testing.assert_allclose(ade, min_ade(*cut, k=k))
    np.testing.assert_allclose(fde, min_fde(*cut, k=k))
    out = open_loop_metrics(traj, prob, truth, valid)
    np.testing.assert_allclose(out[f"minADE_{k}@{horizon_s:g}s"], ade)
    np.testing.assert_allclose(out[f"minFDE_{k}@{horizon_s:g}s"], fde)
    if horizon_s < 3.0:  # a shorter horizon really scores something different
        assert not np.allclose(ade, out[f"minADE_{k}"])


def test_open_loop_keys_and_factory_agree():
    traj, prob, truth = random_batch(13)
    out = open_loop_metrics(traj, prob, truth)
    assert list(out) == list(METRICS)
    assert {"minADE_6", "minFDE_6", "MR_6", "brierFDE_6", "minADE_6@1s", "minFDE_6@2s",
            "minADE_1", "minFDE_1", "MR_1", "brierFDE_1", "minFDE_1@3s"} <= set(out)
    for name in METRICS:
        assert out[name].shape == (N,) and out[name].dtype == np.float64
        np.testing.assert_allclose(make_metric(name)(traj, prob, truth), out[name], err_msg=name)
    np.testing.assert_allclose(make_metric("minADE_3@1.5s")(traj, prob, truth),
                               min_ade(traj[:, :, :15], prob, truth[:, :15], k=3))


def test_unknown_metric_name():
    with pytest.raises(ValueError, match=r"unknown metric 'ADE_6'; accepted: minADE_1, .*MR_6"):
        make_metric("ADE_6")
    with pytest.raises(ValueError, match="unknown metric"):
        make_metric("MR_6@1s")


def test_bad_inputs():
    traj, prob, truth = random_batch(14)
    bad_prob = prob.copy()
    bad_prob[0, 0] += 0.5
    nan_traj = traj.copy()
    nan_traj[2, 1, 4, 0] = np.nan
    nan_truth = truth.copy()
    nan_truth[0, 3] = np.inf
    nan_prob = prob.copy()
    nan_prob[1, 1] = np.nan
    negative = prob.copy()
    negative[:, :2] += [[-1.0, 1.0]]
    cases = [
        ((traj[..., :1], prob, truth), r"trajectories must have shape \(N, K, T, 2\)"),
        ((traj[0], prob, truth), r"trajectories must have shape \(N, K, T, 2\)"),
        ((traj, prob[:3], truth), r"probabilities must have shape \(N, K\) = \(5, 6\)"),
        ((traj, prob, truth[:4]), r"truth must have shape \(N, T, 2\) = \(5, 30, 2\)"),
        ((traj, prob, truth[:, :20]), r"truth must have shape \(N, T, 2\)"),
        ((nan_traj, prob, truth), "trajectories must be finite"),
        ((traj, prob, nan_truth), "truth must be finite at valid steps"),
        ((traj, nan_prob, truth), "probabilities must be finite"),
        ((traj, bad_prob, truth), "each row must sum to 1"),
        ((traj, negative, truth), "probabilities must be non-negative"),
        ((traj, np.full((N, K), 1.0 / K), truth, np.ones((N, T))), "valid must be a bool array"),
        ((traj, prob, truth, np.ones((N, T - 1), bool)), r"valid must have shape \(N, T\)"),
    ]
    for args, message in cases:
        for fn in (min_ade, min_fde, misses, brier_min_fde, open_loop_metrics):
            with pytest.raises(ValueError, match=message):
                fn(*args)
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, 6\].*got 7"):
        min_ade(traj, prob, truth, k=7)
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, 6\].*got 0"):
        open_loop_metrics(traj, prob, truth, ks=(0,))
    with pytest.raises(ValueError, match=r"horizon 4.0 s must be .* between 0.1 and 3 s"):
        min_fde_at(traj, prob, truth, 4.0)
    with pytest.raises(ValueError, match=r"horizon 1.05 s must be a whole number"):
        open_loop_metrics(traj, prob, truth, horizons_s=(1.05,))
    with pytest.raises(ValueError, match="miss threshold must be a finite distance"):
        misses(traj, prob, truth, threshold=-1.0)
