"""The repository's recording hook: maxher.Recorder on any goal env, and the ground truth of the paper's tasks.

    RunRecorder    maxher.Recorder that evaluates in any goal env (gymgoal.rollouts) and, with RunConfig.ground_truth,
                   at each Q snapshot also measures the critic against Q* (tooling/optimal.py) and the policy's steps
                   beyond the fewest (checked_train passes it; studies/groundtruth.py reads what it measures)

Everything else train() records -- metrics, the paper's evaluation, Q snapshots -- is maxher.Recorder's.
"""

import numpy as np

from envs import PointGoalEnv
from maxher import Recorder, policy, q_value
from tooling import gymgoal, optimal

TRUTH = ("critic_rms_grid", "critic_rms_visited", "optimality_gap")  # what against_q_star measures, at each snapshot


class RunRecorder(Recorder):
    """maxher.Recorder on any goal env, plus, at every snapshot, the critic against Q* (NaN unless
    RunConfig.ground_truth, and on an env other than the paper's)."""

    def __init__(self, cfg, env, eval_envs, eval_rng):
        super().__init__(cfg, env, eval_envs, eval_rng)
        self.record_paths = bool(getattr(cfg, "ground_truth", False))  # at snapshots, for against_q_star
        self.snapshots["truth"] = []  # at each snapshot (RMS on the grid, RMS on the states visited, steps beyond the
        # fewest): beside the Q snapshots, which a checkpoint saves (tooling/checkpoint.py)
        self.grid = None  # the fixed (s, a, g) points of against_q_star, made on first use

    def evaluate(self, agent, seeds, record):
        """The evaluation in any goal env: gymgoal.rollouts (the paper's tasks: envs.rollouts, the same numbers)."""
        return gymgoal.rollouts(lambda o, g: policy(agent.actor, o, g)[0], self.eval_envs, seeds, record, self.poll)

    def snapshot(self, episode, agent, ev):
        """maxher.Recorder's snapshot, and the critic against Q* beside it."""
        kept = super().snapshot(episode, agent, ev)
        if kept:
            self.snapshots["truth"].append(self.against_q_star(agent, ev) if self.record_paths else (np.nan,) * 3)
        return kept

    def history(self, agent):
        """maxher.Recorder's history, with the ground truth's measures in its q_snapshots."""
        out = super().history(agent)
        truth = np.array(self.snapshots["truth"], dtype=np.float64).reshape(-1, 3)
        out["q_snapshots"].update({key: truth[:, i] for i, key in enumerate(TRUTH)})
        return out

    def against_q_star(self, agent, ev):
        """(RMS of Q - Q* over a fixed (s, a, g) grid, RMS over the (s, mu(s), g) the evaluation
        episodes visited, mean steps beyond the fewest possible in the successful ones), NaN where
        not defined (an env other than the paper's, no evaluation, no success)."""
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
