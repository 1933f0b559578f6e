"""Gymnasium goal envs for train(), above all Gymnasium-Robotics' PointMaze: the optional extra.

    pip install -r requirements-extra.txt          # gymnasium-robotics and mujoco
    python maxher.py --env PointMaze_UMaze-v3 --strategy max

The core of the project never imports this file's dependencies: ``make`` imports
them when it is called, and without them raises MissingExtra, which says what to
install.  ``GoalEnvAdapter`` turns such an env into what train() reads
(tooling.checks.check_env), the way HER implementations for these envs do it:

  * the observation is not the goal: ``observation`` (PointMaze: position and
    velocity) is what the networks see, ``achieved_goal`` (position) is what HER
    relabels with -- nothing here assumes they are the same;
  * continuing tasks (PointMaze's ``continuing_task=True``, its default) never
    terminate on success: an episode ends only by the time limit, so no stored
    transition is terminal and every Bellman target bootstraps;
  * the reward range, which Gymnasium 1.x envs no longer declare, is given here
    for the envs whose documentation states it (SPARSE_REWARDS), so that the
    Bellman target can be clipped (maxher.target_bounds); other envs, and dense
    rewards, are not clipped;
  * compute_terminated is vectorised when the env's is not (PointMaze's returns
    one bool for a whole batch), and answered at once where it is False whatever the
    goals (a continuing maze, Fetch); ``info["success"]`` is also given as
    ``info["is_success"]``, the key train() and evaluate() read.
"""

import contextlib
import importlib.metadata
import io
import traceback

import numpy as np

import envs as envs_module

EXTRA = "pip install -r requirements-extra.txt  (gymnasium-robotics and mujoco)"
# Sparse rewards from the envs' documentation: PointMaze pays 1 within 0.45 of the goal, else 0 (its
# "Dense" ids pay exp(-distance) on every step: no clip is derived for those); Fetch pays -1 until the goal is
# within 0.05, then 0, which clips the target to [-1 / (1 - gamma), 0] as OpenAI baselines' HER does.
SPARSE_REWARDS = {"PointMaze": (0.0, 1.0), "Fetch": (-1.0, 0.0)}


class MissingExtra(ValueError):
    """The optional extras (Gymnasium-Robotics, MuJoCo) are not installed."""


def _import_robotics(env_id):
    try:
        import gymnasium
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            import gymnasium_robotics  # prints a notice about Adroit envs on import: not ours to show
    except ImportError as err:
        raise MissingExtra(f"env {env_id} needs the optional extras: {EXTRA} ({err})") from None
    gymnasium.register_envs(gymnasium_robotics)
    return gymnasium


def is_maze(env_id):
    """PointMaze and AntMaze ids: the envs that take ``continuing_task``."""
    return "Maze" in env_id


def make(env_id, max_steps=None, continuing=True, gamma=None):
    """The Gymnasium env ``env_id``, adapted: ``max_steps`` replaces its time limit (None: its own);
    ``continuing`` is PointMaze's ``continuing_task`` (maze ids only); ``gamma``, the run's discount, bounds a
    continuing task's Q (GoalEnvAdapter).  ValueError for an unknown id."""
    gymnasium = _import_robotics(env_id)
    kwargs = {"continuing_task": continuing} if is_maze(env_id) else {}
    if max_steps is not None:
        kwargs["max_episode_steps"] = max_steps
    try:
        env = gymnasium.make(env_id, disable_env_checker=True, **kwargs)  # the Guard checks every call, in one line
    except gymnasium.error.Error as err:  # an unknown id or version
        raise ValueError(f"env {env_id!r}: {err}") from None
    except Exception as err:  # the env's own code failed: e.g. FetchReach's AssertionError under MuJoCo 4
        raise ValueError(f"env {env_id!r} could not be built: {failure(err)} (requirements-extra.txt has the "
                         f"versions it was tested with)") from None
    family = next((name for name in SPARSE_REWARDS if env_id.startswith(name)), None)
    sparse = getattr(env.unwrapped, "reward_type", None) == "sparse"
    return GoalEnvAdapter(env, SPARSE_REWARDS[family] if family and sparse else None, maze=is_maze(env_id),
                          robot=is_robot(env), gamma=gamma)


def continuing_range(reward_range, gamma):
    """The reward range by which maxher.target_bounds clips a continuing task's Bellman target: target_bounds takes r_max
    as paid once, on the terminal step, but a continuing task pays it at every step, so its Q reaches r_max / (1 - gamma)
    (README, choices)."""
    r_min, r_max = reward_range
    return r_min, max(r_max, r_max / (1 - gamma))


def failure(err):
    """'AssertionError at gymnasium_robotics/utils/mujoco_utils.py:142 (mujoco 4.1.0)': where the env's code failed."""
    try:
        mujoco = "mujoco " + importlib.metadata.version("mujoco")
    except importlib.metadata.PackageNotFoundError:
        mujoco = "mujoco not installed"
    where = traceback.extract_tb(err.__traceback__)[-1]
    path = where.filename.split("site-packages/")[-1]
    return f"{type(err).__name__}{': ' + str(err) if str(err) else ''} at {path}:{where.lineno} ({mujoco})"


def is_robot(env):
    """Whether ``env`` is a Gymnasium-Robotics robot env (Fetch) that keeps BaseRobotEnv's compute_terminated,
    which is False whatever the goals (gymnasium_robotics/envs/robot_env.py)."""
    try:
        from gymnasium_robotics.envs.robot_env import BaseRobotEnv
    except ImportError:
        return False
    return getattr(type(env.unwrapped), "compute_terminated", None) is BaseRobotEnv.compute_terminated


def as_terminated(out):
    """An env's compute_terminated answer as booleans; ValueError if it is not booleans or 0/1 (a NaN cast to bool
    would make every relabelled transition terminal, silently): an env fault, named as the Guard names others."""
    out = np.asarray(out)
    if not (out.dtype == bool or np.issubdtype(out.dtype, np.number) and np.all((out == 0) | (out == 1))):
        raise ValueError(f"the env's compute_terminated() returned {np.array2string(out, threshold=6)}, not booleans "
                         "(an env fault, not the algorithm's)")
    return out.astype(bool)


class GoalEnvAdapter:
    """A Gymnasium goal env as train() reads it (see the module docstring)."""

    def __init__(self, env, reward_range=None, maze=False, robot=False, gamma=None):
        self.env = env
        self.observation_space, self.action_space, self.spec = env.observation_space, env.action_space, env.spec
        self.continuing = bool(getattr(env.unwrapped, "continuing_task", False))
        if reward_range is not None and self.continuing and gamma is not None:
            reward_range = continuing_range(reward_range, gamma)
        self.reward_range = reward_range  # (r_min, r_max) as the target's clip reads it, or None: not clipped
        self.max_steps = env.spec.max_episode_steps if env.spec is not None else None
        # True for a continuing maze task, whose compute_terminated is False whatever the goals (gymnasium_robotics/
        # envs/maze/maze_v4.py), and for a robot env (Fetch), whose is always False (envs/robot_env.py); both answer
        # one pair at a time, which row by row cost Max HER 20 ms per 16,384 rows.
        self.never_terminates = (maze and self.continuing) or robot
        # The evaluation's measure (maxher.METRICS): a robot env's (Fetch) is the field's, is_success at the last step
        # (OpenAI baselines, Stable-Baselines3); the others' is their own, the goal reached at some step.
        self.success_at = "last" if robot else "any"

    @property
    def np_random(self):
        """The env's Generator (Gymnasium's ``np_random``): what reset draws a new episode from."""
        return self.env.np_random

    @staticmethod
    def _info(info, method):
        if not isinstance(info, dict):  # the env's fault: name it before reading it (the Guard checks the rest)
            raise ValueError(f"the env's {method}() returned info {info!r} ({type(info).__name__}), not a dict")
        return {**info, "is_success": bool(info.get("is_success", info.get("success", False)))}

    def reset(self, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, self._info(info, "reset")

    def step(self, action):
        obs, r, terminated, truncated, info = self.env.step(action)
        return obs, float(r), bool(terminated), bool(truncated), self._info(info, "step")

    def compute_reward(self, achieved_goal, desired_goal, info):
        return np.asarray(self.env.unwrapped.compute_reward(achieved_goal, desired_goal, info), dtype=np.float64)

    def compute_terminated(self, achieved_goal, desired_goal, info):
        """Row by row when the env's own method does not return one value per row."""
        achieved_goal, desired_goal = np.asarray(achieved_goal), np.asarray(desired_goal)
        if self.never_terminates:
            return np.zeros(achieved_goal.shape[:-1], dtype=bool)
        out = np.asarray(self.env.unwrapped.compute_terminated(achieved_goal, desired_goal, info))
        if out.shape == achieved_goal.shape[:-1]:
            return as_terminated(out)
        flat = [self.env.unwrapped.compute_terminated(a, d, info) for a, d in
                zip(achieved_goal.reshape(-1, achieved_goal.shape[-1]), desired_goal.reshape(-1, desired_goal.shape[-1]))]
        return as_terminated(np.array(flat)).reshape(achieved_goal.shape[:-1])

    def walls(self):
        """(x, y) centres of the maze's wall cells and the cell size, for figures; None if not a maze."""
        maze = getattr(self.env.unwrapped, "maze", None)
        if maze is None:
            return None
        cells = [maze.cell_rowcol_to_xy(np.array([i, j])) for i, row in enumerate(maze.maze_map)
                 for j, c in enumerate(row) if c == 1]
        return np.array(cells), float(maze.maze_size_scaling)

    def close(self):
        self.env.close()


def rollouts(act, envs, seeds, record=False, poll=lambda: None):
    """envs.rollouts in any goal env: one noise-free episode of the policy ``act(o, g) -> a`` (batched) in each env
    (reset with its seed), in lockstep, the evaluation of Sec. VI-A (the paper's tasks: envs.rollouts itself).

    Returns success (n,): the goal was reached at some step; final (n,): ``info["is_success"]`` of the last step,
    the field's measure on Fetch (OpenAI baselines, Stable-Baselines3); return (n,); and, if ``record``, each
    episode's achieved goals (list of (T_i+1, goal_dim)) and desired goal.
    """
    if envs_module.one_point_task(envs):
        return envs_module.rollouts(act, envs, seeds, record, poll)
    obs = [env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)]
    n = len(envs)
    success, final, ret = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.zeros(n)
    paths = [[o["achieved_goal"]] for o in obs]
    goals = [o["desired_goal"] for o in obs]
    active = list(range(n))
    while active:
        poll()  # the caller's stop (raises), once a lockstep step
        o = np.stack([obs[i]["observation"] for i in active])
        g = np.stack([obs[i]["desired_goal"] for i in active])
        a = act(o, g)  # (n_active, act_dim)
        still = []
        for row, i in enumerate(active):
            obs[i], r, terminated, truncated, info = envs[i].step(a[row])
            ret[i] += r
            final[i] = bool(info.get("is_success", terminated))  # the last step's, once the episode is over
            success[i] |= final[i]
            if record:
                paths[i].append(obs[i]["achieved_goal"])
            if not (terminated or truncated):
                still.append(i)
        active = still
    out = {"success": success, "final": final, "return": ret}
    if record:
        out["paths"] = [np.array(p) for p in paths]
        out["goals"] = np.array(goals)
    return out
