"""Tests of tooling/variants.py: the strategies beyond the paper, registered into maxher.STRATEGIES, on hand-made
episodes whose Bellman errors are worked out by hand (as test_maxher.py does for the paper's)."""

import numpy as np
import pytest

import maxher
from maxher import STRATEGIES
from test_maxher import constant_critic_agent, hand_episode, relabel
from tooling.config import RunConfig
from tooling.variants import USES_ALPHA, VARIANTS


def test_the_variants_are_registered_after_the_paper_s_strategies_with_a_colour_and_a_dash_each():
    """Catches a variant missing from the one registry that the command line reads its choices from, one put
    before the paper's (the tables' and figures' order), or one without its figure style."""
    assert list(STRATEGIES)[:9] == ["none", "final", "future", "episode", "random", "max",
                                    "max-soft", "max-future", "future+max"]
    assert all(name in maxher.COLOURS and name in maxher.DASHES for name in VARIANTS)
    assert USES_ALPHA == ("max-soft",) and RunConfig(strategy="max-soft", alpha=0.5).alpha == 0.5
    with pytest.raises(ValueError, match="alpha must be non-negative"):
        RunConfig(alpha=-1.0)


def goal_frequencies(strategy, ep, agent, alpha, k=3000, seed=0):
    t, goals, _ = relabel(strategy, ep, rng=seed, k=k, agent=agent, gamma=0.5, cfg=RunConfig(alpha=alpha))
    values, counts = np.unique(goals[:, 0], return_counts=True)
    return dict(zip(values.tolist(), (counts / len(t)).tolist())), t


@pytest.mark.parametrize("alpha, expected", [
    # delta = [20001, 20001, 10002] for candidates ag[1..3] = 1, 1, 3 (worked out above, Q = 0)
    (0.0, {1.0: 2 / 3, 3.0: 1 / 3}),  # alpha = 0: uniform over the candidates, as `episode`
    (1.0, {1.0: 40002 / 50004, 3.0: 10002 / 50004}),  # proportional to delta
    (200.0, {1.0: 1.0}),  # alpha large: every draw is Max HER's goal
])
def test_max_soft_samples_goals_by_delta_to_the_alpha(alpha, expected):
    """Catches max-soft's probabilities not being delta^alpha normalised (alpha = 0, 1 and large)."""
    ep = hand_episode((0.0, 1.0, 1.0, 3.0))
    agent = constant_critic_agent(0.0)
    freq, t = goal_frequencies("max-soft", ep, agent, alpha)
    assert np.bincount(t).tolist() == [3000] * 3
    assert set(freq) == set(expected)
    for goal, p in expected.items():
        assert freq[goal] == pytest.approx(p, abs=0.015)


@pytest.mark.parametrize("c, expected_goals", [
    # Q = Q' = 0, gamma 0.5: reaching the goal costs error 100^2, missing it 1, so each
    # transition keeps the candidate it reaches itself, ag[t+1], whenever it was drawn.
    (0.0, [1.0, 2.0, 3.0]),
    # Q = Q' = 200: reaching costs 100^2, missing 101^2, so each keeps a *later* state that it
    # misses; the last transition has only ag[3] to choose from.
    (200.0, [3.0, 3.0, 3.0]),
])
def test_max_future_keeps_the_largest_error_among_future_candidates(c, expected_goals):
    """Catches max-future keeping the smallest error, or a candidate from the past."""
    ep = hand_episode()  # 0, 1, 2, 3
    t, goals, (_, _, r, _, _, done) = relabel("max-future", ep, rng=0, k=8, agent=constant_critic_agent(c),
                                              gamma=0.5)
    assert t.tolist() == [0, 1, 2]
    assert goals[:, 0].tolist() == expected_goals
    assert done.tolist() == [float(gi == ep.ag[ti + 1, 0]) for ti, gi in zip(t, goals[:, 0])]


def test_future_plus_max_is_future_then_the_max_goal():
    """Catches future+max dropping either of its two parts."""
    ep = hand_episode((0.0, 1.0, 1.0, 3.0))
    agent = constant_critic_agent(0.0)
    t, goals, _ = relabel("future+max", ep, rng=3, k=4, agent=agent, gamma=0.5)
    t_future, goals_future, _ = relabel("future", ep, rng=3, k=4)
    assert np.array_equal(t[:12], t_future) and np.array_equal(goals[:12], goals_future)
    assert t[12:].tolist() == [0, 1, 2] and goals[12:, 0].tolist() == [1.0, 1.0, 1.0]

