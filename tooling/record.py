"""The ground truth of the paper's tasks as a recording hook: the critic against the closed-form Q*.

    GroundTruthRecorder    maxher.Recorder that, at each Q snapshot, also measures the critic against Q*
                           (tooling/optimal.py) and the policy's steps beyond the fewest (Config.ground_truth;
                           checked_train picks it, studies/groundtruth.py uses it)

Everything else train() records -- metrics, the paper's evaluation, Q snapshots -- is maxher.Recorder's.
"""

import numpy as np

from envs import PointGoalEnv
from maxher import Recorder, policy, q_value
from tooling import optimal


class GroundTruthRecorder(Recorder):
    """maxher.Recorder plus, at every snapshot, the critic against Q* (NaN on an env other than the paper's)."""

    measures_q_star = True  # evaluation episodes record their paths at snapshots, for against_q_star

    def __init__(self, cfg, env, eval_envs, eval_rng):
        super().__init__(cfg, env, eval_envs, eval_rng)
        self.grid = None  # the fixed (s, a, g) points of against_q_star, made on first use

    def against_q_star(self, agent, ev):
        """(RMS of Q - Q* over a fixed (s, a, g) grid, RMS over the (s, mu(s), g) the evaluation
        episodes visited, mean steps beyond the fewest possible in the successful ones), NaN where
        not defined (ground_truth off, an env other than the paper's, no evaluation, no success)."""
        if not isinstance(self.env, PointGoalEnv):
            return np.nan, np.nan, np.nan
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
