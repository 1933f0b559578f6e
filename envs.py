"""The paper's point-robot goal tasks (Sec. V), in the Gymnasium goal-env style.

    env = PointGoalEnv(dim=1)                 # or dim=2
    obs, info = env.reset(seed=0)             # obs: dict of three arrays
    obs, r, terminated, truncated, info = env.step(action)
    env.compute_reward(achieved, desired, info)   # vectorised, used by HER

    rollouts(act, envs, seeds)                # noise-free episodes of a policy, in lockstep (Sec. VI-A)
    landscape_points(env)                     # the (s, a, g) grid of Fig. 5 and Fig. 6

No Gymnasium import: the spaces below only carry ``low``, ``high``, ``shape`` and a ``sample(rng)``.  The paper
leaves the time step, episode length, start/goal distribution and wall behaviour open; each is a constructor argument
whose default is explained in the README's "choices the paper leaves open".
"""

import math
import numbers

import numpy as np

MIN_TOLERANCE = 1e-6  # a smaller goal window is below what the float64 dynamics can be relied on to hit
MAX_REDRAWS = 10_000  # start positions drawn before reset() gives up (only a tolerance near the box can need more)


def is_integer(x):
    """An integer (Python's or NumPy's), and not a bool."""
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def is_finite_number(x):
    """A finite real number (an integer or a float), and not a bool."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


class Box:
    """A box ``[low, high]`` of float64 vectors (a minimal ``gymnasium.spaces.Box``)."""

    def __init__(self, low, high):
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        self.shape = self.low.shape
        self.dtype = np.float64

    def sample(self, rng):
        """A uniform draw from the box, using the given numpy Generator."""
        return self.low + (self.high - self.low) * rng.random(self.shape)

    def __repr__(self):
        return f"Box(low={self.low.tolist()}, high={self.high.tolist()})"


class PointGoalEnv:
    """A holonomic point robot that must reach a goal position (Sec. V).

    dim=1: position on the line [-5, 5].  dim=2: position in the 3 x 3 square [-1.5, 1.5]^2.  Action: a velocity,
    each component in [-1, 1]; actions outside that range are clipped to it.  Dynamics: s' = s + a * dt, then
    clipped to the box (the robot stops at a wall).

    Reward: ``goal_reward`` (+100) on reaching within ``tolerance`` (0.05, Euclidean) of the goal, which also
    *terminates* the episode; otherwise ``step_reward`` (-1).  After ``max_steps`` steps the episode is *truncated*:
    a time limit, not a terminal state.

    Start and goal are drawn independently and uniformly from the box; a start already within the tolerance of the
    goal is redrawn, so no episode is won at t = 0.
    """

    def __init__(self, dim=1, dt=0.1, max_steps=100, tolerance=0.05,
                 goal_reward=100.0, step_reward=-1.0):
        if isinstance(dim, bool) or dim not in (1, 2):
            raise ValueError(f"dim must be 1 or 2, got {dim!r}")
        half = 5.0 if dim == 1 else 1.5
        if not (is_integer(max_steps) and max_steps >= 1):
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if not (is_finite_number(dt) and 0 < dt <= 2 * half):
            raise ValueError(f"dt must be a finite number in (0, {2 * half:g}] (a step no longer than the box), "
                             f"got {dt!r}")
        if not (is_finite_number(tolerance) and MIN_TOLERANCE <= tolerance < half):
            raise ValueError(f"tolerance must lie in [{MIN_TOLERANCE:g}, {half:g}): at {half:g} or more most episodes "
                             f"would start solved (the box is [{-half:g}, {half:g}]), got {tolerance!r}")
        if not (is_finite_number(goal_reward) and is_finite_number(step_reward)):
            raise ValueError("goal_reward and step_reward must be finite numbers")
        self.dim = dim
        self.dt = float(dt)
        self.max_steps = int(max_steps)
        self.tolerance = float(tolerance)
        self.goal_reward = float(goal_reward)
        self.step_reward = float(step_reward)
        box = Box(-half * np.ones(dim), half * np.ones(dim))
        self.observation_space = {"observation": box, "achieved_goal": box, "desired_goal": box}
        self.action_space = Box(-np.ones(dim), np.ones(dim))
        self.reward_range = (min(self.step_reward, self.goal_reward), max(self.step_reward, self.goal_reward))
        self._rng = None
        self._pos = None
        self._goal = None
        self._t = 0
        self._done = True

    # -- the Gymnasium goal-env interface ------------------------------------
    @property
    def np_random(self):
        """The env's Generator, as Gymnasium's ``env.np_random`` (made on first use, like reset's)."""
        if self._rng is None:
            self._rng = np.random.default_rng()
        return self._rng

    def reset(self, seed=None, options=None):
        """Start a new episode.  ``seed`` reseeds the env's Generator (as in Gymnasium).

        ``options`` (as in Gymnasium) may hold "start" and/or "goal", each a
        position in the box, to begin a chosen episode instead of a random one.
        """
        options = {} if options is None else options
        if not isinstance(options, dict) or set(options) - {"start", "goal"}:
            raise ValueError(f"options must be None or a dict with keys 'start' and/or 'goal', got {options!r}")
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        box = self.observation_space["observation"]
        self._goal = self._position(options["goal"], "goal") if "goal" in options else box.sample(self._rng)
        if "start" in options:
            self._pos = self._position(options["start"], "start")
        else:
            for _ in range(MAX_REDRAWS):
                self._pos = box.sample(self._rng)
                if np.linalg.norm(self._pos - self._goal) > self.tolerance:  # never start solved
                    break
            else:
                raise RuntimeError(f"no start farther than the tolerance {self.tolerance} from the goal "
                                   f"in {MAX_REDRAWS} draws")
        self._t = 0
        self._done = False
        return self._obs(), {"is_success": False}

    def _position(self, value, name):
        """A position given in reset's options, checked to lie in the box."""
        box = self.observation_space["observation"]
        p = np.array(value, dtype=np.float64)
        if p.shape != box.shape or not np.all((box.low <= p) & (p <= box.high)):
            raise ValueError(f"options[{name!r}] must be a position of shape {box.shape} inside {box}, got {value!r}")
        return p

    def step(self, action):
        """Move by ``clip(action, -1, 1) * dt``; returns (obs, reward, terminated, truncated, info)."""
        if self._done:
            raise RuntimeError("the episode has ended: call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action must be finite, got {action.tolist()}")
        self._pos = self.move(self._pos, action)
        self._t += 1
        obs = self._obs()
        terminated = bool(self.compute_terminated(obs["achieved_goal"], self._goal, {}))
        info = {"is_success": terminated}
        reward = float(self.compute_reward(obs["achieved_goal"], self._goal, info))  # one definition
        truncated = (self._t >= self.max_steps) and not terminated
        self._done = terminated or truncated
        return obs, reward, terminated, truncated, info

    def move(self, pos, action):
        """The dynamics of step for one position (dim,) or a batch (B, dim): s' = clip(s + clip(a, -1, 1) dt)."""
        action = np.minimum(np.maximum(action, self.action_space.low), self.action_space.high)
        box = self.observation_space["observation"]
        pos = pos + action * self.dt  # s' = s + a dt
        return np.minimum(np.maximum(pos, box.low), box.high)  # stop at the walls

    def compute_reward(self, achieved_goal, desired_goal, info):
        """+100 within tolerance, else -1.  Shapes (..., dim) -> (...): (B, dim) gives (B,)."""
        reached = self.compute_terminated(achieved_goal, desired_goal, info)
        return np.where(reached, self.goal_reward, self.step_reward)

    def compute_terminated(self, achieved_goal, desired_goal, info):
        """True where the achieved goal is within tolerance of the desired one (vectorised).

        Both arguments have the same shape (..., dim); anything else is a ValueError
        (NumPy would broadcast (N, 2) against (N, 1) silently)."""
        achieved_goal = np.asarray(achieved_goal, dtype=np.float64)
        desired_goal = np.asarray(desired_goal, dtype=np.float64)
        if achieved_goal.shape != desired_goal.shape or achieved_goal.shape[-1:] != (self.dim,):
            raise ValueError(f"achieved_goal and desired_goal must both have shape (..., {self.dim}), "
                             f"got {achieved_goal.shape} and {desired_goal.shape}")
        gap = achieved_goal - desired_goal
        return np.sqrt((gap * gap).sum(axis=-1)) <= self.tolerance  # Euclidean distance

    def _obs(self):
        return {"observation": self._pos.copy(), "achieved_goal": self._pos.copy(),
                "desired_goal": self._goal.copy()}


# ----------------------------------------------------------------------------
# Running a policy in these envs: the paper's evaluation (Sec. VI-A) and the grids of Fig. 5 and 6
# ----------------------------------------------------------------------------
def rollouts(act, envs, seeds, record=False, poll=lambda: None):
    """Run one noise-free episode of the policy ``act(o, g) -> a`` (batched) in each env (reset with its seed), in
    lockstep: the evaluation of Sec. VI-A, in PointGoalEnvs of one task (the repository's tooling/gymgoal.py runs
    any goal env).  Returns success (n,): the goal was reached at some step; final (n,): the goal reached at the last
    step; return (n,); and, if ``record``, each episode's achieved goals (list of (T_i+1, goal_dim)) and desired goal.
    """
    if not one_point_task(envs):
        raise ValueError("rollouts() runs PointGoalEnvs of one task (the same dim, dt, tolerance, step limit, rewards)")
    return evaluate_point(act, envs[0], [env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)], record, poll)


def one_point_task(envs):
    """Whether ``envs`` are PointGoalEnvs of one task (the same dim, dt, tolerance, step limit and rewards)."""
    task = lambda e: (type(e), e.dim, e.dt, e.tolerance, e.max_steps, e.goal_reward, e.step_reward)  # noqa: E731
    return all(type(e) is PointGoalEnv for e in envs) and len({task(e) for e in envs}) == 1


def evaluate_point(act, env, obs, record, poll=lambda: None):
    """rollouts() for PointGoalEnvs of one task, just reset to ``obs``: every episode moved in one batch per step
    with env.move, compute_terminated and compute_reward, the numbers of stepping each env (tested) at a
    fraction of the cost (evaluation was about 45% of a default 2D run).  The envs themselves are not stepped."""
    pos = np.stack([o["observation"] for o in obs])  # (n, dim): the position is the observation here
    goal = np.stack([o["desired_goal"] for o in obs])
    n = len(obs)
    success, ret = np.zeros(n, dtype=bool), np.zeros(n)
    paths = [[o["achieved_goal"]] for o in obs]
    active, t = np.arange(n), 0
    while active.size:
        poll()  # the caller's stop (raises), once a lockstep step
        here, there = pos[active], goal[active]
        a = act(here, there)  # (n_active, act_dim)
        here = pos[active] = env.move(here, a)
        reached = env.compute_terminated(here, there, {})
        ret[active] += np.where(reached, env.goal_reward, env.step_reward)  # env.compute_reward, from `reached`
        success[active] |= reached
        t += 1
        if record:
            for i in active:
                paths[i].append(pos[i].copy())
        active = active[~reached & (t < env.max_steps)]  # terminated, or truncated by the step limit
    out = {"success": success, "final": success.copy(), "return": ret}  # an episode ends at its goal: final = reached
    if record:
        out["paths"] = [np.array(p) for p in paths]
        out["goals"] = goal
    return out


def landscape_points(env, n=41):
    """The (s, a, g) points of Fig. 5 / Fig. 6's grids, the goal fixed at 0: (o, a, g, column axis, row axis).

    1-D state: Q(s, a, g=0) over s (columns) x a (rows).  2-D state: Q(s=[x, y], a=0, g=0) over x (columns) x y
    (rows).  None for other shapes.
    """
    box, act = env.observation_space["observation"], env.action_space
    if box.shape == (1,) and act.shape == (1,):
        xs = np.linspace(box.low[0], box.high[0], n)
        ys = np.linspace(act.low[0], act.high[0], n)
        s, a = np.meshgrid(xs, ys)  # (n, n) each
        o, a = s.reshape(-1, 1), a.reshape(-1, 1)
    elif box.shape == (2,):
        xs = np.linspace(box.low[0], box.high[0], n)
        ys = np.linspace(box.low[1], box.high[1], n)
        x, y = np.meshgrid(xs, ys)
        o = np.stack([x.ravel(), y.ravel()], axis=1)
        a = np.zeros((n * n,) + act.shape)
    else:
        return None
    return o, a, np.zeros((n * n, env.observation_space["desired_goal"].shape[0])), xs, ys
