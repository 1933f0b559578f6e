"""Tests of the guarded entry point and the env adapter: tooling/checks.py (checked_train, the Guard, the
env's contract) and tooling/gymgoal.py (Gymnasium envs, without MuJoCo: a stand-in with their quirks).

Run:  python -m pytest -q      (from the repository's top folder, as CI does)
"""

import re

import numpy as np
import pytest

from envs import Box
from test_maxher import TINY, TinyGoalEnv
from tooling.test_gymgoal import GymLikeMaze
from tooling import checks, gymgoal
from tooling.checkpoint import Checkpoint
from tooling.checks import checked_train
from tooling.config import RunConfig as Config


class BrokenRewardEnv(TinyGoalEnv):
    """compute_reward is not vectorised: one number for the whole batch."""

    def compute_reward(self, ag, g, info):
        return float(np.sum(super().compute_reward(ag, g, info)))


class WideActionEnv(TinyGoalEnv):
    def __init__(self):
        super().__init__()
        self.action_space = Box([-2.0], [2.0])


def test_train_checks_the_env_contract_up_front():
    """Catches a custom env's wrong shapes failing deep inside NumPy (after building Max HER's 10^8-row batch)."""
    with pytest.raises(ValueError, match=re.escape("compute_reward(achieved_goal, desired_goal, info) on (3, 1) "
                                                   "goals must return shape (3,), got ()")):
        checked_train(Config(strategy="max", **TINY), env_factory=BrokenRewardEnv)
    with pytest.raises(ValueError, match=re.escape("action_space must be a 1-D box [-1, 1]")):
        checked_train(Config(**TINY), env_factory=WideActionEnv)
    env = TinyGoalEnv()
    env.observation_space = {"observation": env.observation_space["observation"]}
    with pytest.raises(ValueError, match="observation_space must map 'observation', 'achieved_goal'"):
        checks.check_env(env)
    assert checks.check_env(TinyGoalEnv()) == (2, 1, 1)


class Broken(TinyGoalEnv):
    """TinyGoalEnv with one method broken as a real env might break it (``how``), from its ``after``-th call on."""

    def __init__(self, how, after=1):
        super().__init__()
        self.how, self.after, self.steps = how, after, 0

    def reset(self, seed=None):
        obs, info = super().reset(seed)
        if self.how == "reset returns the observation only":
            return obs
        if self.how == "an observation whose shape differs from its space":
            obs = {**obs, "observation": np.zeros(3)}
        if self.how == "a NaN observation from reset":
            obs = {**obs, "observation": np.full(2, np.nan)}
        return obs, info

    def step(self, a):
        obs, r, terminated, truncated, info = super().step(a)
        self.steps += 1
        if self.steps < self.after:
            return obs, r, terminated, truncated, info
        broken = {"step returns a 4-tuple (the old Gym API)": lambda: (obs, r, terminated or truncated, info),
                  "a reward of [r]": lambda: (obs, [r], terminated, truncated, info),
                  "a reward that is a str": lambda: (obs, "-1", terminated, truncated, info),
                  "a reward of None": lambda: (obs, None, terminated, truncated, info),
                  "achieved_goal changing shape mid-episode":
                      lambda: ({**obs, "achieved_goal": np.zeros(2)}, r, terminated, truncated, info),
                  "an episode that runs past its declared limit": lambda: (obs, r, False, False, info),
                  "an inf desired_goal from step": lambda: ({**obs, "desired_goal": np.array([np.inf])}, r, terminated,
                                                           truncated, info),
                  "a NaN reward": lambda: (obs, float("nan"), terminated, truncated, info),
                  "info None": lambda: (obs, r, terminated, truncated, None),
                  "step raising": lambda: (_ for _ in ()).throw(RuntimeError("the simulator's solver blew up"))}
        return broken.get(self.how, lambda: (obs, r, terminated, truncated, info))()

    def compute_terminated(self, ag, g, info):
        out = super().compute_terminated(ag, g, info)
        if self.how == "compute_terminated returning 0.5" and np.ndim(out) == 1:  # a batch, as relabelling asks for
            out = np.full(np.shape(out), 0.5)
        return out.tolist() if self.how == "compute_terminated returning a list" else out

    def compute_reward(self, ag, g, info):
        out = super().compute_reward(ag, g, info)
        if self.how == "a NaN from compute_reward" and np.ndim(out) == 1:  # a batch, as relabelling asks for
            out = np.where(np.arange(len(out)) == 0, np.nan, out)
        return out


@pytest.mark.parametrize("how, fragment", [
    ("reset returns the observation only", "reset() must return (observation, info)"),
    ("an observation whose shape differs from its space", "reset() returned observation of shape (3,); its "
     "observation_space says (2,)"),
    ("step returns a 4-tuple (the old Gym API)", "step() must return (observation, reward, terminated, truncated, "
     "info) as Gymnasium's API does, got a tuple of length 4"),
    ("a reward of [r]", "step() must return a number as its reward, got a list of length 1"),
    ("a reward that is a str", "step() must return a number as its reward, got '-1' (str)"),
    ("a reward of None", "step() must return a number as its reward, got None (NoneType)"),
    ("achieved_goal changing shape mid-episode", "step() returned achieved_goal of shape (2,); its observation_space "
     "says (1,)"),
    ("compute_terminated returning a list", None),  # of the right length: taken as the array it means
    ("compute_terminated returning 0.5", "the env's compute_terminated() returned [0.5 0.5"),  # not booleans
    ("a NaN observation from reset", "the env's reset() returned a non-finite observation: [nan nan]"),
    ("an inf desired_goal from step", "the env's step() returned a non-finite desired_goal: [inf]"),
    ("a NaN reward", "the env's step() returned the reward nan (an env fault"),
    ("a NaN from compute_reward", "the env's compute_reward() returned a value that is not finite"),
    ("info None", "step() must return info as a dict, got None (NoneType)"),
    ("step raising", "the env's step() raised RuntimeError: the simulator's solver blew up"),
    ("an episode that runs past its declared limit", "has run 7 steps without ending, past the 6 it declares"),
])
def test_a_broken_env_is_a_value_error_naming_the_method_and_what_it_returned(how, fragment):
    """Catches an env that breaks Gymnasium's API (at any step, not only the first) surfacing as a KeyError, an
    unpack error or a broadcast error from inside train(), or looping forever past its declared time limit."""
    after = 3 if how == "achieved_goal changing shape mid-episode" else 1

    class Declared(Broken):
        max_steps = 6  # what the memory estimate reads; TinyGoalEnv's episodes end by then unless broken

        def step(self, a):
            if self.how == "an episode that runs past its declared limit":
                self.t = 0  # never lets its own time limit end the episode
            return super().step(a)

    if fragment is None:
        hist = checked_train(Config(strategy="final", **TINY), env_factory=lambda: Declared(how, after))
        assert len(hist["episode"]) == TINY["episodes"] and np.all(np.isfinite(hist["relabel_success"]))
        return
    try:  # final: its relabelling asks compute_terminated
        hist = checked_train(Config(strategy="final", **TINY), env_factory=lambda: Declared(how, after))
    except ValueError as err:  # found before training, by the preflight
        message = str(err)
    else:  # during training: the run ends at the fault, failed, keeping the episodes before it
        assert not hist["interrupted"] and len(hist["episode"]) < TINY["episodes"], hist["failed"]
        message = hist["failed"]
    assert fragment in message, message


def test_a_real_gymnasium_goal_env_trains_when_gymnasium_is_installed():
    """The same as above on a real gymnasium.Env with real gymnasium.spaces (skipped without Gymnasium,
    which is not a dependency: the stand-in above copies the parts of its API that train() touches)."""
    gym = pytest.importorskip("gymnasium", reason="gymnasium is not installed (optional)")

    class RealMaze(GymLikeMaze, gym.Env):
        def __init__(self):
            box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
            self.observation_space = gym.spaces.Dict({"observation": gym.spaces.Box(-np.inf, np.inf, (4,)),
                                                      "achieved_goal": box, "desired_goal": box})
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def reset(self, *, seed=None, options=None):
            gym.Env.reset(self, seed=seed)
            return GymLikeMaze.reset(self, seed=None)

    hist = checked_train(Config(strategy="max", hidden=8, episodes=3, batch_size=8, n_eval=1), env_factory=RealMaze)
    assert hist["train_length"].tolist() == [12] * 3 and hist["diverged"] is None


class StandInPointMaze(GymLikeMaze):
    """What gymgoal.GoalEnvAdapter must cope with in Gymnasium-Robotics' PointMaze (maze_v4.py): a
    compute_terminated that returns *one* bool for a whole batch (False for a continuing task, else
    whether the *batch's* norm is within the radius), info["success"] (not "is_success"), no
    reward_range, continuing_task, reward_type, and a maze with maze_map and cell_rowcol_to_xy."""

    def __init__(self, continuing_task=True, max_episode_steps=12):
        super().__init__()
        self.continuing_task, self.reward_type = continuing_task, "sparse"
        self.spec = type("Spec", (), {"max_episode_steps": max_episode_steps})()
        self.maze = type("Maze", (), {"maze_map": [[1, 1, 1], [1, 0, 1], [1, 1, 1]], "maze_size_scaling": 1.0,
                                      "cell_rowcol_to_xy": staticmethod(lambda rc: np.array([rc[1] - 1.0, 1.0 - rc[0]]))})()

    @property
    def unwrapped(self):
        return self

    def reset(self, *, seed=None, options=None):
        obs, _ = super().reset(seed=seed, options=options)
        return obs, {"success": False}

    def step(self, action):
        obs, reward, _, truncated, _ = super().step(action)
        terminated = self.compute_terminated(obs["achieved_goal"], obs["desired_goal"], {})
        return obs, reward, terminated, truncated or self.t >= self.spec.max_episode_steps, {"success": reward == 1.0}

    def compute_terminated(self, achieved_goal, desired_goal, info):
        if self.continuing_task:
            return False
        return bool(np.linalg.norm(np.asarray(achieved_goal) - desired_goal) <= 0.3)


def adapted_stand_in(continuing=True):
    """The stand-in maze as gymgoal.make returns a sparse PointMaze: adapted, reward range (0, 1)."""
    return gymgoal.GoalEnvAdapter(StandInPointMaze(continuing_task=continuing), (0.0, 1.0))


def test_adapter_vectorises_compute_terminated_and_reads_success():
    """Catches a batch of relabelled goals all getting one terminal flag (PointMaze's compute_terminated
    is not vectorised), and success never being seen because PointMaze calls it info["success"]."""
    ag = np.array([[0.0, 0.0], [0.5, 0.0], [0.1, 0.1]])
    g = np.zeros((3, 2))
    episodic = adapted_stand_in(continuing=False)
    assert episodic.compute_terminated(ag, g, {}).tolist() == [True, False, True]  # row by row
    assert episodic.compute_reward(ag, g, {}).tolist() == [1.0, 0.0, 1.0]
    continuing = adapted_stand_in()
    assert continuing.compute_terminated(ag, g, {}).tolist() == [False] * 3 and continuing.continuing
    assert not episodic.continuing and continuing.max_steps == 12
    assert checks.check_env(continuing) == (4, 2, 2)
    obs, info = continuing.reset(seed=0)
    continuing.env.goal = obs["achieved_goal"].astype(np.float64)  # put the goal under the robot
    assert continuing.step(np.zeros(2))[4]["is_success"] is True
    centres, size = continuing.walls()
    assert size == 1.0 and len(centres) == 8 and [0.0, 0.0] not in centres.tolist()  # the open centre cell

    class NaNMaze(StandInPointMaze):  # a NaN cast to bool is True: every relabelled transition terminal, unsaid
        def compute_terminated(self, achieved_goal, desired_goal, info):
            return np.full(np.shape(achieved_goal)[:-1], np.nan)

    with pytest.raises(ValueError, match=re.escape("compute_terminated() returned [nan nan nan], not booleans")):
        gymgoal.GoalEnvAdapter(NaNMaze(continuing_task=False), (0.0, 1.0)).compute_terminated(ag, g, {})


def test_make_passes_the_maze_options_and_derives_the_reward_range(monkeypatch):
    """Catches --continuing or --max-steps not reaching gymnasium.make, a dense-reward maze clipped as if
    sparse, or an unknown id raising something other than a ValueError (the CLI's one line)."""
    made = []

    class FakeGymnasium:
        class error:
            class Error(Exception):
                pass

        @classmethod
        def make(cls, env_id, **kwargs):
            if "Nope" in env_id:
                raise cls.error.Error(f"Environment `{env_id}` doesn't exist.")
            if "Push" in env_id:  # what FetchReach did under MuJoCo 4: an assertion inside Gymnasium-Robotics
                raise AssertionError("")
            made.append((env_id, kwargs))
            env = StandInPointMaze(continuing_task=kwargs.get("continuing_task", False))
            env.reward_type = "dense" if "Dense" in env_id else "sparse"
            return env

    monkeypatch.setattr(gymgoal, "_import_robotics", lambda env_id: FakeGymnasium)
    env = gymgoal.make("PointMaze_UMaze-v3", max_steps=50, continuing=False)
    assert made[-1] == ("PointMaze_UMaze-v3", {"disable_env_checker": True, "continuing_task": False,
                                               "max_episode_steps": 50})  # the Guard checks in its checker's place
    assert env.reward_range == (0.0, 1.0) and not env.continuing
    assert gymgoal.make("PointMaze_UMazeDense-v3").reward_range is None
    assert made[-1][1] == {"disable_env_checker": True, "continuing_task": True}  # the env's own time limit
    assert gymgoal.make("FetchReach-v4").reward_range == (-1.0, 0.0) and made[-1][1] == {"disable_env_checker": True}  # baselines' clip
    assert gymgoal.make("FetchReachDense-v4").reward_range is None
    with pytest.raises(ValueError, match="env 'PointMaze_Nope-v3': Environment `PointMaze_Nope-v3` doesn't exist"):
        gymgoal.make("PointMaze_Nope-v3")
    with pytest.raises(ValueError, match=r"env 'FetchPush-v4' could not be built: AssertionError.* at .*:\d+ \(mujoco .*requirements-extra"):
        gymgoal.make("FetchPush-v4")


@pytest.mark.parametrize("continuing", [True, False])
def test_maze_stand_in_trains_with_the_right_terminal_flags(continuing):
    """Catches a continuing task storing terminal transitions (its Bellman targets would stop bootstrapping
    at a reached goal it never leaves) or an episodic maze losing them; and success read from info."""
    hist = checked_train(Config(strategy="final", hidden=8, depth=2, episodes=30, batch_size=8, n_eval=2, seed=3),
                 env_factory=lambda: adapted_stand_in(continuing))
    assert hist["diverged"] is None and hist["agent"].critic.sizes == [8, 8, 8, 1]
    if continuing:  # final's goal is reached by the last transition, but that is never terminal
        assert hist["train_length"].tolist() == [12] * 30 and np.all(hist["relabel_success"] == 0)
    else:
        assert np.all(hist["relabel_success"] > 0) and np.all(hist["train_length"] <= 12)
    lucky = hist["train_success"].astype(bool)
    assert lucky.any() and np.all(hist["train_return"][lucky] > 0)  # success comes from info["success"]


FAULTY_ENVS = """'''Goal envs that break as a real env might: NaN or inf values, info None, an exception (the env-fault tests).'''
import gymnasium as gym
import numpy as np


class Faulty(gym.Env):
    def __init__(self, fault, after=0):
        box = gym.spaces.Box(-2.0, 2.0, (1,), np.float64)
        self.observation_space = gym.spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.fault, self.t, self.after, self.resets = fault, 0, after, 0  # after: resets before the fault comes

    def _obs(self, value=0.0):
        return {"observation": np.array([value]), "achieved_goal": np.zeros(1), "desired_goal": np.ones(1)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.resets = 0, self.resets + 1
        return self._obs(np.nan if self.fault == "reset" else 0.0), {}

    def step(self, action):
        self.t += 1
        late = self.t == 3 and self.resets > self.after
        if late and self.fault == "raise":
            raise RuntimeError("the simulator's solver blew up")
        if late and self.fault == "interrupt":
            raise KeyboardInterrupt
        if late and self.fault == "exit":
            raise SystemExit(3)
        obs = self._obs(np.inf if late and self.fault == "step" else 0.0)
        reward = float("nan") if late and self.fault == "reward" else -1.0
        info = None if late and self.fault == "info" else {}
        return obs, reward, False, self.t >= 5, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -np.ones(np.shape(achieved_goal)[:-1])

    def compute_terminated(self, achieved_goal, desired_goal, info):
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)


for fault in ("reset", "step", "reward", "info", "raise", "interrupt", "exit"):
    gym.register(f"Faulty{fault.capitalize()}-v0", entry_point=lambda fault=fault: Faulty(fault), max_episode_steps=5)
    gym.register(f"Faulty{fault.capitalize()}Later-v0", entry_point=lambda fault=fault: Faulty(fault, after=4),
                 max_episode_steps=5)
"""


@pytest.mark.parametrize("fault, fragment", [
    ("Reset", "the env's reset() returned a non-finite observation: [nan]"),
    ("Step", "the env's step() returned a non-finite observation: [inf]"),
    ("Reward", "the env's step() returned the reward nan"),
    ("Info", "the env's step() returned info None (NoneType), not a dict"),
    ("Raise", "the env's step() raised RuntimeError: the simulator's solver blew up"),
    ("Interrupt", "the env's step() raised KeyboardInterrupt"),  # no Ctrl-C: not "interrupted before any run started"
    ("Exit", "the env's step() raised SystemExit: 3"),  # not the command's status 3 with nothing said
])
def test_an_env_fault_is_named_as_the_envs_in_one_line_in_a_run_as_in_a_sweep(fault, fragment, tmp_path):
    """Catches a NaN or inf from a Gymnasium env reported as the algorithm diverging (and sent to the paper's
    errata), a NaN observation reported as "action must be finite", and info None as a 29-line traceback in a
    single run where a sweep gave one line."""
    pytest.importorskip("gymnasium", reason="gymnasium is an optional extra (pip install -r requirements-test.txt)")
    import subprocess
    import sys
    from pathlib import Path

    seeds = "2" if fault in ("Step", "Info", "Exit") else "1"  # a sweep's workers, and the single run's own process
    (tmp_path / "faultyenvs.py").write_text(FAULTY_ENVS)
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, str(root / "maxher.py"), "--env", f"faultyenvs:Faulty{fault}-v0", "--seeds",
                           seeds, "--episodes", "5", "--quiet", "--no-plot", "--out", str(tmp_path / "runs")],
                          capture_output=True, text=True, timeout=600, env={**__import__("os").environ,
                                                                            "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and "diverged" not in proc.stderr, proc.stderr
    failed = [line for line in proc.stderr.splitlines() if " failed: ValueError: " in line]
    assert len(failed) == int(seeds) and all(fragment in line for line in failed), proc.stderr


@pytest.mark.parametrize("fault", ["Raise", "Interrupt", "Exit", "Reward"])
@pytest.mark.parametrize("seeds", ["1", "2"])
def test_an_env_fault_after_some_episodes_keeps_them(fault, seeds, tmp_path):
    """Catches an env fault mid-run losing the run's finished episodes ("nothing of it was saved"): the env here
    faults in the fourth episode of each env it makes (evaluation envs too); the run fails in one line naming the
    fault, its finished episodes are saved, and the command exits 1 -- in a single run as in a sweep's workers."""
    pytest.importorskip("gymnasium", reason="gymnasium is an optional extra (pip install -r requirements-test.txt)")
    import csv
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "faultyenvs.py").write_text(FAULTY_ENVS)
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, str(root / "maxher.py"), "--env", f"faultyenvs:Faulty{fault}Later-v0",
                           "--seeds", seeds, "--episodes", "8", "--eval-every", "100", "--quiet", "--no-plot", "--out",
                           str(tmp_path / "runs")], capture_output=True, text=True, timeout=600,
                          env={**__import__("os").environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    failed = [line for line in proc.stderr.splitlines() if " failed: ValueError: the env's" in line]
    assert len(failed) == int(seeds) and all("finished episodes are in" in line for line in failed), proc.stderr
    for metrics in (tmp_path / "runs").glob("*/max/seed*/metrics.csv"):
        with open(metrics) as f:
            assert 1 <= len(list(csv.DictReader(f))) < 8, metrics  # the episodes before the fault, not the plan's
    assert len(list((tmp_path / "runs").glob("*/max/seed*/metrics.csv"))) == int(seeds)


def test_a_stopped_fetch_push_run_resumes_from_its_checkpoint_bit_for_bit(tmp_path):
    """Catches state a MuJoCo env keeps that a checkpoint misses (its Generator, which draws the block and the goal;
    anything the simulator carries from one episode to the next): FetchPush stopped after episode 5, a checkpoint
    every 3, trained again from it, against the run never stopped."""
    pytest.importorskip("gymnasium_robotics", reason="Gymnasium-Robotics is an optional extra "
                        "(pip install -r requirements-test.txt)")
    import maxher

    cfg = Config(env="FetchPush-v4", strategy="future", episodes=10, seed=7, eval_every=2, n_eval=2)
    whole = checked_train(cfg)
    checkpoint, done, seen = Checkpoint(tmp_path / "c.pkl", every=3), [], []
    checked_train(cfg, callback=lambda m, row: done.append(m), should_stop=lambda: len(done) >= 5, checkpoint=checkpoint)
    again = checked_train(cfg, callback=lambda m, row: seen.append(m), checkpoint=checkpoint)
    assert seen[0] == 4
    for key in maxher.METRICS:
        if key != "wall_time":
            assert np.array_equal(whole[key], again[key], equal_nan=True), key
    assert np.array_equal(whole["agent"].actor.params.flat, again["agent"].actor.params.flat)
