"""Tests of tooling/recipe.py: OpenAI baselines' recipe as a Schedule of maxher.train()."""

from types import SimpleNamespace

import numpy as np
import pytest

import maxher
from envs import PointGoalEnv
from maxher import Batch, Config, Episode, train
from tooling import recipe
from tooling.recipe import Baselines, relabel_minibatch_future


@pytest.mark.parametrize("updates, target_update", [(0, "step"), (5, "step"), (5, "episode"), (0, "episode")])
def test_optimisation_and_target_updates_follow_the_schedule(monkeypatch, updates, target_update):
    """Catches a schedule that still optimises every step, runs the wrong number of updates after an episode,
    or moves the target networks more or less often than asked."""
    calls = []
    for name in ("optimise", "update_targets"):
        real = getattr(maxher, name)
        monkeypatch.setattr(maxher, name, lambda *a, _real=real, _name=name: calls.append(_name) or _real(*a))
    cfg = Config(dim=1, strategy="final", episodes=4, batch_size=4, n_eval=0, updates=updates,
                 target_update=target_update)
    hist = maxher.train(cfg, schedule=Baselines)
    expected, stored, episodes_optimised = 0, 0, 0  # the schedule worked out from the episodes' lengths
    for length in hist["train_length"].astype(int):
        before = expected
        for _ in range(length):
            stored += 1
            expected += 1 if not updates and stored >= 4 else 0  # one step per env step once R holds a batch
        stored += length  # "final": one relabelled transition per transition
        expected += updates if stored >= 4 else 0
        episodes_optimised += expected > before
    assert calls.count("optimise") == expected > 0
    assert calls.count("update_targets") == (expected if target_update == "step" else episodes_optimised)


def test_minibatch_future_draws_each_later_goal_of_its_own_episode_uniformly():
    """Catches baselines' replay_k relabelling with the wrong probability, a goal from another episode or from the
    transition's past, a ring that loses the rest of an episode when it wraps, and r / done left as stored."""
    env = PointGoalEnv(1, tolerance=0.05)
    cfg = Config(dim=1, strategy="future", updates=1, replay_k=4, buffer_size=8, batch_size=8).resolved()
    buffer = maxher.ReplayBuffer(1, 1, 1, 8)
    schedule = Baselines(cfg, SimpleNamespace(goal_dim=1), buffer, env, None, None)  # its arrays beside R
    episodes = {"A": [0.0, 1.0, 2.0, 3.0], "B": [10.0, 11.0, 12.0, 13.0, 14.0]}  # ag[0..T] of two episodes
    stored = []  # A fills slots 0-2, B 3-6, then A2 (A + 100) slots 7, 0, 1: over A's first two, round the ring
    for name in ("A", "B", "A2"):
        ag = np.array(episodes[name[0]]) + (100.0 if name == "A2" else 0.0)
        T = len(ag) - 1
        for t in range(T):  # the stored goal 50 is nobody's achieved goal: reward -1, not terminal
            buffer.add(Batch.one(ag[t:t + 1], np.zeros(1), -1.0, ag[t + 1:t + 2], np.array([50.0]), False))
        schedule.store(Episode(ag[:, None], ag[:, None], np.zeros((T, 1)), np.array([50.0])), None)
        stored += [(ag[t], sorted(ag[t + 1:])) for t in range(T)]
    later = {o: goals for o, goals in stored[-buffer.n:]}  # what survives in the ring of 8: the goals after each t
    assert len(later) == 8 and 0.0 not in later and 1.0 not in later and 2.0 in later  # A's last one survives
    rng = np.random.default_rng(0)
    slots = [buffer.slots(256, rng) for _ in range(80)]
    draws = [relabel_minibatch_future(buffer.rows(i), i, schedule.ag2, schedule.left, 0.8, env, rng) for i in slots]
    o, g, r, done = (np.concatenate([getattr(b, f) for b in draws]) for f in ("o", "g", "r", "done"))
    o, g = o[:, 0], g[:, 0]
    relabelled = g != 50.0
    n = len(o)
    assert abs(relabelled.mean() - 0.8) < 5 * np.sqrt(0.8 * 0.2 / n)  # 1 - 1 / (1 + 4)
    assert (r[~relabelled] == -1.0).all() and (done[~relabelled] == 0.0).all()  # the others as stored
    for start, goals in later.items():
        mine = relabelled & (o == start)
        assert set(g[mine]) <= set(goals)  # later in its own episode, never its past or another episode
        counts = np.array([(g[mine] == x).sum() for x in goals])
        expected = mine.sum() / len(goals)
        assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected) + 1), (start, counts)  # uniform over them
        reached = mine & (g == goals[0])  # the goal is the very next state: reached, so terminal and paid 100
        assert reached.any() and (r[reached] == 100.0).all() and (done[reached] == 1.0).all()
        assert (r[mine & (g != goals[0])] == -1.0).all() and (done[mine & (g != goals[0])] == 0.0).all()


def test_replay_k_stores_no_relabelled_copies_and_draws_at_every_minibatch(monkeypatch):
    """Catches replay_k storing future's k copies as well as drawing goals at minibatch time (twice the
    relabelling), and minibatches that never go through the minibatch-time relabelling."""
    added, drawn = [], []
    real_add, real_relabel = maxher.ReplayBuffer.add, recipe.relabel_minibatch_future
    monkeypatch.setattr(maxher.ReplayBuffer, "add", lambda self, b: added.append(len(b.r)) or real_add(self, b))
    monkeypatch.setattr(recipe, "relabel_minibatch_future", lambda *a: drawn.append(len(a[1])) or real_relabel(*a))
    hist = maxher.train(Config(dim=1, strategy="future", episodes=3, batch_size=8, n_eval=0, updates=3, replay_k=4),
                        schedule=Baselines)
    assert sum(added) == hist["train_length"].sum() and set(added) == {1}  # only the env's own transitions
    assert drawn == [8] * 9  # 3 updates after each of 3 episodes, each a minibatch of 8
    assert Config(dim=1, strategy="future").resolved().replay_k == 0  # the paper's tasks store future's goals



def test_a_stop_reaches_the_updates_after_an_episode():
    """Catches a stop that waits for every one of OpenAI baselines' per-episode updates (a typo of --updates
    could make them hours): the stop is polled before each."""
    calls = []

    def stop_after_three():
        calls.append(1)
        return len(calls) > 3 + 3 * 5  # 5 steps of the first episode polled, then three updates

    class Five(PointGoalEnv):
        def __init__(self):
            super().__init__(dim=1, max_steps=5)

    hist = train(Config(dim=1, strategy="final", episodes=2, updates=maxher.MAX_UPDATES, batch_size=4, n_eval=0, seed=0),
                 env_factory=Five, should_stop=stop_after_three, schedule=Baselines)
    assert hist["interrupted"] and len(hist["episode"]) == 0


def test_alg_1s_schedule_refuses_the_recipe_and_the_recipe_off_is_alg_1_number_for_number():
    """Catches the core training a recipe field it does not implement (silently Alg. 1 instead), and a Baselines
    schedule that, with the recipe off, draws or optimises differently from Alg. 1's."""
    for asked in (dict(updates=2), dict(strategy="future", updates=2, replay_k=4), dict(normalise=True),
                  dict(target_update="episode")):
        with pytest.raises(ValueError, match="OpenAI baselines' recipe: train\\(cfg, schedule=tooling.recipe"):
            train(Config(dim=1, episodes=1, n_eval=0, **asked))
    cfg = Config(dim=2, strategy="future", episodes=3, seed=7)
    plain, recipe_off = train(cfg), train(cfg, schedule=Baselines)
    for key in maxher.METRICS:
        if key != "wall_time":
            assert np.array_equal(plain[key], recipe_off[key], equal_nan=True), key
    assert np.array_equal(plain["agent"].critic.params.flat, recipe_off["agent"].critic.params.flat)
