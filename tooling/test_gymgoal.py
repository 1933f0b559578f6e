"""Tests of tooling/gymgoal.py without Gymnasium: a goal env with Gymnasium's API trains as it is, the evaluation of
any goal env (rollouts) gives the numbers of the paper's batched one, and a continuing task's Q is clipped by its
attainable range.  (With Gymnasium-Robotics installed, tooling/test_cli.py and studies/test_studies.py run PointMaze
and Fetch themselves.)"""

import numpy as np
import pytest

import envs
import maxher
from envs import PointGoalEnv
from maxher import policy, train
from tooling import gymgoal
from tooling.config import RunConfig as Config
from tooling.record import RunRecorder


class GymLikeBox:
    """A faithful copy of what train() may touch on gymnasium.spaces.Box: float32 bounds, and a
    sample(mask=None, probability=None) that uses the space's own RNG and rejects a Generator."""

    def __init__(self, low, high, shape):
        self.shape, self.dtype = shape, np.dtype(np.float32)
        self.low, self.high = np.full(shape, low, np.float32), np.full(shape, high, np.float32)
        self.np_random = np.random.default_rng()
        self.samples = 0

    def sample(self, mask=None, probability=None):
        if mask is not None:
            raise RuntimeError(f"Box.sample cannot be provided a mask, actual value: {mask}")
        self.samples += 1
        return self.np_random.uniform(self.low, self.high).astype(np.float32)


class GymLikeMaze:
    """A PointMaze-like goal env with Gymnasium's API: observation (position, velocity) is not the goal,
    float32 spaces, reward 1.0 on success else 0.0, success does *not* terminate (continuing_task),
    info["is_success"] as a float, reset(*, seed=None, options=None), compute_truncated, and the
    time limit in spec.max_episode_steps (Gymnasium's TimeLimit).  No reward_range (Gymnasium 1.x)."""

    spec = type("Spec", (), {"max_episode_steps": 12})()

    def __init__(self):
        box = GymLikeBox(-1.0, 1.0, (2,))
        self.observation_space = {"observation": GymLikeBox(-np.inf, np.inf, (4,)), "achieved_goal": box,
                                  "desired_goal": box}
        self.action_space = GymLikeBox(-1.0, 1.0, (2,))
        self.np_random = np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        self.pos, self.vel = self.np_random.uniform(-1, 1, 2), np.zeros(2)
        self.goal, self.t = self.np_random.uniform(-1, 1, 2), 0
        return self._obs(), {"is_success": 0.0}

    def _obs(self):
        return {"observation": np.concatenate([self.pos, self.vel]).astype(np.float32),
                "achieved_goal": self.pos.astype(np.float32), "desired_goal": self.goal.astype(np.float32)}

    def step(self, action):
        assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
        self.vel = 0.8 * self.vel + 0.2 * np.asarray(action)
        self.pos = np.clip(self.pos + 0.5 * self.vel, -1, 1)
        self.t += 1
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        terminated = bool(self.compute_terminated(obs["achieved_goal"], obs["desired_goal"], {}))
        return obs, reward, terminated, self.t >= self.spec.max_episode_steps, {"is_success": float(reward)}

    def compute_reward(self, achieved_goal, desired_goal, info):
        return (np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1) <= 0.3).astype(np.float64)

    def compute_terminated(self, achieved_goal, desired_goal, info):
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)  # continuing task: never terminal

    def compute_truncated(self, achieved_goal, desired_goal, info):
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)


@pytest.mark.parametrize("strategy", list(maxher.STRATEGIES))
def test_gymnasium_style_goal_env_trains_as_it_is(strategy):
    """Catches train() calling action_space.sample(rng) (Gymnasium's takes a mask), needing reset() without
    options, or assuming float64 spaces, a terminal success, or a reward_range."""
    envs = []

    def make():
        envs.append(GymLikeMaze())
        return envs[-1]

    hist = train(Config(strategy=strategy, hidden=8, episodes=4, batch_size=8, n_eval=1, snapshot_every=0),
                 env_factory=make)  # a RunConfig: the repository's recorder evaluates any goal env
    assert hist["diverged"] is None and len(hist["episode"]) == 4
    assert hist["train_length"].tolist() == [12] * 4  # success never ends a continuing task
    assert all(e.action_space.samples == 0 for e in envs)  # exploration drew from the run's own Generator
    assert hist["agent"].critic.sizes == [4 + 2 + 2, 8, 1]
    again = train(Config(strategy=strategy, hidden=8, episodes=4, batch_size=8, n_eval=1, snapshot_every=0),
                  env_factory=GymLikeMaze)
    assert np.array_equal(hist["critic_loss"], again["critic_loss"], equal_nan=True)


def test_target_bounds_for_continuing_and_terminal_tasks_by_hand():
    """Catches a continuing 0/1 task clipped to [0, 1] (its returns reach 1 / (1 - gamma) = 50), the paper's
    task losing its tight clip at +100, or a clip invented for an env with no declared reward range."""
    cfg = Config(gamma=0.98)
    assert maxher.target_bounds(cfg, gymgoal.continuing_range((0.0, 1.0), 0.98)) == pytest.approx((0.0, 50.0))
    assert maxher.target_bounds(cfg, (0.0, 1.0)) == (0.0, 1.0)
    assert maxher.target_bounds(cfg, (-1.0, 100.0)) == pytest.approx((-50.0, 100.0))
    assert maxher.target_bounds(cfg, None) == (-np.inf, np.inf)
    assert maxher.target_bounds(Config(clip_target=False), (0.0, 1.0)) == (-np.inf, np.inf)
    assert gymgoal.continuing_range((-1.0, -0.5), 0.98) == (-1.0, -0.5)  # never paid more than r_max: the clip stays

    class Continuing:  # what GoalEnvAdapter reads of a Gymnasium env
        observation_space = action_space = spec = None
        unwrapped = type("Unwrapped", (), {"continuing_task": True})()

    adapted = gymgoal.GoalEnvAdapter(Continuing(), (0.0, 1.0), maze=True, gamma=0.98)
    assert adapted.reward_range == pytest.approx((0.0, 50.0)) and adapted.continuing


@pytest.mark.parametrize("dim", [1, 2])
def test_batched_evaluation_gives_the_numbers_of_stepping_each_env(dim):
    """Catches the lockstep evaluation of the point tasks (one batch per step) drifting from stepping each env:
    the same successes, returns and paths, bit for bit, against a subclass that gymgoal.rollouts steps one by one."""
    class Stepped(PointGoalEnv):  # not a PointGoalEnv by type: gymgoal.rollouts steps each of these envs itself
        pass

    def evaluate(actor, env_list, seeds, record=False):
        return gymgoal.rollouts(lambda o, g: policy(actor, o, g)[0], env_list, seeds, record)

    actor = train(Config(dim=dim, strategy="max", episodes=40 if dim == 1 else 80, seed=3, n_eval=0))["agent"].actor
    seeds = np.random.default_rng(dim).integers(2 ** 63, size=10)
    batched = evaluate(actor, [PointGoalEnv(dim) for _ in seeds], seeds, record=True)
    stepped = evaluate(actor, [Stepped(dim) for _ in seeds], seeds, record=True)
    assert envs.one_point_task([PointGoalEnv(dim)] * 3) and not envs.one_point_task([Stepped(dim)])
    assert 0 < batched["success"].sum() and np.array_equal(batched["success"], stepped["success"])
    assert np.array_equal(batched["return"], stepped["return"]) and np.array_equal(batched["goals"], stepped["goals"])
    assert all(np.array_equal(p, q) for p, q in zip(batched["paths"], stepped["paths"]))
    assert not np.array_equal(batched["return"], evaluate(actor, [PointGoalEnv(dim) for _ in seeds],
                                                                 seeds + 1)["return"])  # the seeds matter



def test_the_repository_s_recorder_evaluates_any_goal_env_and_the_core_s_says_it_cannot():
    """Catches a RunConfig run of another env evaluated by the core's point-task evaluation (an error mid-run), and
    the core's evaluation guessing at an env it does not know instead of saying so."""
    hist = train(Config(strategy="future", hidden=8, episodes=3, batch_size=8, n_eval=2), env_factory=GymLikeMaze)
    assert np.isfinite(hist["eval_success"]).all() and Config().recorder is RunRecorder
    with pytest.raises(ValueError, match=r"rollouts\(\) runs PointGoalEnvs of one task"):
        maxher.train(maxher.Config(strategy="future", hidden=8, episodes=1, batch_size=8, n_eval=1),
                     env_factory=GymLikeMaze)
