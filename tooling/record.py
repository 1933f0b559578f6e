"""What train() records besides learning: the recording hook, evaluation and Q-landscape snapshots.

    Recorder(cfg, env, eval_envs, eval_rng)   train()'s default ``recorder``: metrics by name
                                              (METRICS), the paper's evaluation, Q snapshots and,
                                              with cfg.ground_truth, the critic against Q*
    evaluate(actor, envs, seeds)              noise-free episodes in lockstep (Sec. VI-A)
    q_landscape(critic, env)                  the grids of Fig. 5 and Fig. 6
    first_reach, sustained_from, trailing_mean, relabel_stats    the per-run summaries

None of it is Algorithm 1: train() calls ``recorder.record(...)`` once at the end of every
episode, and ``recorder.history(agent)`` once at the end.
"""

import dataclasses
import time

import numpy as np

from envs import PointGoalEnv
from maxher import policy, q_value, target_bounds

# A critic whose mean squared Bellman error stays above (DIVERGED_SPAN x the width of Q's attainable
# range)^2 for DIVERGED_EPISODES episodes has diverged, though its numbers are finite (the paper's
# algorithm as printed: |Q| near 1e8).  A run that reached 0.9 evaluation success and ends below
# COLLAPSED_BELOW has collapsed (studies/README.md, "Why 1D runs collapse").
DIVERGED_SPAN, DIVERGED_EPISODES, COLLAPSED_BELOW = 100.0, 5, 0.6

METRICS = ("train_return", "train_success", "train_length", "epsilon", "critic_loss",
           "actor_loss", "eval_success", "eval_return", "relabel_success", "relabel_time",
           "relabel_distance", "relabel_spread", "wall_time")


class Recorder:
    """train()'s recording hook: per-episode metrics by name (METRICS), evaluation and Q-landscape
    snapshots; with ``cfg.ground_truth`` (opt-in: studies/groundtruth.py) also the critic against Q*.

    A replacement passed as ``train(cfg, recorder=...)`` is built the same way and needs the same
    ``record``, ``history``, ``diverged`` and ``interrupted``.
    """

    def __init__(self, cfg, env, eval_envs, eval_rng):
        self.cfg, self.env, self.eval_envs, self.eval_rng = cfg, env, eval_envs, eval_rng
        self.rows = {m: [] for m in METRICS}
        self.snapshots = {"episode": [], "q": [], "axes": None, "truth": []}
        self.grid = None  # the fixed (s, a, g) points of against_q_star, made on first use
        self.diverged = None
        self.interrupted = False
        self.above = 0  # consecutive episodes with the critic loss beyond what Q's range allows
        reward_range = getattr(env, "reward_range", None)
        if reward_range is None:
            self.loss_limit = np.inf  # no range to judge by
        else:
            lo, hi = target_bounds(dataclasses.replace(cfg, clip_target=True), reward_range,
                                   getattr(env, "continuing", False))
            self.loss_limit = (DIVERGED_SPAN * (hi - lo)) ** 2
        self.start = time.perf_counter()

    def record(self, episode, E, ep, relabelled, agent, eps):
        """Record episode ``episode`` (1-based); returns its row of metrics."""
        row = {"train_return": E.ret, "train_success": E.success, "train_length": ep.T, "epsilon": eps}
        row["critic_loss"], row["actor_loss"] = np.mean(E.losses, axis=0) if E.losses else (np.nan, np.nan)
        every = self.cfg.snapshot_every
        snapshot = every and (episode % every == 0 or episode in (1, self.cfg.episodes))
        row["eval_success"] = row["eval_return"] = np.nan
        ev = None
        due = (episode - 1) % self.cfg.eval_every == 0 or episode == self.cfg.episodes  # the first, every k-th, the last
        if self.eval_envs and due:
            ev = evaluate(agent.actor, self.eval_envs, self.eval_rng.integers(2 ** 63, size=len(self.eval_envs)),
                          record=snapshot and self.cfg.ground_truth)  # the paths only against_q_star reads
            row["eval_success"], row["eval_return"] = ev["success"].mean(), ev["return"].mean()
        elif self.eval_envs:  # between evaluations: the latest one
            row["eval_success"], row["eval_return"] = self.rows["eval_success"][-1], self.rows["eval_return"][-1]
        (row["relabel_success"], row["relabel_time"], row["relabel_distance"],
         row["relabel_spread"]) = relabel_stats(ep, relabelled.g, relabelled.done)
        row["wall_time"] = time.perf_counter() - self.start
        self.watch_divergence(episode, row["critic_loss"])
        for m in METRICS:
            self.rows[m].append(row[m])
        if snapshot:
            land = q_landscape(agent.critic, self.env)
            if land is not None:
                self.snapshots["episode"].append(episode)
                self.snapshots["q"].append(land[0])
                self.snapshots["axes"] = land[1:]
                self.snapshots["truth"].append(self.against_q_star(agent, ev))
        return row

    def watch_divergence(self, episode, critic_loss):
        """Mark the run diverged once its critic loss has stayed beyond loss_limit for DIVERGED_EPISODES."""
        self.above = self.above + 1 if critic_loss > self.loss_limit else 0
        if self.above == DIVERGED_EPISODES and self.diverged is None:
            self.diverged = (f"the critic diverged though its numbers stay finite: its loss has been above "
                             f"{self.loss_limit:.3g}, a Bellman error {DIVERGED_SPAN:g} times the width of Q's "
                             f"attainable range, since episode {episode - DIVERGED_EPISODES + 1}")

    def against_q_star(self, agent, ev):
        """(RMS of Q - Q* over a fixed (s, a, g) grid, RMS over the (s, mu(s), g) the evaluation
        episodes visited, mean steps beyond the fewest possible in the successful ones), NaN where
        not defined (ground_truth off, an env other than the paper's, no evaluation, no success)."""
        if not (self.cfg.ground_truth and isinstance(self.env, PointGoalEnv)):
            return np.nan, np.nan, np.nan
        from studies import optimal  # the closed-form Q*, needed only here
        if self.grid is None:
            self.grid = optimal.evaluation_grid(self.env, *((21, 5, 5) if self.env.dim == 1 else (9, 3, 3)))
        rms = lambda o, a, g: float(np.sqrt(np.mean(  # noqa: E731
            (q_value(agent.critic, o, a, g)[0] - optimal.q_star(self.env, o, a, g, self.cfg.gamma)) ** 2)))
        visited = gap = np.nan
        if ev is not None:
            o = np.concatenate([p[:-1] for p in ev["paths"]])  # the observation is the position here
            g = np.concatenate([np.repeat(goal[None], len(p) - 1, axis=0) for p, goal in zip(ev["paths"], ev["goals"])])
            visited = rms(o, policy(agent.actor, o, g)[0], g)
            won = [(p, goal) for p, goal, ok in zip(ev["paths"], ev["goals"], ev["success"]) if ok]
            if won:
                fewest = optimal.min_steps(self.env, np.array([p[0] for p, _ in won]), np.array([gl for _, gl in won]))
                gap = float(np.mean([len(p) - 1 for p, _ in won] - fewest))
        return rms(*self.grid), visited, gap

    def history(self, agent):
        """The history dict of the run: every metric as an array, plus summaries and the agent."""
        out = {"config": dataclasses.asdict(self.cfg), "diverged": self.diverged, "interrupted": self.interrupted}
        for m in METRICS:
            out[m] = np.array(self.rows[m], dtype=np.float64)
        out["episode"] = np.arange(1, len(out["train_return"]) + 1)
        out["train_success_last10"] = trailing_mean(out["train_success"])
        out["train_return_last10"] = trailing_mean(out["train_return"])
        out["episodes_to_90_eval"] = first_reach(out["eval_success"])
        out["episodes_to_90_train"] = first_reach(out["train_success_last10"])
        out["episodes_to_sustained_90_eval"] = sustained_from(out["eval_success"])
        out["collapsed"] = collapse(out["eval_success"], out["episodes_to_90_eval"])
        truth = np.array(self.snapshots["truth"], dtype=np.float64).reshape(-1, 3)
        out["q_snapshots"] = {"episode": np.array(self.snapshots["episode"]),
                              "q": np.array(self.snapshots["q"]), "axes": self.snapshots["axes"],
                              "critic_rms_grid": truth[:, 0], "critic_rms_visited": truth[:, 1],
                              "optimality_gap": truth[:, 2]}
        out["agent"] = agent
        return out


def collapse(eval_success, reached):
    """'reached 0.9 ... ended at 0.29' if a run that reached 0.9 evaluation success ends below COLLAPSED_BELOW
    (the mean of its last 10 episodes), else None."""
    if reached is None or len(eval_success) == 0:
        return None
    final = float(np.mean(eval_success[-10:]))
    if not final < COLLAPSED_BELOW:
        return None
    return f"it reached 0.9 evaluation success at episode {reached} but ended at {final:.2f}"


def first_reach(curve, level=0.9):
    """1-based index of the first episode where ``curve`` >= level, or None."""
    hits = np.flatnonzero(np.asarray(curve) >= level)
    return int(hits[0]) + 1 if len(hits) else None


def sustained_from(curve, level=0.9):
    """1-based index of the first episode from which ``curve`` stays >= level to the end, or None."""
    below = np.flatnonzero(~(np.asarray(curve) >= level))
    start = below[-1] + 2 if len(below) else 1
    return int(start) if start <= len(curve) else None


def trailing_mean(x, window=10):
    """Mean of the last ``window`` entries at every episode; NaN until the window is full."""
    x = np.asarray(x, dtype=np.float64)
    out = np.full(len(x), np.nan)
    if len(x) >= window:
        c = np.cumsum(np.concatenate([[0.0], x]))
        out[window - 1:] = (c[window:] - c[:-window]) / window
    return out


def relabel_stats(ep, goals, done):
    """What the relabelling added: (fraction of successful transitions, mean time of the
    goal in the episode as j / T for goal = ag[j] (NaN if from elsewhere), mean
    distance of the goal to the episode's true goal, spread of the goals = RMS distance
    from their mean).  NaNs when nothing was added."""
    if len(goals) == 0:
        return np.nan, np.nan, np.nan, np.nan
    match = np.all(goals[:, None, :] == ep.ag[None, 1:, :], axis=2)  # (M, T): goal == ag[j]
    j = np.where(match.any(axis=1), match.argmax(axis=1) + 1.0, np.nan)
    when = float(np.nanmean(j)) / ep.T if np.isfinite(j).any() else np.nan
    distance = np.sqrt(np.sum((goals - ep.goal) ** 2, axis=1))
    spread = np.sqrt(np.mean(np.sum((goals - goals.mean(axis=0)) ** 2, axis=1)))
    return float(np.mean(done)), when, float(np.mean(distance)), float(spread)



def evaluate(actor, envs, seeds, record=False):
    """Run one noise-free episode in each env (reset with its seed), in lockstep.

    Returns success (n,), return (n,) and, if ``record``, each episode's
    achieved goals (list of (T_i+1, goal_dim)) and desired goal.
    """
    obs = [env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)]
    if one_point_task(envs):
        return evaluate_point(actor, envs[0], obs, record)
    n = len(envs)
    success, ret = np.zeros(n, dtype=bool), np.zeros(n)
    paths = [[o["achieved_goal"]] for o in obs]
    goals = [o["desired_goal"] for o in obs]
    active = list(range(n))
    while active:
        o = np.stack([obs[i]["observation"] for i in active])
        g = np.stack([obs[i]["desired_goal"] for i in active])
        a, _ = policy(actor, o, g)  # (n_active, act_dim)
        still = []
        for row, i in enumerate(active):
            obs[i], r, terminated, truncated, info = envs[i].step(a[row])
            ret[i] += r
            success[i] |= bool(info.get("is_success", terminated))
            if record:
                paths[i].append(obs[i]["achieved_goal"])
            if not (terminated or truncated):
                still.append(i)
        active = still
    out = {"success": success, "return": ret}
    if record:
        out["paths"] = [np.array(p) for p in paths]
        out["goals"] = np.array(goals)
    return out


def one_point_task(envs):
    """Whether ``envs`` are PointGoalEnvs of one task (the same dim, dt, tolerance, step limit and rewards)."""
    task = lambda e: (type(e), e.dim, e.dt, e.tolerance, e.max_steps, e.goal_reward, e.step_reward)  # noqa: E731
    return all(type(e) is PointGoalEnv for e in envs) and len({task(e) for e in envs}) == 1


def evaluate_point(actor, env, obs, record):
    """evaluate() for PointGoalEnvs of one task, just reset to ``obs``: every episode moved in one batch per step
    with env.move, compute_terminated and compute_reward, the numbers of stepping each env (tested) at a
    fraction of the cost (evaluation was about 45% of a default 2D run).  The envs themselves are not stepped."""
    pos = np.stack([o["observation"] for o in obs])  # (n, dim): the position is the observation here
    goal = np.stack([o["desired_goal"] for o in obs])
    n = len(obs)
    success, ret = np.zeros(n, dtype=bool), np.zeros(n)
    paths = [[o["achieved_goal"]] for o in obs]
    active, t = np.arange(n), 0
    while active.size:
        here, there = pos[active], goal[active]
        a, _ = policy(actor, here, there)  # (n_active, act_dim)
        here = pos[active] = env.move(here, a)
        reached = env.compute_terminated(here, there, {})
        ret[active] += np.where(reached, env.goal_reward, env.step_reward)  # env.compute_reward, from `reached`
        success[active] |= reached
        t += 1
        if record:
            for i in active:
                paths[i].append(pos[i].copy())
        active = active[~reached & (t < env.max_steps)]  # terminated, or truncated by the step limit
    out = {"success": success, "return": ret}
    if record:
        out["paths"] = [np.array(p) for p in paths]
        out["goals"] = goal
    return out


def q_landscape(critic, env, n=41):
    """Fig. 5 / Fig. 6 grids with the goal fixed at 0.

    1-D state: Q(s, a, g=0) over s (columns) x a (rows).
    2-D state: Q(s=[x, y], a=0, g=0) over x (columns) x y (rows).
    Returns (grid (rows, cols), column axis, row axis), or None for other shapes.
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
    g = np.zeros((n * n, env.observation_space["desired_goal"].shape[0]))
    q, _ = q_value(critic, o, a, g)
    return q.reshape(n, n), xs, ys

