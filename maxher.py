"""DDPG + Hindsight Experience Replay with the paper's Max HER goal selection.

Algorithm 1 of "Efficient Goal Selection Method for Hindsight Experience
Replay", in reading order:

    Config ............ every hyperparameter, documented         (Sec. IV, README)
    Agent ............. actor mu(s, g), critic Q(s, a, g), targets (Sec. II-B, II-C)
    ReplayBuffer ...... preallocated ring of (s, a, r, s', g, done)
    compute_loss_q .... Bellman target and critic loss            Eq. (4), (5)
    compute_loss_pi ... deterministic policy gradient             Eq. (6)
    optimise .......... one optimisation step + soft update       Eq. (7)
    STRATEGIES ........ none, final, future, episode, random, max;
                        beyond the paper: max-soft, max-future, future+max
    max_her_scores .... Max HER's delta(g^) for every candidate   Eq. (8)-(10)
    train ............. the episode loop of Algorithm 1, line by line

Everything else -- Config's validation, pre-flight checks, recording metrics,
evaluation, run folders, plots and the command line (python maxher.py --dim 1
--strategy max) -- is in tooling/.

Where the paper is wrong or silent, a comment says so and points to the
README's "Errata" and "Choices the paper leaves open".
"""

import tooling

if __name__ == "__main__":
    tooling.quiet_interrupts("maxher.py")  # Ctrl-C while the imports run: one line, no traceback
    tooling.one_blas_thread()  # before NumPy is imported

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from envs import PointGoalEnv
from nets import MLP, Adam, InputNorm, RunningNorm, soft_update


# ----------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------
def _field(default, help):
    return field(default=default, metadata={"help": help})


EPS_SCHEDULES = ("step", "episode")
# The algorithm as printed, wherever the printed version runs (README, errata 1, 3, 4, 5); --preset paper.
PAPER = dict(eps_schedule="episode", max_her_critic="online", clip_target=False, terminal_in_target=False,
             printed_target_update=True)


@dataclass(frozen=True)
class Config:
    """Every hyperparameter of a run.  ``None`` means "the default for this task" (TASK_DEFAULTS)."""

    dim: int = _field(1, "task: 1 = the line [-5, 5], 2 = the 3x3 square (Sec. V)")
    env: str = _field("point", "'point': the paper's task of --dim; or a Gymnasium goal env such as "
                      "PointMaze_UMaze-v3 (needs requirements-extra.txt; studies/README.md, 'On a real benchmark')")
    strategy: str = _field("max", "goal-selection strategy, a key of STRATEGIES")
    episodes: int = _field(None, "training episodes")
    seed: int = _field(0, "seed of every random number generator in the run")
    hidden: int = _field(None, "hidden units per layer of actor and critic (Sec. IV-A for the paper's tasks)")
    depth: int = _field(None, "hidden layers of actor and critic (Sec. IV-A: one)")
    dt: float = _field(0.1, "time step of s' = s + a dt (paper silent)")
    max_steps: int = _field(None, "steps before an episode is truncated (paper silent; a Gymnasium env: its own limit)")
    continuing: bool = _field(True, "maze envs: Gymnasium-Robotics' continuing_task, no termination on success")
    tolerance: float = _field(0.05, "goal reached within this distance (Sec. V)")
    gamma: float = _field(0.98, "discount factor (paper silent)")
    tau: float = _field(0.05, "soft-update rate of Eq. (7), tau << 1 (paper silent)")
    lr_actor: float = _field(1e-3, "Adam learning rate of the actor (paper silent)")
    lr_critic: float = _field(None, "Adam learning rate of the critic; large for the paper's tasks because Q spans "
                              "[-50, 100] (paper silent)")
    batch_size: int = _field(None, "minibatch size N of Alg. 1 (paper silent)")
    buffer_size: int = _field(200_000, "replay buffer capacity, a ring: once full, the oldest transition is overwritten "
                              "(the paper's tasks never fill it; a maze run with future writes 450k) (paper silent)")
    k: int = _field(4, "relabelled goals per transition of the strategies that use k (max-future: candidates "
                    "per transition) (HER paper's 4)")
    alpha: float = _field(1.0, "max-soft: P(goal) proportional to delta(goal)^alpha (0: episode; large: max)")
    eps_start: float = _field(None, "initial exploration factor epsilon (Sec. IV-B)")
    eps_decay: float = _field(0.999, "epsilon <- max(eps_min, eps_decay * epsilon) (Sec. IV-B)")
    eps_min: float = _field(None, "floor of epsilon (Sec. IV-B for the paper's tasks)")
    eps_schedule: str = _field("step", "decay epsilon every 'step' or every 'episode' (see README errata)")
    clip_target: bool = _field(True, "clip the Bellman target to the attainable range of Q, [r_min / (1 - gamma), "
                               "r_max] for the paper's tasks (target_bounds)")
    action_l2: float = _field(None, "actor penalty action_l2 * mean(a^2), as OpenAI baselines' HER (not in the paper)")
    action_noise: float = _field(None, "std of Gaussian noise added to the actor's action, as a share of the action "
                                 "range's half-width, before the clip (OpenAI baselines' HER: noise_eps 0.2; not in "
                                 "the paper)")
    normalise: bool = _field(None, "feed actor and critic the observation and goal as running z-scores clipped to "
                             "+-norm_clip, as OpenAI baselines' HER (not in the paper)")
    norm_clip: float = _field(5.0, "clip of the normalised observation and goal (OpenAI baselines' HER: 5)")
    updates: int = _field(None, "optimisation steps after each episode instead of one per environment step (0: Alg. 1; "
                          "OpenAI baselines' HER: 40 per cycle of 2 episodes, so 20 per episode)")
    target_update: str = _field(None, "Eq. (7) after every optimisation 'step' (Alg. 1), or once per 'episode', "
                                "after its updates (OpenAI baselines' HER: once per cycle of 2 episodes)")
    replay_k: int = _field(None, "future only: store no relabelled copies, but give each sampled transition, with "
                           "probability 1 - 1/(1 + replay_k), a goal achieved later in its episode, drawn at minibatch "
                           "time (OpenAI baselines' HER: 4); needs updates > 0; 0: future as the paper (k stored goals)")
    terminal_in_target: bool = _field(True, "no bootstrap past a reached goal, y = r + gamma (1 - done) Q' (False: "
                                      "Alg. 1 as printed, erratum 5)")
    max_her_critic: str = _field("target", "critic inside Max HER's target: 'target' (theta^Q') or 'online' "
                                 "(theta^Q, as printed, erratum 3)")
    printed_target_update: bool = _field(False, "theta^Q' <- tau theta^Q + (1 - tau) theta^Q as printed (erratum 1): "
                                         "the target critic is the online one")
    n_eval: int = _field(10, "noise-free evaluation episodes after every eval_every-th training episode (Sec. VI-A)")
    eval_every: int = _field(None, "training episodes between evaluations, which the episodes between repeat "
                             "(Sec. VI-A: every episode)")
    snapshot_every: int = _field(10, "episodes between Q-landscape snapshots (Fig. 5, 6), also after the first and last; 0: none")
    ground_truth: bool = _field(False, "at each snapshot, also measure the critic against the optimal Q* and the "
                                "policy's steps beyond the fewest (the paper's tasks; studies/groundtruth.py)")

    def __post_init__(self):
        from tooling.checks import check_config  # plain ifs on every field; ValueError naming the field

        check_config(self)

    @property
    def task(self):
        """The key of TASK_DEFAULTS for this config: 1, 2 (the paper's tasks), "fetch" or "gym"."""
        return self.dim if self.env == "point" else "fetch" if self.env.startswith("Fetch") else "gym"

    def defaults(self):
        """What ``None`` means for each field of TASK_FIELDS in this config (replay_k is future's alone)."""
        return {**TASK_DEFAULTS[self.task], **({} if self.strategy == "future" else {"replay_k": 0})}

    def resolved(self):
        """The same config with every ``None`` replaced by its task's default (TASK_DEFAULTS)."""
        defaults = self.defaults()
        return dataclasses.replace(self, **{k: defaults[k] for k in TASK_FIELDS if getattr(self, k) is None})


# The defaults that differ between tasks, each None in Config (README, "Choices the paper leaves open";
# studies/README.md, "On a real benchmark" and "Fetch").  "gym" is for Gymnasium envs such as PointMaze, where
# max_steps None keeps the env's own time limit (300 for PointMaze_UMaze-v3); "fetch" is for Gymnasium-Robotics' Fetch
# envs (50 steps), which take OpenAI baselines' HER recipe (docs/reference.md): the rest leave it off.
PLAIN = dict(eps_start=1.0, action_l2=0.0, action_noise=0.0, normalise=False, updates=0, target_update="step",
             replay_k=0)
TASK_DEFAULTS = {
    1: dict(episodes=100, hidden=4, depth=1, max_steps=100, lr_critic=3e-2, batch_size=64, eps_min=0.05, eval_every=1,
            **PLAIN),
    2: dict(episodes=300, hidden=20, depth=1, max_steps=100, lr_critic=3e-2, batch_size=64, eps_min=0.05, eval_every=1,
            **PLAIN),
    "gym": dict(episodes=300, hidden=64, depth=2, max_steps=None, lr_critic=1e-3, batch_size=128, eps_min=0.2,
                eval_every=5, **PLAIN),
    "fetch": dict(episodes=200, hidden=256, depth=3, max_steps=None, lr_critic=1e-3, batch_size=256, eps_min=0.3,
                  eval_every=5, eps_start=0.3, action_l2=1.0, action_noise=0.2, normalise=True, updates=20,
                  target_update="episode", replay_k=4),
}
TASK_FIELDS = tuple(TASK_DEFAULTS[1])
OFF_AT_ZERO = ("updates", "replay_k")  # the counts among them for which 0 means "not used"


# ----------------------------------------------------------------------------
# Networks: actor mu(s, g | theta^mu) and critic Q(s, a, g | theta^Q)
# UVFA (Sec. II-C): one actor and one critic serve every goal, because the goal is part of their input.
# ----------------------------------------------------------------------------
class Agent:
    """Actor, critic, their target copies (Alg. 1, lines 1-2) and their optimisers."""

    def __init__(self, obs_dim, act_dim, goal_dim, cfg, rng):
        hidden = [cfg.hidden] * cfg.depth
        self.obs_dim, self.act_dim, self.goal_dim = obs_dim, act_dim, goal_dim
        self.actor = MLP([obs_dim + goal_dim, *hidden, act_dim], out_activation="tanh", rng=rng)
        self.critic = MLP([obs_dim + act_dim + goal_dim, *hidden, 1], rng=rng)
        self.obs_norm = self.goal_norm = None
        if cfg.normalise:  # not the paper: s and g enter both networks as running z-scores (OpenAI baselines' HER)
            self.obs_norm, self.goal_norm = RunningNorm(obs_dim, cfg.norm_clip), RunningNorm(goal_dim, cfg.norm_clip)
            self.actor.inputs = InputNorm((self.obs_norm, obs_dim), (self.goal_norm, goal_dim))
            self.critic.inputs = InputNorm((self.obs_norm, obs_dim), (None, act_dim), (self.goal_norm, goal_dim))
        self.actor_targ = self.actor.copy()  # theta^mu' <- theta^mu
        self.critic_targ = self.critic.copy()  # theta^Q' <- theta^Q
        self.actor_opt = Adam(self.actor.params, lr=cfg.lr_actor)
        self.critic_opt = Adam(self.critic.params, lr=cfg.lr_critic)
        self.actor_grads = self.actor.params.zeros_like()  # what optimise() writes each step's gradients into
        self.critic_grads = self.critic.params.zeros_like()

    def act(self, o, g):
        """mu(s, g) for one state: (obs_dim,), (goal_dim,) -> (act_dim,)."""
        a, _ = self.actor.forward(np.concatenate([o, g])[None])
        return a[0]

    def observe(self, o, g):
        """Add states (B, obs_dim) and goals (B, goal_dim) to the running statistics (Config.normalise)."""
        self.obs_norm.update(o)
        self.goal_norm.update(g)


def q_value(critic, o, a, g):
    """Q(s, a, g) for a batch: (B, .) each -> (B,), cache."""
    q, cache = critic.forward(np.concatenate([o, a, g], axis=1))  # input (B, obs+act+goal)
    return q[:, 0], cache


def policy(actor, o, g):
    """mu(s, g) for a batch: (B, obs_dim), (B, goal_dim) -> (B, act_dim), cache."""
    return actor.forward(np.concatenate([o, g], axis=1))  # Eq. (2)'s arg max_a Q(s, a, g), learnt as mu(s, g)


# ----------------------------------------------------------------------------
# Replay buffer R
# ----------------------------------------------------------------------------
class Batch(NamedTuple):
    """M transitions (s_t, a_t, r_t, s_{t+1}, g, done), each field with a leading axis of M."""

    o: np.ndarray  # s_t        (M, obs_dim)
    a: np.ndarray  # a_t        (M, act_dim)
    r: np.ndarray  # r_t        (M,)
    o2: np.ndarray  # s_{t+1}   (M, obs_dim)
    g: np.ndarray  # the goal   (M, goal_dim)
    done: np.ndarray  # 1.0 where s_{t+1} reached g: terminal, so the target does not bootstrap  (M,)

    @classmethod
    def one(cls, o, a, r, o2, g, terminated):
        """A batch holding the single transition (s_t, a_t, r_t, s_{t+1}, g)."""
        return cls(o[None], a[None], np.array([r]), o2[None], g[None], np.array([float(terminated)]))


def ring_slots(ptr, m, size):
    """The m slots of a ring of ``size`` that follow ``ptr`` (wrapping round)."""
    return (ptr + np.arange(m)) % size


class ReplayBuffer:
    """Preallocated ring of transitions (s, a, r, s', g, done); the oldest is overwritten.

    With ``future_goals`` it also keeps, for Config.replay_k, each transition's achieved goal
    ag_{t+1} and how many transitions of its episode follow it (end_episode, sample).
    """

    def __init__(self, obs_dim, act_dim, goal_dim, size, future_goals=False):
        self.size, self.ptr, self.n = size, 0, 0
        self.o = np.zeros((size, obs_dim))
        self.a = np.zeros((size, act_dim))
        self.r = np.zeros(size)
        self.o2 = np.zeros((size, obs_dim))
        self.g = np.zeros((size, goal_dim))
        self.done = np.zeros(size)
        if future_goals:
            self.ag2 = np.zeros((size, goal_dim))  # ag_{t+1}: what transition t achieved
            self.left = np.zeros(size, dtype=np.int64)  # T - 1 - t: the transitions after t in its episode

    def add(self, batch):
        """Store the M transitions of a Batch."""
        m = len(batch.r)
        i = slice(self.ptr, self.ptr + m) if self.ptr + m <= self.size else ring_slots(self.ptr, m, self.size)
        self.o[i], self.a[i], self.r[i], self.o2[i], self.g[i], self.done[i] = batch
        self.ptr = (self.ptr + m) % self.size
        self.n = min(self.n + m, self.size)

    def end_episode(self, ep):
        """Mark the last ep.T transitions stored as episode ``ep``, in order (future_goals only)."""
        i = ring_slots(self.ptr - ep.T, ep.T, self.size)
        self.ag2[i], self.left[i] = ep.ag[1:], np.arange(ep.T)[::-1]

    def sample(self, batch_size, rng, her=None):
        """A uniform minibatch of N transitions (with replacement), as a Batch.

        ``her = (p, env)``: each goes to minibatch-time relabelling (future_relabel) with probability p.
        """
        i = rng.integers(0, self.n, size=batch_size)  # sample a random minibatch of N transitions from R
        # x.take(i, axis=0) is x[i], the rows i
        batch = Batch(*(x.take(i, axis=0) for x in (self.o, self.a, self.r, self.o2, self.g, self.done)))
        return batch if her is None else future_relabel(self, i, batch, rng, *her)


class GoalArchive:
    """Ring of the goals achieved in training so far (what the "random" strategy draws from)."""

    def __init__(self, goal_dim, size):
        self.size, self.ptr, self.n = size, 0, 0
        self.goals = np.zeros((size, goal_dim))

    def add(self, goals):
        self.goals[ring_slots(self.ptr, len(goals), self.size)] = goals
        self.ptr = (self.ptr + len(goals)) % self.size
        self.n = min(self.n + len(goals), self.size)

    def seen(self):
        return self.goals[:self.n]


# ----------------------------------------------------------------------------
# DDPG losses and the optimisation step, Eq. (4)-(7)
# ----------------------------------------------------------------------------
def target_bounds(cfg, reward_range, continuing=False):
    """The attainable range of Q, used to clip the Bellman target (README, choices).

    With rewards in [r_min, r_max] and r_max paid only on the terminal step (as in
    the paper's tasks: +100 ends the episode), any return lies in
    [r_min / (1 - gamma), r_max].  A continuing task (PointMaze) can pay r_max on
    every step, so its returns reach r_max / (1 - gamma).
    """
    if not cfg.clip_target or reward_range is None:
        return -np.inf, np.inf
    r_min, r_max = reward_range
    top = max(r_max, r_max / (1 - cfg.gamma)) if continuing else r_max
    return min(r_min / (1 - cfg.gamma), r_min), top


def bellman_target(agent, r, o2, g, done, gamma, bounds, critic="target"):
    """y for a batch of transitions, computed with the target networks (Alg. 1).

    A transition that reached its goal (done = 1) is terminal and does not
    bootstrap (README, erratum 5).  A time-limit cut-off is not terminal: its
    done flag is 0.  ``critic="online"`` puts the online critic theta^Q in place
    of Q' (the paper's printed Max HER target, erratum 3).
    """
    a2, _ = policy(agent.actor_targ, o2, g)  # mu'(s', g)      (B, act_dim)
    q_next = agent.critic_targ if critic == "target" else agent.critic
    q2, _ = q_value(q_next, o2, a2, g)  # Q'(s', mu'(s', g), g)  (B,)
    y = r + gamma * (1.0 - done) * q2  # Eq. (5): y = r + gamma Q'(s', mu'(s', g), g)
    return np.clip(y, *bounds)  # clipped to the attainable range of Q (README, choices)


def compute_loss_q(agent, batch, gamma, bounds, out=None):
    """Eq. (4): L = 1/N sum (y - Q(s, a, g))^2.  Returns L and dL/dtheta^Q (written into ``out`` if given)."""
    y = bellman_target(agent, batch.r, batch.o2, batch.g, batch.done, gamma, bounds)  # no gradient flows into y
    q, cache = q_value(agent.critic, batch.o, batch.a, batch.g)
    err = q - y  # (N,)
    grads, _ = agent.critic.backward((2.0 / len(err)) * err[:, None], cache, out=out)  # d/dQ of mean(err^2)
    return float(err @ err) / len(err), grads  # Eq. (4): L = 1/N sum (y - Q(s, a, g))^2


def compute_loss_pi(agent, o, g, action_l2=0.0, out=None):
    """Eq. (6): ascend J = 1/N sum Q(s, mu(s, g), g).  Returns -J and d(-J)/dtheta^mu (into ``out`` if given).

    The chain rule: dJ/dtheta^mu = dQ/da (from the critic's *input* gradient)
    times da/dtheta^mu (the actor's backward pass).  The critic is only read.
    ``action_l2`` > 0 adds OpenAI baselines' penalty action_l2 * mean(a^2) to -J (not in
    the paper; studies/README.md, "Beyond the paper"): it keeps the tanh output away from +-1.
    """
    a, actor_cache = policy(agent.actor, o, g)  # a = mu(s, g)     (N, act_dim)
    q, critic_cache = q_value(agent.critic, o, a, g)
    dq = np.full((len(q), 1), -1.0 / len(q))  # d(-J)/dQ
    _, dx = agent.critic.backward(dq, critic_cache, param_grads=False)  # dx = d(-J)/d[s, a, g]: grad_a Q
    da = dx[:, agent.obs_dim:agent.obs_dim + agent.act_dim]  # keep the action columns
    loss = -float(q.sum()) / len(q)
    if action_l2:
        da = da + action_l2 * 2.0 * a / a.size  # d/da of action_l2 * mean(a^2)
        loss += action_l2 * float(np.mean(a ** 2))
    grads, _ = agent.actor.backward(da, actor_cache, out=out)  # Eq. (6): grad_a Q times grad_theta mu
    return loss, grads


class Diverged(RuntimeError):
    """A loss became non-finite: training cannot go on."""


def optimise(agent, batch, cfg, bounds):
    """Alg. 1, "Perform one step of optimization" on a sampled minibatch: critic, actor, targets.

    Returns (critic loss, actor loss); raises Diverged if either is not finite.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # a non-finite loss is reported below
        # The gradients go into the agent's two reused buffers (out=): the same numbers as fresh
        # arrays, about 10% of a training step faster (studies/benchmark.py, "gradient buffers").
        if not cfg.terminal_in_target:  # Alg. 1 as printed: every target bootstraps (README, erratum 5)
            batch = batch._replace(done=np.zeros_like(batch.done))
        loss_q, grads_q = compute_loss_q(agent, batch, cfg.gamma, bounds, out=agent.critic_grads)  # y_t; Eq. (4)
        agent.critic_opt.step(grads_q)  # update the critic by minimising L (Eq. 3's step, by gradient descent)
        loss_pi, grads_pi = compute_loss_pi(agent, batch.o, batch.g, cfg.action_l2, out=agent.actor_grads)  # Eq. (6)
        agent.actor_opt.step(grads_pi)  # one step of gradient ascent on J
        if cfg.target_update == "step":  # (not, with target_update "episode": train() does it once per episode)
            update_targets(agent, cfg)
    if not (math.isfinite(loss_q) and math.isfinite(loss_pi)):
        raise Diverged(f"critic {loss_q}, actor {loss_pi}")
    return loss_q, loss_pi


def update_targets(agent, cfg):
    """Alg. 1, "update the target networks", Eq. (7)."""
    # Alg. 1 prints theta^Q' <- tau theta^Q + (1 - tau) theta^Q, a typo for (1 - tau) theta^Q' (README, erratum 1);
    # printed_target_update runs the line as printed: theta^Q' <- theta^Q, a soft update with tau = 1.
    soft_update(agent.critic_targ, agent.critic, 1.0 if cfg.printed_target_update else cfg.tau)  # Eq. (7): Q'
    soft_update(agent.actor_targ, agent.actor, cfg.tau)  # Eq. (7): mu'; update the target networks


# ----------------------------------------------------------------------------
# Episodes and hindsight relabelling
# ----------------------------------------------------------------------------
@dataclass
class Episode:
    """One episode E of T transitions: states obs[0..T], achieved goals ag[0..T]."""

    obs: np.ndarray  # (T+1, obs_dim)
    ag: np.ndarray  # (T+1, goal_dim): ag[t+1] is what transition t achieved
    actions: np.ndarray  # (T, act_dim)
    goal: np.ndarray  # (goal_dim,): the episode's desired goal

    @property
    def T(self):
        return len(self.actions)


def hindsight_outcome(ag2, goals, env):
    """r^_t and done^_t of transitions that achieved ``ag2``, for new ``goals``: (M, goal_dim) each -> (M,), (M,)."""
    r_hat = env.compute_reward(ag2, goals, {})  # r^_t for the new goal
    done_hat = env.compute_terminated(ag2, goals, {}).astype(np.float64)  # reached the new goal: terminal
    return r_hat, done_hat


def relabelled_transitions(ep, t, goals, env):
    """Transitions t of ``ep`` with new goals, as a Batch: reward *and* done recomputed for them."""
    r_hat, done_hat = hindsight_outcome(ep.ag[t + 1], goals, env)
    return Batch(ep.obs[t], ep.actions[t], r_hat, ep.obs[t + 1], goals, done_hat)


def future_relabel(buffer, i, batch, rng, p, env):
    """``future`` at minibatch time (OpenAI baselines' replay_k): stored transitions i, as ``batch``, each given with
    probability p a goal ag[j], j uniform in {t+1, ..., T} of its own episode, with r^ and done^ recomputed.

    The transitions after slot i in the ring are the rest of its episode (stored in order, overwritten oldest first).
    """
    her = rng.random(len(i)) < p  # which transitions are replayed with a new goal
    j = (i + rng.integers(0, buffer.left[i] + 1)) % buffer.size  # transition t' in {t..T-1}: its ag_{t'+1}
    g = np.where(her[:, None], buffer.ag2[j], batch.g)
    r_hat, done_hat = hindsight_outcome(buffer.ag2[i], g, env)
    return batch._replace(g=g, r=np.where(her, r_hat, batch.r), done=np.where(her, done_hat, batch.done))


@dataclass(kw_only=True)
class RelabelContext:
    """What a strategy may use besides the episode."""

    rng: np.random.Generator
    k: int  # goals per transition, or candidates per transition (max-future): Config.k
    agent: Agent = None  # Max HER scores goals with the critic
    env: object = None  # for compute_reward / compute_terminated
    gamma: float = None  # the discount in Max HER's target (Config.gamma)
    bounds: tuple = (-np.inf, np.inf)  # the clip of the Bellman target (target_bounds)
    seen: np.ndarray = None  # (M, goal_dim) goals achieved so far in training (random)
    alpha: float = None  # max-soft's exponent (Config.alpha)
    terminal: bool = True  # Config.terminal_in_target: False scores with Alg. 1's printed target (erratum 5)
    critic: str = "target"  # the critic inside the scores' target: "target" (theta^Q') or "online" (erratum 3)


# -- Goal strategies: one registry, one signature  relabel(ep, ctx) -> (t, goals) --
def relabel_none(ep, ctx):
    """No HER: nothing is replayed with a new goal."""
    return np.zeros(0, dtype=int), np.zeros((0, len(ep.goal)))


def relabel_final(ep, ctx):
    """Final: every transition replayed with the episode's last achieved state."""
    t = np.arange(ep.T)
    return t, np.repeat(ep.ag[-1:], ep.T, axis=0)


def relabel_future(ep, ctx):
    """Future: k goals per transition t, each ag[j] with j uniform in {t+1, ..., T}."""
    t = np.repeat(np.arange(ep.T), ctx.k)
    j = ctx.rng.integers(t + 1, ep.T + 1)  # never looks backwards
    return t, ep.ag[j]


def relabel_episode(ep, ctx):
    """Episode: k goals per transition, each any achieved state ag[1..T] of the episode."""
    t = np.repeat(np.arange(ep.T), ctx.k)
    j = ctx.rng.integers(1, ep.T + 1, size=len(t))
    return t, ep.ag[j]


def relabel_random(ep, ctx):
    """Random: k goals per transition from every state achieved in training so far."""
    t = np.repeat(np.arange(ep.T), ctx.k)
    j = ctx.rng.integers(0, len(ctx.seen), size=len(t))
    return t, ctx.seen[j]


def squared_bellman_errors(ep, t, goals, agent, env, gamma, bounds, terminal=True, critic="target"):
    """delta_t^2 of Eq. (8) for transitions ``t`` of ``ep``, each with its own goal: (M,).

    r^ and done^ are recomputed for each goal, and y uses the target networks (Eq. 5).
    ``terminal=False`` and ``critic="online"`` give the paper's printed target (errata 5 and 3).
    """
    batch = relabelled_transitions(ep, t, goals, env)
    done = batch.done if terminal else np.zeros_like(batch.done)
    y = bellman_target(agent, batch.r, batch.o2, batch.g, done, gamma, bounds, critic)
    q, _ = q_value(agent.critic, batch.o, batch.a, batch.g)
    return (q - y) ** 2  # Eq. (8): delta = Q(s_t, a_t, g) - y_t, squared


MAX_HER_WHOLE = 2 ** 14  # (candidate, transition) pairs scored in one batch: the paper's T <= 128 episodes
MAX_HER_ROWS = 6144  # longer episodes in batches of at most this many pairs: PointMaze's T = 300 (studies/benchmark.py)


def max_her_rows(T):
    """Pairs per batch for an episode of T steps: all T x T if they fit MAX_HER_WHOLE, else MAX_HER_ROWS."""
    return T * T if T * T <= MAX_HER_WHOLE else MAX_HER_ROWS


def max_her_scores(ep, agent, env, gamma, bounds, terminal=True, critic="target", rows=None):
    """Max HER (Alg. 1, bottom; Eq. 9-10).  Returns (g_new, delta for every candidate).

    Candidates g^_i = ag[i], i = 1..T: every state the episode reached.  For each,
    every transition t gets r^_t and done^_t recomputed, and

        delta(g^) = sum_t ( Q(s_t, a_t, g^) - (r^_t + gamma Q'(s_{t+1}, mu'(s_{t+1}, g^), g^)) )^2

    with the *target* networks inside the target, as in the training target of
    Alg. 1 (the paper writes theta^Q in Q' here; README, erratum 3).  The T x T
    (candidate, transition) pairs go through the networks in batches of about
    ``rows`` pairs (default max_her_rows(T)): one batch for the paper's T = 100;
    PointMaze's T = 300 (90,000 pairs) in fifteen of 6,000, which bounds the memory,
    keeps the temporaries in cache and gives the same deltas to rounding.
    """
    T = ep.T
    cand = ep.ag[1:]  # (T, goal_dim) candidate goals: for g^ in E, every state the episode reached
    delta = np.empty(T)
    per = max(1, (rows or max_her_rows(T)) // T)  # candidates per batch
    for c in range(0, T, per):
        block = cand[c:c + per]  # (n, goal_dim)
        t = np.tile(np.arange(T), len(block))  # row i*T + t pairs candidate c+i with transition t   (n*T,)
        g = np.repeat(block, T, axis=0)  # (n*T, goal_dim)
        errors = squared_bellman_errors(ep, t, g, agent, env, gamma, bounds, terminal, critic)  # (n*T,)
        delta[c:c + len(block)] = errors.reshape(len(block), T).sum(axis=1)  # Eq. (9)-(10)
    return cand[np.argmax(delta)], delta  # g_new: the candidate of largest delta (ties: the earliest)


def relabel_max(ep, ctx):
    """Max HER: the whole episode replayed with the candidate of largest delta."""
    g_new, _ = max_her_scores(ep, ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic)
    return np.arange(ep.T), np.repeat(g_new[None], ep.T, axis=0)


# -- Beyond the paper: variants of Bellman-error goal selection (studies/README.md, "Beyond the paper") --
def relabel_max_soft(ep, ctx):
    """Max-soft: k goals per transition, each ag[j] drawn with probability proportional to delta(ag[j])^alpha.

    Prioritized Experience Replay's idea (sample by TD error to a power alpha)
    applied to goals instead of transitions: alpha = 0 is `episode`, and as
    alpha -> infinity every draw lands on Max HER's goal.  No importance weights:
    the critic is conditioned on the goal, so which goals it is trained on
    changes where it is accurate but not the Bellman target of any (s, a, g) -- because the
    tasks here are deterministic (studies/README.md, "Beyond the paper").
    """
    _, delta = max_her_scores(ep, ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic)
    top = delta.max()
    p = (delta / top) ** ctx.alpha if top > 0 else np.ones(ep.T)  # scaled by the max: no overflow
    t = np.repeat(np.arange(ep.T), ctx.k)
    j = ctx.rng.choice(ep.T, size=len(t), p=p / p.sum()) + 1
    return t, ep.ag[j]


def relabel_max_future(ep, ctx):
    """Max-future: per transition, k future candidates as `future` draws them, keeping the one
    with the largest squared Bellman error *for that transition*.

    Scores (transition, goal) pairs rather than whole episodes, close to Hindsight
    Goal Ranking (Luu & Yoo, 2019), which ranks relabelled goals by TD error.
    Unweighted, for the reason given in relabel_max_soft.
    """
    t = np.repeat(np.arange(ep.T), ctx.k)
    j = ctx.rng.integers(t + 1, ep.T + 1)  # as in relabel_future: never looks backwards
    err = squared_bellman_errors(ep, t, ep.ag[j], ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic)
    best = j.reshape(ep.T, ctx.k)[np.arange(ep.T), err.reshape(ep.T, ctx.k).argmax(axis=1)]
    return np.arange(ep.T), ep.ag[best]


def relabel_future_max(ep, ctx):
    """Future + max: future's k goals per transition, plus the episode once more with Max HER's goal.

    Keeps future's coverage of reachable goals and adds the goal the critic is
    most wrong about, a mixture in the spirit of curriculum-guided HER (Fang et
    al., 2019), which trades goal proximity against diversity.
    """
    t1, g1 = relabel_future(ep, ctx)
    t2, g2 = relabel_max(ep, ctx)
    return np.concatenate([t1, t2]), np.concatenate([g1, g2])


@dataclass(frozen=True)
class Strategy:
    """A registry entry: the relabel function and everything the rest of the code needs to know about it."""

    relabel: Callable  # relabel(ep, ctx) -> (t, goals)
    goals: Callable  # goals(k): relabelled goals per transition (the memory estimate, tooling/checks.py)
    uses_k: bool = False  # reads ctx.k (the CLI refuses --k otherwise)
    uses_alpha: bool = False  # reads ctx.alpha (the CLI refuses --alpha otherwise)
    scored_pairs: Callable = None  # scored_pairs(T, k): (transition, goal) pairs scored by the critic at once

    @property
    def reads_critic(self):
        return self.scored_pairs is not None


def max_her_batch(T, k):
    """The (transition, goal) pairs max_her_scores puts through the networks at once: T x T, in batches."""
    return T * min(T, max(1, max_her_rows(T) // T))


STRATEGIES = {  # the paper's six, then the variants of "Beyond the paper"
    "none": Strategy(relabel_none, goals=lambda k: 0),
    "final": Strategy(relabel_final, goals=lambda k: 1),
    "future": Strategy(relabel_future, goals=lambda k: k, uses_k=True),
    "episode": Strategy(relabel_episode, goals=lambda k: k, uses_k=True),
    "random": Strategy(relabel_random, goals=lambda k: k, uses_k=True),
    "max": Strategy(relabel_max, goals=lambda k: 1, scored_pairs=max_her_batch),
    "max-soft": Strategy(relabel_max_soft, goals=lambda k: k, uses_k=True, uses_alpha=True, scored_pairs=max_her_batch),
    "max-future": Strategy(relabel_max_future, goals=lambda k: 1, uses_k=True, scored_pairs=lambda T, k: T * k),
    "future+max": Strategy(relabel_future_max, goals=lambda k: k + 1, uses_k=True, scored_pairs=max_her_batch),
}


# ----------------------------------------------------------------------------
# Exploration, Sec. IV-B
# ----------------------------------------------------------------------------
class EpsilonGreedy:
    """With probability eps a uniform random action, else mu(s, g) (Sec. IV-B), plus Gaussian noise if
    ``cfg.action_noise`` (OpenAI baselines' HER: its random_eps is eps held at 0.3, its noise_eps 0.2).

    eps <- max(eps_min, eps_decay * eps) after every step or every episode,
    as ``cfg.eps_schedule`` says (README, erratum 4).  Random actions are drawn
    from the run's own Generator, not from the env's action space.
    """

    def __init__(self, cfg, action_space, rng):
        self.cfg, self.rng, self.eps = cfg, rng, cfg.eps_start
        self.low = np.asarray(action_space.low, dtype=np.float64)
        self.high = np.asarray(action_space.high, dtype=np.float64)

    def action(self, agent, o, g):
        """a_t for state o and goal g."""
        if self.rng.random() < self.eps:
            return self.low + (self.high - self.low) * self.rng.random(self.low.shape)  # uniform over the box
        a = agent.act(o, g)
        if self.cfg.action_noise:  # not the paper: mu(s, g) + N(0, (noise * half-width)^2), clipped (baselines' HER)
            a = np.clip(a + self.cfg.action_noise * (self.high - self.low) / 2 * self.rng.normal(size=a.shape),
                        self.low, self.high)
        return a

    def decay(self, when):
        """Decay eps if the schedule is ``when``: "step" or "episode"."""
        if when == self.cfg.eps_schedule:
            self.eps = max(self.cfg.eps_min, self.eps * self.cfg.eps_decay)  # decay exploration factor


# ----------------------------------------------------------------------------
# Training: Algorithm 1
# ----------------------------------------------------------------------------
class RunGenerators(NamedTuple):
    """A run's independent random streams, all from one seed: same seed, same numbers."""

    init: np.random.Generator  # the networks' initial weights
    env: np.random.Generator  # the seed of the training env
    explore: np.random.Generator  # epsilon-greedy
    replay: np.random.Generator  # minibatches
    relabel: np.random.Generator  # the goal strategies
    eval: np.random.Generator  # the seeds of the evaluation episodes

    @classmethod
    def from_seed(cls, seed):
        return cls(*(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)))


class EpisodeRecorder:
    """Alg. 1's episode_transitions E, filled step by step, with the episode's return and success."""

    def __init__(self, obs):
        self.obs, self.ag, self.actions = [obs["observation"]], [obs["achieved_goal"]], []
        self.goal = obs["desired_goal"]
        self.ret, self.success, self.over = 0.0, False, False
        self.losses = []  # (critic loss, actor loss) of each optimisation step during the episode

    def add(self, a, obs, r, terminated, truncated, info):
        """Add (s_t, a_t, s_{t+1}) to E.  The episode is over once terminated or truncated."""
        self.obs.append(obs["observation"])
        self.ag.append(obs["achieved_goal"])
        self.actions.append(a)
        self.ret += r
        self.success |= bool(info.get("is_success", terminated))
        self.over = terminated or truncated

    def episode(self):
        """E as arrays (float64, whatever the env's dtype)."""
        return Episode(*(np.array(x, dtype=np.float64) for x in (self.obs, self.ag, self.actions, self.goal)))


def make_env(cfg):
    """The task of this config: the paper's, or a Gymnasium env (tooling/gymgoal.py, the optional extra)."""
    cfg = cfg.resolved()
    if cfg.env == "point":
        return PointGoalEnv(cfg.dim, dt=cfg.dt, max_steps=cfg.max_steps, tolerance=cfg.tolerance)
    from tooling import gymgoal  # imports Gymnasium-Robotics only now

    return gymgoal.make(cfg.env, cfg.max_steps, cfg.continuing)


class Interrupted(Exception):
    """Training was asked to stop (Ctrl-C or SIGTERM): the unfinished episode is dropped."""


def never():
    return False


def train(cfg, env_factory=None, callback=None, should_stop=never, recorder=None):
    """Train one agent by Algorithm 1; returns the history (a dict of arrays, docs/reference.md).

    ``env_factory()`` builds a goal environment: the paper's task for ``cfg`` by
    default, or any env with Gymnasium's goal-env API (tooling/checks.py).
    ``callback(episode, row)`` is called after every episode with its metrics.
    ``should_stop()`` is polled every step: once it is true, training stops, the
    unfinished episode is dropped and the history is marked "interrupted".
    ``recorder`` is the recording hook (default tooling.record.Recorder): built as
    recorder(cfg, env, eval_envs, eval_rng), called once at the end of each episode.
    """
    from tooling import checks, record  # not Alg. 1; imported here because both import this file

    if not isinstance(cfg, Config):
        raise ValueError(f"train() takes a Config, got {cfg!r}")
    cfg = cfg.resolved()
    rng = RunGenerators.from_seed(cfg.seed)
    make = checks.guarded(env_factory or functools.partial(make_env, cfg), cfg)  # every reset and step checked
    env = make()
    obs_dim, act_dim, goal_dim = checks.preflight(cfg, env)  # the env's contract and the memory, up front
    relabel = STRATEGIES[cfg.strategy].relabel
    bounds = target_bounds(cfg, getattr(env, "reward_range", None), getattr(env, "continuing", False))
    agent = Agent(obs_dim, act_dim, goal_dim, cfg, rng.init)  # lines 1-2: Q, mu at random; Q' <- Q, mu' <- mu
    # line 3: initialise replay buffer R (with replay_k, it also keeps what future_relabel draws from)
    buffer = ReplayBuffer(obs_dim, act_dim, goal_dim, cfg.buffer_size, future_goals=cfg.replay_k > 0)
    her = (1 - 1 / (1 + cfg.replay_k), env) if cfg.replay_k else None  # not Alg. 1: future at minibatch time
    explore = EpsilonGreedy(cfg, env.action_space, rng.explore)
    archive = GoalArchive(goal_dim, cfg.buffer_size)  # every achieved goal so far, for `random`
    log = (recorder or record.Recorder)(cfg, env, [make() for _ in range(cfg.n_eval)], rng.eval)
    env_seed = int(rng.env.integers(2 ** 63))
    try:
        for episode in range(1, cfg.episodes + 1):  # for episode = 1, M
            E = EpisodeRecorder(env.reset(seed=env_seed if episode == 1 else None)[0])  # E = []; reset: s_t, g
            o, g = E.obs[0], E.goal
            while not E.over:  # for t = 1, T
                a = explore.action(agent, o, g)  # select a_t by the exploration factor and the actor
                obs, r, terminated, truncated, info = env.step(a)  # execute a_t, observe r_t and s_{t+1}
                buffer.add(Batch.one(o, a, r, obs["observation"], g, terminated))  # store (s_t,a_t,r_t,s_t+1,g) in R
                E.add(a, obs, r, terminated, truncated, info)  # add (s_t, a_t, s_{t+1}) to E
                if buffer.n >= cfg.batch_size and not cfg.updates:  # perform one step of optimisation, Eq. (4)-(7)
                    E.losses.append(optimise(agent, buffer.sample(cfg.batch_size, rng.replay, her), cfg, bounds))
                explore.decay("step")  # decay the exploration factor, if per step (the default; erratum 4)
                o = obs["observation"]
                if should_stop():  # not Alg. 1: Ctrl-C or SIGTERM
                    raise Interrupted
            ep = E.episode()
            archive.add(ep.ag[1:])
            ctx = RelabelContext(rng=rng.relabel, k=cfg.k, agent=agent, env=env, gamma=cfg.gamma, bounds=bounds,
                                 seen=archive.seen(), alpha=cfg.alpha, terminal=cfg.terminal_in_target,
                                 critic=cfg.max_her_critic)
            t, goals = relabel(ep, ctx)  # the strategy's new goals (Max HER: g_new = arg max delta(g^), Eq. 9-10)
            new = relabelled_transitions(ep, t, goals, env)  # compute r^_t (and done^_t) for the new goals
            if cfg.replay_k:  # not Alg. 1: `new` is not stored, each minibatch draws its own goals (baselines' HER)
                buffer.end_episode(ep)
            else:
                buffer.add(new)  # store the new transitions (s_t, a_t, r^_t, s_{t+1}, g_new) in R
            if cfg.normalise:  # not Alg. 1: the running statistics of the states and goals stored (baselines' HER)
                agent.observe(ep.obs[:-1], np.repeat(ep.goal[None], ep.T, axis=0))
                agent.observe(new.o, new.g)
            n = cfg.updates if buffer.n >= cfg.batch_size else 0  # not Alg. 1: baselines' schedule, n steps now
            E.losses += [optimise(agent, buffer.sample(cfg.batch_size, rng.replay, her), cfg, bounds) for _ in range(n)]
            if cfg.target_update == "episode" and E.losses:  # not Alg. 1: Eq. (7) once, after the episode's steps
                update_targets(agent, cfg)
            explore.decay("episode")  # decay the exploration factor, if per episode (--eps-schedule episode)
            row = log.record(episode, E, ep, new, agent, explore.eps)  # metrics, evaluation, Q snapshots
            if callback is not None:
                callback(episode, row)
    except Diverged as err:
        log.diverged = f"non-finite loss at episode {episode}, step {len(E.actions)} ({err})"
    except Interrupted:
        log.interrupted = True
    return log.history(agent)


# ----------------------------------------------------------------------------
# The command line: python maxher.py --dim 1 --strategy max
# ----------------------------------------------------------------------------
def main(argv=None):
    """python maxher.py ...: the command line, in tooling/cli.py."""
    from tooling import cli

    return cli.main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
