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

Below the divider, the tooling: recording metrics, evaluation, run folders,
plots and the command line (python maxher.py --dim 1 --strategy max).

Where the paper is wrong or silent, a comment says so and points to the
README's "Errata" and "Choices the paper leaves open".
"""

import argparse
import concurrent.futures
import contextlib
import csv
import dataclasses
import functools
import io
import json
import math
import os
import signal
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import NamedTuple

import tooling

if __name__ == "__main__":
    tooling.one_blas_thread()  # before NumPy is imported

import numpy as np

import gymgoal
import optimal
from envs import PointGoalEnv, is_finite_number, is_integer
from nets import MLP, Adam, soft_update
from tooling import atomic_write, atomic_write_text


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
                      "PointMaze_UMaze-v3 (needs requirements-extra.txt; README, 'On a real benchmark')")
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
    buffer_size: int = _field(200_000, "replay buffer capacity; no default run overwrites anything (paper silent)")
    k: int = _field(4, "relabelled goals per transition for future/episode/random (HER paper's 4)")
    alpha: float = _field(1.0, "max-soft: P(goal) proportional to delta(goal)^alpha (0: episode; large: max)")
    eps_start: float = _field(1.0, "initial exploration factor epsilon (Sec. IV-B)")
    eps_decay: float = _field(0.999, "epsilon <- max(eps_min, eps_decay * epsilon) (Sec. IV-B)")
    eps_min: float = _field(None, "floor of epsilon (Sec. IV-B for the paper's tasks)")
    eps_schedule: str = _field("step", "decay epsilon every 'step' or every 'episode' (see README errata)")
    clip_target: bool = _field(True, "clip the Bellman target to the attainable range of Q, [r_min / (1 - gamma), "
                               "r_max] for the paper's tasks (target_bounds)")
    action_l2: float = _field(0.0, "actor penalty action_l2 * mean(a^2), as OpenAI baselines' HER (not in the paper)")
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

    def __post_init__(self):
        for f in dataclasses.fields(self):  # types first: booleans are booleans, counts are integers
            value = getattr(self, f.name)
            if value is None and f.name in TASK_FIELDS:
                continue
            kind = {bool: "True or False", int: "an integer", float: "a finite number", str: "a string"}[f.type]
            if not {bool: lambda v: isinstance(v, bool), int: is_integer, float: is_finite_number,
                    str: lambda v: isinstance(v, str)}[f.type](value):
                raise ValueError(f"{f.name} must be {kind}, got {value!r}")
            if isinstance(value, np.generic):  # a NumPy scalar: keep the Python number (JSON, repr)
                object.__setattr__(self, f.name, value.item())
        checks = [
            (self.dim in (1, 2), f"dim must be 1 or 2, got {self.dim!r}"),
            (self.env == "point" or self.env.strip() == self.env != "", f"env must be 'point' or a Gymnasium "
             f"env id, got {self.env!r}"),
            (self.strategy in STRATEGIES,
             f"strategy must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}"),
            (self.episodes is None or self.episodes >= 1, "episodes must be positive"),
            (self.seed >= 0, f"seed must be non-negative, got {self.seed}"),
            (self.hidden is None or self.hidden >= 1, "hidden must be positive"),
            (self.depth is None or self.depth >= 1, "depth must be positive"),
            (self.max_steps is None or self.max_steps >= 1, "max_steps must be positive"),
            (0 < self.gamma < 1, "gamma must lie in (0, 1)"),
            (0 < self.tau <= 1, "tau must lie in (0, 1]"),
            (self.lr_actor > 0 and (self.lr_critic is None or self.lr_critic > 0), "learning rates must be positive"),
            (self.batch_size is None or self.batch_size >= 1, "batch_size must be positive"),
            (self.buffer_size >= (self.batch_size or 1), "buffer_size must be at least batch_size"),
            (self.k >= 1, "k must be positive"),
            (self.alpha >= 0, "alpha must be non-negative"),
            (self.action_l2 >= 0, "action_l2 must be non-negative"),
            (0 <= (self.eps_start if self.eps_min is None else self.eps_min) <= self.eps_start <= 1,
             "need 0 <= eps_min <= eps_start <= 1"),
            (0 < self.eps_decay <= 1, "eps_decay must lie in (0, 1]"),
            (self.eps_schedule in EPS_SCHEDULES, "eps_schedule must be 'step' or 'episode'"),
            (self.max_her_critic in ("target", "online"), "max_her_critic must be 'target' or 'online'"),
            (self.n_eval >= 0, "n_eval must be non-negative"),
            (self.eval_every is None or self.eval_every >= 1, "eval_every must be positive"),
            (self.snapshot_every >= 0, "snapshot_every must be non-negative"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        if self.env == "point":
            PointGoalEnv(self.dim, dt=self.dt, tolerance=self.tolerance)  # checks dt and tolerance

    @property
    def task(self):
        """The key of TASK_DEFAULTS for this config: 1, 2 (the paper's tasks) or "gym"."""
        return self.dim if self.env == "point" else "gym"

    def resolved(self):
        """The same config with every ``None`` replaced by its task's default (TASK_DEFAULTS)."""
        defaults = TASK_DEFAULTS[self.task]
        return dataclasses.replace(self, **{k: defaults[k] for k in TASK_FIELDS if getattr(self, k) is None})


# The defaults that differ between tasks, each None in Config (README, "Choices the paper leaves open"
# and "On a real benchmark").  "gym" is for Gymnasium envs such as PointMaze, where max_steps None keeps
# the env's own time limit (300 for PointMaze_UMaze-v3).
TASK_DEFAULTS = {
    1: dict(episodes=100, hidden=4, depth=1, max_steps=100, lr_critic=3e-2, batch_size=64, eps_min=0.05, eval_every=1),
    2: dict(episodes=300, hidden=20, depth=1, max_steps=100, lr_critic=3e-2, batch_size=64, eps_min=0.05, eval_every=1),
    "gym": dict(episodes=300, hidden=64, depth=2, max_steps=None, lr_critic=1e-3, batch_size=128, eps_min=0.2,
                eval_every=5),
}
TASK_FIELDS = tuple(TASK_DEFAULTS[1])


# ----------------------------------------------------------------------------
# Networks: actor mu(s, g | theta^mu) and critic Q(s, a, g | theta^Q)  (UVFA, Sec. II-C)
# ----------------------------------------------------------------------------
class Agent:
    """Actor, critic, their target copies (Alg. 1, lines 1-2) and their optimisers."""

    def __init__(self, obs_dim, act_dim, goal_dim, cfg, rng):
        hidden = [cfg.hidden] * cfg.depth
        self.obs_dim, self.act_dim, self.goal_dim = obs_dim, act_dim, goal_dim
        self.actor = MLP([obs_dim + goal_dim, *hidden, act_dim], out_activation="tanh", rng=rng)
        self.critic = MLP([obs_dim + act_dim + goal_dim, *hidden, 1], rng=rng)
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


def q_value(critic, o, a, g):
    """Q(s, a, g) for a batch: (B, .) each -> (B,), cache."""
    q, cache = critic.forward(np.concatenate([o, a, g], axis=1))  # input (B, obs+act+goal)
    return q[:, 0], cache


def policy(actor, o, g):
    """mu(s, g) for a batch: (B, obs_dim), (B, goal_dim) -> (B, act_dim), cache."""
    return actor.forward(np.concatenate([o, g], axis=1))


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
    """Preallocated ring of transitions (s, a, r, s', g, done); the oldest is overwritten."""

    def __init__(self, obs_dim, act_dim, goal_dim, size):
        self.size, self.ptr, self.n = size, 0, 0
        self.o = np.zeros((size, obs_dim))
        self.a = np.zeros((size, act_dim))
        self.r = np.zeros(size)
        self.o2 = np.zeros((size, obs_dim))
        self.g = np.zeros((size, goal_dim))
        self.done = np.zeros(size)

    def add(self, batch):
        """Store the M transitions of a Batch."""
        m = len(batch.r)
        i = slice(self.ptr, self.ptr + m) if self.ptr + m <= self.size else ring_slots(self.ptr, m, self.size)
        self.o[i], self.a[i], self.r[i], self.o2[i], self.g[i], self.done[i] = batch
        self.ptr = (self.ptr + m) % self.size
        self.n = min(self.n + m, self.size)

    def sample(self, batch_size, rng):
        """A uniform minibatch of N transitions (with replacement), as a Batch."""
        i = rng.integers(0, self.n, size=batch_size)  # x.take(i, axis=0) is x[i], the rows i
        return Batch(*(x.take(i, axis=0) for x in (self.o, self.a, self.r, self.o2, self.g, self.done)))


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


def bellman_target(agent, r, o2, g, done, gamma, bounds, critic=None):
    """y for a batch of transitions, computed with the target networks (Alg. 1).

    A transition that reached its goal (done = 1) is terminal and does not
    bootstrap (README, erratum 5).  A time-limit cut-off is not terminal: its
    done flag is 0.  ``critic`` replaces the target critic Q' (the paper's
    Max HER target, erratum 3, uses the online one).
    """
    a2, _ = policy(agent.actor_targ, o2, g)  # mu'(s', g)      (B, act_dim)
    q2, _ = q_value(agent.critic_targ if critic is None else critic, o2, a2, g)  # Q'(s', mu', g)  (B,)
    y = r + gamma * (1.0 - done) * q2  # Eq. (5): y = r + gamma Q'(s', mu'(s', g), g)
    return np.clip(y, *bounds)  # clipped to the attainable range of Q (README, choices)


def compute_loss_q(agent, batch, gamma, bounds, out=None):
    """Eq. (4): L = 1/N sum (y - Q(s, a, g))^2.  Returns L and dL/dtheta^Q (written into ``out`` if given)."""
    y = bellman_target(agent, batch.r, batch.o2, batch.g, batch.done, gamma, bounds)  # no gradient flows into y
    q, cache = q_value(agent.critic, batch.o, batch.a, batch.g)
    err = q - y  # (N,)
    grads, _ = agent.critic.backward((2.0 / len(err)) * err[:, None], cache, out=out)  # d/dQ of mean(err^2)
    return float(err @ err) / len(err), grads


def compute_loss_pi(agent, o, g, action_l2=0.0, out=None):
    """Eq. (6): ascend J = 1/N sum Q(s, mu(s, g), g).  Returns -J and d(-J)/dtheta^mu (into ``out`` if given).

    The chain rule: dJ/dtheta^mu = dQ/da (from the critic's *input* gradient)
    times da/dtheta^mu (the actor's backward pass).  The critic is only read.
    ``action_l2`` > 0 adds OpenAI baselines' penalty action_l2 * mean(a^2) to -J (not in
    the paper; README, "Beyond the paper"): it keeps the tanh output away from +-1.
    """
    a, actor_cache = policy(agent.actor, o, g)  # a = mu(s, g)     (N, act_dim)
    q, critic_cache = q_value(agent.critic, o, a, g)
    dq = np.full((len(q), 1), -1.0 / len(q))  # d(-J)/dQ
    _, dx = agent.critic.backward(dq, critic_cache, param_grads=False)  # dx = d(-J)/d[s, a, g]
    da = dx[:, agent.obs_dim:agent.obs_dim + agent.act_dim]  # keep the action columns
    loss = -float(q.sum()) / len(q)
    if action_l2:
        da = da + action_l2 * 2.0 * a / a.size  # d/da of action_l2 * mean(a^2)
        loss += action_l2 * float(np.mean(a ** 2))
    grads, _ = agent.actor.backward(da, actor_cache, out=out)  # backprop through mu
    return loss, grads


class Diverged(RuntimeError):
    """A loss became non-finite: training cannot go on."""


def optimise(agent, batch, cfg, bounds):
    """Alg. 1, "Perform one step of optimization" on a sampled minibatch: critic, actor, targets.

    Returns (critic loss, actor loss); raises Diverged if either is not finite.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # a non-finite loss is reported below
        # The gradients go into the agent's two reused buffers (out=): the same numbers as fresh
        # arrays, about 10% of a training step faster (benchmark.py, "gradient buffers").
        if not cfg.terminal_in_target:  # Alg. 1 as printed: every target bootstraps (README, erratum 5)
            batch = batch._replace(done=np.zeros_like(batch.done))
        loss_q, grads_q = compute_loss_q(agent, batch, cfg.gamma, bounds, out=agent.critic_grads)  # y_t; Eq. (4)
        agent.critic_opt.step(grads_q)  # update the critic by minimising L
        loss_pi, grads_pi = compute_loss_pi(agent, batch.o, batch.g, cfg.action_l2, out=agent.actor_grads)  # Eq. (6)
        agent.actor_opt.step(grads_pi)  # one step of gradient ascent on J
        # Eq. (7) for both targets.  Alg. 1 prints theta^Q' <- tau theta^Q + (1 - tau) theta^Q,
        # a typo for (1 - tau) theta^Q' (README, erratum 1).
        # (printed_target_update: the line as printed, theta^Q' <- theta^Q, which is a soft update with tau = 1.)
        soft_update(agent.critic_targ, agent.critic, 1.0 if cfg.printed_target_update else cfg.tau)
        soft_update(agent.actor_targ, agent.actor, cfg.tau)
    if not (math.isfinite(loss_q) and math.isfinite(loss_pi)):
        raise Diverged(f"critic {loss_q}, actor {loss_pi}")
    return loss_q, loss_pi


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


def relabelled_transitions(ep, t, goals, env):
    """Transitions t of ``ep`` with new goals, as a Batch: reward *and* done recomputed for them."""
    ag2 = ep.ag[t + 1]
    r_hat = env.compute_reward(ag2, goals, {})  # r^_t for the new goal
    done_hat = env.compute_terminated(ag2, goals, {}).astype(np.float64)  # reached the new goal: terminal
    return Batch(ep.obs[t], ep.actions[t], r_hat, ep.obs[t + 1], goals, done_hat)


@dataclass(kw_only=True)
class RelabelContext:
    """What a strategy may use besides the episode."""

    rng: np.random.Generator
    k: int  # goals per transition (future, episode, random, max-soft, max-future)
    agent: Agent = None  # Max HER scores goals with the critic
    env: object = None  # for compute_reward / compute_terminated
    gamma: float = None  # the discount in Max HER's target (Config.gamma)
    bounds: tuple = (-np.inf, np.inf)  # the clip of the Bellman target (target_bounds)
    seen: np.ndarray = None  # (M, goal_dim) goals achieved so far in training (random)
    alpha: float = None  # max-soft's exponent (Config.alpha)
    terminal: bool = True  # Config.terminal_in_target: False scores with Alg. 1's printed target (erratum 5)
    critic: object = None  # the critic inside the scores' target: None, the target critic (erratum 3)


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


def squared_bellman_errors(ep, t, goals, agent, env, gamma, bounds, terminal=True, critic=None):
    """delta_t^2 of Eq. (8) for transitions ``t`` of ``ep``, each with its own goal: (M,).

    r^ and done^ are recomputed for each goal, and y uses the target networks (Eq. 5).
    ``terminal=False`` and ``critic`` give the paper's printed target (errata 5 and 3).
    """
    batch = relabelled_transitions(ep, t, goals, env)
    done = batch.done if terminal else np.zeros_like(batch.done)
    y = bellman_target(agent, batch.r, batch.o2, batch.g, done, gamma, bounds, critic)
    q, _ = q_value(agent.critic, batch.o, batch.a, batch.g)
    return (q - y) ** 2  # Eq. (8): delta = Q(s_t, a_t, g) - y_t, squared


MAX_HER_ROWS = 2 ** 14  # (candidate, transition) pairs scored at once: T <= 128 in one batch (benchmark.py)


def max_her_scores(ep, agent, env, gamma, bounds, terminal=True, critic=None, rows=MAX_HER_ROWS):
    """Max HER (Alg. 1, bottom; Eq. 9-10).  Returns (g_new, delta for every candidate).

    Candidates g^_i = ag[i], i = 1..T: every state the episode reached.  For each,
    every transition t gets r^_t and done^_t recomputed, and

        delta(g^) = sum_t ( Q(s_t, a_t, g^) - (r^_t + gamma Q'(s_{t+1}, mu'(s_{t+1}, g^), g^)) )^2

    with the *target* networks inside the target, as in the training target of
    Alg. 1 (the paper writes theta^Q in Q' here; README, erratum 3).  The T x T
    (candidate, transition) pairs go through the networks in batches of about
    ``rows`` pairs: one batch for the paper's T = 100; PointMaze's T = 300 (90,000
    pairs) in six, which bounds the memory and gives the same deltas.
    """
    T = ep.T
    cand = ep.ag[1:]  # (T, goal_dim) candidate goals
    delta = np.empty(T)
    per = max(1, rows // T)  # candidates per batch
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


# -- Beyond the paper: variants of Bellman-error goal selection (README, "Beyond the paper") --
def relabel_max_soft(ep, ctx):
    """Max-soft: k goals per transition, each ag[j] drawn with probability proportional to delta(ag[j])^alpha.

    Prioritized Experience Replay's idea (sample by TD error to a power alpha)
    applied to goals instead of transitions: alpha = 0 is `episode`, and as
    alpha -> infinity every draw lands on Max HER's goal.  No importance weights:
    the critic is conditioned on the goal, so which goals it is trained on
    changes where it is accurate but not the Bellman target of any (s, a, g) -- because the
    tasks here are deterministic (README, "Beyond the paper").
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


STRATEGIES = {
    "none": relabel_none,
    "final": relabel_final,
    "future": relabel_future,
    "episode": relabel_episode,
    "random": relabel_random,
    "max": relabel_max,
    "max-soft": relabel_max_soft,
    "max-future": relabel_max_future,
    "future+max": relabel_future_max,
}


# ----------------------------------------------------------------------------
# Exploration, Sec. IV-B
# ----------------------------------------------------------------------------
class EpsilonGreedy:
    """With probability eps a uniform random action, else mu(s, g) (Sec. IV-B).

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
        return agent.act(o, g)

    def decay(self, when):
        """Decay eps if the schedule is ``when``: "step" or "episode"."""
        if when == self.cfg.eps_schedule:
            self.eps = max(self.cfg.eps_min, self.eps * self.cfg.eps_decay)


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
    """The task of this config: the paper's, or a Gymnasium env (gymgoal.py, the optional extra)."""
    cfg = cfg.resolved()
    if cfg.env == "point":
        return PointGoalEnv(cfg.dim, dt=cfg.dt, max_steps=cfg.max_steps, tolerance=cfg.tolerance)
    return gymgoal.make(cfg.env, cfg.max_steps, cfg.continuing)  # imports Gymnasium-Robotics only now


class Interrupted(Exception):
    """Training was asked to stop (Ctrl-C or SIGTERM): the unfinished episode is dropped."""


def check_env(env):
    """Probe a goal env once, before training: returns (obs_dim, act_dim, goal_dim).

    Checks what train() relies on -- Gymnasium's goal-env API: a dict observation
    space with 1-D "observation", "achieved_goal" and "desired_goal" boxes, an
    action box of [-1, 1] (the actor's tanh), and compute_reward /
    compute_terminated vectorised over a batch -- and raises ValueError naming
    the method or space and the shapes it got against those expected.
    """
    try:
        spaces = {key: env.observation_space[key] for key in ("observation", "achieved_goal", "desired_goal")}
    except (KeyError, TypeError, AttributeError) as err:
        raise ValueError("observation_space must map 'observation', 'achieved_goal' and 'desired_goal' "
                         f"to boxes (a goal env), got {getattr(env, 'observation_space', None)!r} ({err!r})") from None
    for key, space in spaces.items():
        if len(getattr(space, "shape", ())) != 1:
            raise ValueError(f"observation_space[{key!r}] must have a 1-D shape, got {getattr(space, 'shape', None)}")
    if spaces["achieved_goal"].shape != spaces["desired_goal"].shape:
        raise ValueError(f"achieved_goal and desired_goal must have the same shape, got "
                         f"{spaces['achieved_goal'].shape} and {spaces['desired_goal'].shape}")
    act = env.action_space
    low, high = np.asarray(act.low, dtype=np.float64), np.asarray(act.high, dtype=np.float64)
    if low.ndim != 1 or not (np.all(low == -1.0) and np.all(high == 1.0)):
        raise ValueError(f"action_space must be a 1-D box [-1, 1] (the actor's tanh output), got low {low.tolist()} "
                         f"and high {high.tolist()}: rescale the env's actions")
    goal_dim = spaces["desired_goal"].shape[0]
    batch = 3
    achieved = np.linspace(0.0, 0.5, batch * goal_dim).reshape(batch, goal_dim)  # (3, goal_dim)
    desired = np.zeros((batch, goal_dim))
    for method in ("compute_reward", "compute_terminated"):
        try:
            out = np.asarray(getattr(env, method)(achieved, desired, {}))
        except AttributeError:
            raise ValueError(f"the env has no {method}(achieved_goal, desired_goal, info)") from None
        except Exception as err:  # a method that cannot take a batch at all
            raise ValueError(f"{method} failed on a batch of {batch} goals of shape ({batch}, {goal_dim}): "
                             f"{type(err).__name__}: {err}") from None
        if out.shape != (batch,):
            raise ValueError(f"{method}(achieved_goal, desired_goal, info) on ({batch}, {goal_dim}) goals must "
                             f"return shape ({batch},), got {out.shape}: it must be vectorised")
    return spaces["observation"].shape[0], act.shape[0], goal_dim


def episode_limit(env, cfg):
    """The most steps an episode of ``env`` can last: its ``max_steps``, Gymnasium's TimeLimit, or the config's."""
    spec_limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    limit = getattr(env, "max_steps", None) or spec_limit or cfg.resolved().max_steps
    if limit is None:
        raise ValueError("the env has no time limit (no max_steps, no spec.max_episode_steps): give --max-steps")
    return int(limit)


def never():
    return False


def train(cfg, env_factory=None, callback=None, should_stop=never):
    """Train one agent by Algorithm 1; returns the history (a dict of arrays, see README).

    ``env_factory()`` builds a goal environment: the paper's task for ``cfg`` by
    default, or any env with Gymnasium's goal-env API (see check_env).
    ``callback(episode, row)`` is called after every episode with its metrics.
    ``should_stop()`` is polled every step: once it is true, training stops, the
    unfinished episode is dropped and the history is marked "interrupted".
    """
    cfg = cfg.resolved()
    rng = RunGenerators.from_seed(cfg.seed)
    make = env_factory or functools.partial(make_env, cfg)
    env = make()
    obs_dim, act_dim, goal_dim = check_env(env)
    check_memory(memory_estimate(cfg, (obs_dim, act_dim, goal_dim), episode_limit(env, cfg)))
    relabel = STRATEGIES[cfg.strategy]
    bounds = target_bounds(cfg, getattr(env, "reward_range", None), getattr(env, "continuing", False))
    agent = Agent(obs_dim, act_dim, goal_dim, cfg, rng.init)  # lines 1-2: Q, mu at random; Q' <- Q, mu' <- mu
    buffer = ReplayBuffer(obs_dim, act_dim, goal_dim, cfg.buffer_size)  # line 3: initialise replay buffer R
    explore = EpsilonGreedy(cfg, env.action_space, rng.explore)
    archive = GoalArchive(goal_dim, cfg.buffer_size)  # every achieved goal so far, for `random`
    log = Recorder(cfg, env, [make() for _ in range(cfg.n_eval)], rng.eval)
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
                if buffer.n >= cfg.batch_size:  # perform one step of optimisation, Eq. (4)-(7)
                    E.losses.append(optimise(agent, buffer.sample(cfg.batch_size, rng.replay), cfg, bounds))
                explore.decay("step")
                o = obs["observation"]
                if should_stop():  # not Alg. 1: Ctrl-C or SIGTERM
                    raise Interrupted
            ep = E.episode()
            archive.add(ep.ag[1:])
            ctx = RelabelContext(rng=rng.relabel, k=cfg.k, agent=agent, env=env, gamma=cfg.gamma, bounds=bounds,
                                 seen=archive.seen(), alpha=cfg.alpha, terminal=cfg.terminal_in_target,
                                 critic=agent.critic if cfg.max_her_critic == "online" else None)
            t, goals = relabel(ep, ctx)  # Max HER: delta(g^) for each g^ in E, g_new = the arg max (Eq. 9-10)
            new = relabelled_transitions(ep, t, goals, env)  # compute r^_t (and done^_t) using g_new
            buffer.add(new)  # store the new transitions (s_t, a_t, r^_t, s_{t+1}, g_new) in R
            explore.decay("episode")  # decay exploration factor
            row = log.record(episode, E, ep, new, agent, explore.eps)  # metrics, evaluation, Q snapshots
            if callback is not None:
                callback(episode, row)
    except Diverged as err:
        log.diverged = f"non-finite loss at episode {episode}, step {len(E.actions)} ({err})"
    except Interrupted:
        log.interrupted = True
    return log.history(agent)


# ============================================================================
# Tooling: everything below measures, saves, plots or parses; none of it is the algorithm.
# ============================================================================
METRICS = ("train_return", "train_success", "train_length", "epsilon", "critic_loss",
           "actor_loss", "eval_success", "eval_return", "relabel_success", "relabel_time",
           "relabel_distance", "relabel_spread", "wall_time")


class Recorder:
    """Per-episode metrics by name (METRICS), evaluation and Q-landscape snapshots for train()."""

    def __init__(self, cfg, env, eval_envs, eval_rng):
        self.cfg, self.env, self.eval_envs, self.eval_rng = cfg, env, eval_envs, eval_rng
        self.rows = {m: [] for m in METRICS}
        self.snapshots = {"episode": [], "q": [], "axes": None, "truth": []}
        self.grid = None  # the fixed (s, a, g) points of against_q_star, made on first use
        self.diverged = None
        self.interrupted = False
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
                          record=snapshot)
            row["eval_success"], row["eval_return"] = ev["success"].mean(), ev["return"].mean()
        elif self.eval_envs:  # between evaluations: the latest one
            row["eval_success"], row["eval_return"] = self.rows["eval_success"][-1], self.rows["eval_return"][-1]
        (row["relabel_success"], row["relabel_time"], row["relabel_distance"],
         row["relabel_spread"]) = relabel_stats(ep, relabelled.g, relabelled.done)
        row["wall_time"] = time.perf_counter() - self.start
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
        truth = np.array(self.snapshots["truth"], dtype=np.float64).reshape(-1, 3)
        out["q_snapshots"] = {"episode": np.array(self.snapshots["episode"]),
                              "q": np.array(self.snapshots["q"]), "axes": self.snapshots["axes"],
                              "critic_rms_grid": truth[:, 0], "critic_rms_visited": truth[:, 1],
                              "optimality_gap": truth[:, 2]}
        out["agent"] = agent
        return out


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


# ----------------------------------------------------------------------------
# Evaluation and Q-landscape snapshots
# ----------------------------------------------------------------------------
def evaluate(actor, envs, seeds, record=False):
    """Run one noise-free episode in each env (reset with its seed), in lockstep.

    Returns success (n,), return (n,) and, if ``record``, each episode's
    achieved goals (list of (T_i+1, goal_dim)) and desired goal.
    """
    obs = [env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)]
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



# ----------------------------------------------------------------------------
# Memory: estimated before anything large is allocated
# ----------------------------------------------------------------------------
def memory_estimate(cfg, dims, max_steps):
    """Bytes one run allocates, by part ({part: bytes}): an estimate that errs on the high side."""
    cfg = cfg.resolved()
    obs, act, goal = dims
    f, h, deep = 8, cfg.hidden, cfg.depth - 1  # float64
    row = 2 * obs + act + goal + 2  # one transition (s, a, r, s', g, done)
    params = (obs + goal + 1) * h + (h + 1) * act + (obs + act + goal + 1) * h + (h + 1) + 2 * deep * (h + 1) * h
    per_transition = {"none": 0, "final": 1, "max": 1, "future+max": cfg.k + 1}.get(cfg.strategy, cfg.k)
    parts = {
        "replay buffer": cfg.buffer_size * (row + goal) * f,  # R and the archive of achieved goals
        "networks": 8 * params * f,  # online and target, Adam's m and v, gradients, temporaries
        "minibatch": 12 * cfg.batch_size * (row + 2 * cfg.depth * h) * f,
        "relabelled transitions": 4 * max_steps * per_transition * (row + goal + 2) * f,
        "evaluation envs": cfg.n_eval * 4096 + 8 * cfg.n_eval * (obs + goal) * f,
        "history": history_bytes(cfg),
    }
    if cfg.strategy in ("max", "max-soft", "future+max"):
        pairs = min(max_steps ** 2, max_steps * max(1, MAX_HER_ROWS // max_steps))  # one batch of max_her_scores
        parts["Max HER's T x T batch"] = 6 * pairs * (row + goal + 2 * cfg.depth * h) * f
    return parts


def history_bytes(cfg):
    """Memory of one run's history (per-episode metrics and Q snapshots), as kept until it is saved."""
    cfg = cfg.resolved()
    snapshots = cfg.episodes // cfg.snapshot_every + 2 if cfg.snapshot_every else 0
    return 40 * cfg.episodes * (len(METRICS) + 4) + snapshots * 41 * 41 * 8 + 64 * 1024


def available_memory():
    """Bytes of memory available to a new allocation (MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            fields = dict(line.split(":", 1) for line in f)
        return int(fields["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None


def gib(n):
    """Bytes as a short human number: 512 kB, 41.2 MB, 2.5 GB, 23.2 TB, ..."""
    for unit, size in (("PB", 2 ** 50), ("TB", 2 ** 40), ("GB", 2 ** 30), ("MB", 2 ** 20)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 2 ** 10:.3g} kB"


def check_memory(parts, copies=1, extra=0):
    """ValueError (with the estimate) unless ``copies`` runs of ``parts`` plus ``extra`` bytes fit in memory."""
    need = copies * sum(parts.values()) + extra
    have = available_memory()
    if have is not None and need > have:
        largest = sorted(parts.items(), key=lambda kv: -kv[1])[:2]
        detail = ", ".join(f"{name} {gib(n)}" for name, n in largest)
        runs = f" for {copies} runs at once" if copies > 1 else ""
        raise ValueError(f"this needs about {gib(need)} of memory{runs} ({detail} per run"
                         + (f", histories {gib(extra)}" if extra else "") + f"), but {gib(have)} are available")


# ----------------------------------------------------------------------------
# Many runs, stopping on a signal
# ----------------------------------------------------------------------------
class StopFlag:
    """Set by a signal handler; polled by train() (``should_stop=flag.is_set``)."""

    def __init__(self):
        self.signum = None

    def set(self, signum, frame=None):
        self.signum = signum

    def is_set(self):
        return self.signum is not None


@contextlib.contextmanager
def stop_on_signals():
    """Within the block, SIGINT and SIGTERM set the yielded StopFlag instead of killing the process."""
    flag = StopFlag()
    previous = {s: signal.signal(s, flag.set) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _worker_start():
    """Each worker process: die with its parent (Linux), and never be killed by Ctrl-C while idle."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: no orphans if the parent is killed
    except (OSError, AttributeError):
        pass
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, StopFlag().set)  # a run's own flag replaces this while it trains


def _worker_train(cfg):
    """train(cfg) in a worker: SIGINT/SIGTERM (from the terminal or the parent) stop it gracefully."""
    flag = StopFlag()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, flag.set)
    return train(cfg, should_stop=flag.is_set)


def run_many(configs, jobs=1, on_done=None, should_stop=never):
    """Train every config, in up to ``jobs`` worker processes; histories in input order.

    Never more workers than runs.  Each run seeds its own generators from its
    config, so the result does not depend on ``jobs`` or on the order in which
    workers finish.  ``on_done(n, hist)`` is called as each run ends.  Once
    ``should_stop()`` is true, no new run starts, the running ones stop at their
    last finished episode (marked "interrupted"), and what ran is returned.
    """
    workers = max(1, min(jobs, len(configs)))
    out = {}

    def finished(i, hist):
        out[i] = hist
        if on_done:
            on_done(len(out), hist)

    if workers == 1:
        for i, cfg in enumerate(configs):
            if should_stop():
                break
            finished(i, train(cfg, should_stop=should_stop))
        return [out[i] for i in sorted(out)]
    with ProcessPoolExecutor(max_workers=workers, initializer=_worker_start) as pool:
        pending = {pool.submit(_worker_train, cfg): i for i, cfg in enumerate(configs)}
        stopping = False
        while pending:
            done, _ = concurrent.futures.wait(pending, timeout=0.1, return_when=concurrent.futures.FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                if not fut.cancelled():
                    finished(i, fut.result())
            if should_stop() and not stopping:
                stopping = True
                for fut in list(pending):
                    if fut.cancel():  # not started yet: never will be
                        pending.pop(fut)
                for process in list(pool._processes.values()):  # the running ones: stop at their last episode
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(process.pid, signal.SIGTERM)
    return [out[i] for i in sorted(out)]


# ----------------------------------------------------------------------------
# Run folders
# ----------------------------------------------------------------------------
def summarize(hist):
    """A few numbers that describe one run (what summary.json holds)."""
    tail = slice(-10, None)
    ran = len(hist["episode"]) > 0
    return {
        "strategy": hist["config"]["strategy"], "seed": hist["config"]["seed"],
        "episodes": int(len(hist["episode"])),
        "episodes_to_90_eval": hist["episodes_to_90_eval"],
        "episodes_to_90_train": hist["episodes_to_90_train"],
        "episodes_to_sustained_90_eval": hist["episodes_to_sustained_90_eval"],
        "final_eval_success": float(np.mean(hist["eval_success"][tail])) if ran else None,
        "final_train_success": float(np.mean(hist["train_success"][tail])) if ran else None,
        "wall_time": float(hist["wall_time"][-1]) if ran else 0.0,
        "diverged": hist["diverged"],
        "interrupted": hist["interrupted"],
    }


def _json_text(obj):
    return json.dumps(obj, indent=2) + "\n"


def run_folder(root, strategy, seed):
    """Where one run of a sweep is saved: ROOT/<strategy>/seed<seed>."""
    return os.path.join(root, strategy, f"seed{seed}")


def save_run(hist, folder):
    """Write one run's config, metrics, snapshots, networks and summary into ``folder``.

    summary.json is written last: a folder that has it holds a whole run.
    """
    os.makedirs(folder, exist_ok=True)
    atomic_write_text(os.path.join(folder, "config.json"), _json_text(hist["config"]))
    columns = ["episode", *METRICS, "train_success_last10", "train_return_last10"]
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    for row in zip(*(hist[c] for c in columns)):
        writer.writerow([f"{v:.10g}" for v in row])
    atomic_write_text(os.path.join(folder, "metrics.csv"), text.getvalue())
    snaps = hist["q_snapshots"]
    arrays = {c: hist[c] for c in columns}
    arrays.update(q_episode=snaps["episode"], q_grid=snaps["q"], q_critic_rms_grid=snaps["critic_rms_grid"],
                  q_critic_rms_visited=snaps["critic_rms_visited"], q_optimality_gap=snaps["optimality_gap"])
    if snaps["axes"] is not None:
        arrays.update(q_x=snaps["axes"][0], q_y=snaps["axes"][1])
    atomic_write(os.path.join(folder, "history.npz"), lambda f: np.savez(f, **arrays))
    hist["agent"].actor.save(os.path.join(folder, "actor.npz"))
    hist["agent"].critic.save(os.path.join(folder, "critic.npz"))
    atomic_write_text(os.path.join(folder, "summary.json"), _json_text(summarize(hist)))


def load_history(folder):
    """Read back what :func:`save_run` wrote (without the networks)."""
    with open(os.path.join(folder, "config.json")) as f:
        config = json.load(f)
    with np.load(os.path.join(folder, "history.npz")) as data:
        hist = {name: data[name] for name in data.files}
    hist["config"] = config
    hist["q_snapshots"] = {"episode": hist.pop("q_episode"), "q": hist.pop("q_grid"),
                           "axes": (hist.pop("q_x"), hist.pop("q_y")) if "q_x" in hist else None}
    for key in ("critic_rms_grid", "critic_rms_visited", "optimality_gap"):
        hist["q_snapshots"][key] = hist.pop("q_" + key, np.zeros(0))
    with open(os.path.join(folder, "summary.json")) as f:
        summary = json.load(f)
    hist.update({k: v for k, v in summary.items() if k.startswith("episodes_to")})
    hist["episodes_to_sustained_90_eval"] = sustained_from(hist["eval_success"])  # also for older folders
    hist["diverged"], hist["interrupted"] = summary.get("diverged"), summary.get("interrupted", False)
    return hist


def finished_run(folder):
    """The saved history in ``folder`` if it holds a whole run that was not interrupted, else None."""
    hist = load_saved(folder)
    return None if hist is None or hist["interrupted"] else hist


# ----------------------------------------------------------------------------
# Tables and figures
# ----------------------------------------------------------------------------
def by_strategy(histories):
    """Group histories into {strategy: [history, ...]} in registry order."""
    groups = {}
    for h in histories:
        groups.setdefault(h["config"]["strategy"], []).append(h)
    return {s: groups[s] for s in STRATEGIES if s in groups}


PANELS = (("eval_success", "success rate, 10 noise-free evaluation episodes", "success rate", 1, 1),
          ("eval_return", "average return, 10 evaluation episodes", "return", 2, 1),
          ("train_success_last10", "success rate, last 10 training episodes", "success rate", 3, 2),
          ("train_return_last10", "average return, last 10 training episodes", "return", 4, 2))
# (history key, title, y label, the paper's figure number, the task that figure is of): the paper
# shows the evaluation measure only for 1D (Fig. 1-2) and the training measure only for 2D (Fig. 3-4).


def run_notes(hists):
    """'' or '1 diverged, 2 interrupted' for a group of runs."""
    counts = (("diverged", sum(bool(h["diverged"]) for h in hists)),
              ("interrupted", sum(bool(h["interrupted"]) for h in hists)))
    return ", ".join(f"{n} {what}" for what, n in counts if n)


def plot_curves(groups, title="", dim=None):
    """Fig. 1-4 for {strategy: [history, ...]}: mean over seeds, band = +-1 std (clipped to the data's range).

    Runs of different lengths (one that diverged or was interrupted) are padded
    with NaN, so the mean at each episode is over the runs that got there; an x
    marks where a diverged run stopped.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, (key, label, ylabel, figure, paper_dim) in zip(axes.ravel(), PANELS):
        tag = f" (the paper's Fig. {figure})" if dim == paper_dim else " (not in the paper for this task)"
        label = label + (tag if dim else "")
        for strategy, hists in groups.items():
            n = max(len(h[key]) for h in hists)
            if n == 0:
                continue
            ys = np.full((len(hists), n), np.nan)
            for row, h in zip(ys, hists):
                row[:len(h[key])] = h[key]
            x = np.arange(1, n + 1)
            with warnings.catch_warnings():  # all-NaN columns (before a full window) are fine
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)
                lo, hi = np.nanmin(ys), np.nanmax(ys)  # keep the band within the values the seeds took
            notes = run_notes(hists)
            line, = ax.plot(x, mean, label=f"{strategy} ({len(hists)} seeds{', ' + notes if notes else ''})")
            ax.fill_between(x, np.clip(mean - std, lo, hi), np.clip(mean + std, lo, hi),
                            color=line.get_color(), alpha=0.2, lw=0)
            for h in hists:
                if h["diverged"] and len(h[key]):
                    ax.plot(len(h[key]), h[key][-1], "x", color=line.get_color(), ms=8)
        ax.set_title(label, fontsize=9)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("training episode")
    if axes[0, 0].lines:
        axes[0, 0].legend(fontsize=8)
    fig.suptitle(title + "  (line: mean over seeds; band: +-1 std; x: a run that diverged)", fontsize=10)
    fig.tight_layout()
    return fig


def save_figure(fig, path):
    """Write a matplotlib figure as PNG, atomically."""
    import matplotlib.pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=90))
    plt.close(fig)


def task_label(cfg):
    """'1D', '2D' (the paper's tasks) or the Gymnasium env id."""
    return f"{cfg.dim}D" if cfg.env == "point" else cfg.env


def draw_walls(ax, walls):
    """A maze's wall cells (GoalEnvAdapter.walls()) as grey squares; the axes fitted to the maze."""
    import matplotlib.patches as patches

    centres, size = walls
    for x, y in centres:
        ax.add_patch(patches.Rectangle((x - size / 2, y - size / 2), size, size, color="0.8", lw=0))
    lo, hi = centres.min(axis=0) - size / 2, centres.max(axis=0) + size / 2
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal")


def plot_trajectories(result, dim, walls=None):
    """Noise-free evaluation episodes: 1D position against time; 2D paths to the goal (in a maze: among
    its ``walls``, see draw_walls)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    if walls is not None:
        draw_walls(ax, walls)
    for path, goal in zip(result["paths"], result["goals"]):
        if dim == 1:
            line, = ax.plot(np.arange(len(path)), path[:, 0])
            ax.axhline(goal[0], color=line.get_color(), ls=":", lw=1)
        else:
            line, = ax.plot(path[:, 0], path[:, 1])
            ax.plot(*path[0], "o", color=line.get_color(), ms=4)
            ax.plot(*goal, "*", color=line.get_color(), ms=10)
    if dim == 1:
        ax.set(xlabel="step", ylabel="position", title="position against time (dotted: goal)")
    else:
        ax.set(xlabel="x", ylabel="y", title="paths from start (o) to goal (*)")
        if walls is None:
            ax.set(xlim=(-1.5, 1.5), ylim=(-1.5, 1.5), aspect="equal")
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------
class UsageError(Exception):
    """A mistake on the command line, or a file that cannot be read or written: one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message):
        """One line, exit status 2: ``maxher.py: error: ...`` (no usage block, no traceback)."""
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def task_defaults_help(name):
    """'; None: 100 for dim 1, 300 for dim 2, 300 for --env' for a field of TASK_FIELDS, else ''."""
    if name not in TASK_FIELDS:
        return ""
    where = {1: "dim 1", 2: "dim 2", "gym": "--env"}
    values = [f"{'its own' if d[name] is None else format(d[name], 'g')} for {where[t]}" for t, d in TASK_DEFAULTS.items()]
    return "; None: " + ", ".join(values)


def build_parser():
    """Flags: one per Config field (generated from it), plus how to run and report."""
    p = Parser(prog="maxher.py", description="DDPG + HER with Max HER goal selection on the paper's "
               "1D and 2D point-robot tasks, or on a Gymnasium goal env such as PointMaze (--env).",
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        kind = _positive_int if f.name in TASK_FIELDS and f.type is int else f.type  # counts that None may leave open
        if f.name == "eps_schedule":
            p.add_argument(flag, choices=EPS_SCHEDULES, default=f.default, help=f.metadata["help"])
        elif f.name == "strategy":
            p.add_argument(flag, choices=[*STRATEGIES, "all"], default=f.default, help=f.metadata["help"] +
                           "; 'all' trains every one")
        elif f.name == "dim":
            p.add_argument(flag, type=int, choices=(1, 2), default=f.default, help=f.metadata["help"])
        elif kind is bool:
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                           help=f.metadata["help"])
        else:
            p.add_argument(flag, type=kind, default=f.default, help=f.metadata["help"] + task_defaults_help(f.name))
    p.add_argument("--preset", choices=["paper"], help="the paper's algorithm as printed: " + ", ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in PAPER.items()) + " (flags given explicitly still win)")
    p.add_argument("--seeds", type=_positive_int, default=1, help="repeat over seeds seed, seed+1, ...")
    p.add_argument("--jobs", type=_positive_int, default=os.cpu_count() or 1,
                   help="worker processes for several runs (never more than the runs or the cores)")
    p.add_argument("--out", default="runs", help="folder in which the run folder is made")
    p.add_argument("--no-plot", action="store_true", help="write no PNG")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--eval", metavar="RUN_DIR", help="evaluate a trained run instead of training")
    p.add_argument("--eval-episodes", type=_positive_int, default=20, help="episodes for --eval")
    p.add_argument("--resume", metavar="RUN_DIR", help="finish an interrupted sweep, skipping its finished runs")
    return p


UNSET = object()  # the value of a flag that was not given, while parsing


def parse_flags(parser, argv):
    """(args, the set of flags given explicitly): argparse fills defaults only where a name is missing."""
    blank = argparse.Namespace(**{a.dest: UNSET for a in parser._actions if a.dest != "help"})
    args = parser.parse_args(argv, namespace=blank)
    given = {dest for dest, value in vars(args).items() if value is not UNSET}
    for a in parser._actions:
        if getattr(args, a.dest, None) is UNSET:
            setattr(args, a.dest, a.default)
    return args, given


def flag(dest):
    return "--" + dest.replace("_", "-")


USES_K = ("future", "episode", "random", "max-soft", "max-future", "future+max")


def check_modes(args, given):
    """UsageError for a flag that does nothing in the chosen mode (train, --eval or --resume)."""
    if args.eval and args.resume:
        raise UsageError("--eval and --resume are two different modes: give one")
    if args.eval:
        idle = sorted(given - {"eval", "eval_episodes", "seed", "no_plot", "quiet"})
        if idle:
            raise UsageError(f"{flag(idle[0])} does nothing with --eval, which uses the saved run's own config")
    elif args.resume:
        idle = sorted(given - {"resume", "jobs", "no_plot", "quiet"})
        if idle:
            raise UsageError(f"{flag(idle[0])} does nothing with --resume, which uses the sweep's saved plan")
    else:
        strategies = list(STRATEGIES) if args.strategy == "all" else [args.strategy]
        point_only = ("dim", "dt", "tolerance", "snapshot_every")  # the paper's task, its Q landscapes and Q*
        if args.env != "point" and given & set(point_only):
            raise UsageError(f"{flag(sorted(given & set(point_only))[0])} does nothing with --env {args.env}, "
                             "which has its own dynamics and goal radius")
        if "continuing" in given and not gymgoal.is_maze(args.env):
            where = "the paper's tasks" if args.env == "point" else f"--env {args.env}"
            raise UsageError(f"{flag('continuing')} does nothing with {where} (only maze envs have it)")
        if "eval_episodes" in given:
            raise UsageError("--eval-episodes does nothing without --eval")
        if "k" in given and not set(strategies) & set(USES_K):
            raise UsageError(f"--k does nothing with --strategy {args.strategy} (only {', '.join(USES_K)} use it)")
        if "alpha" in given and "max-soft" not in strategies:
            raise UsageError(f"--alpha does nothing with --strategy {args.strategy} (only max-soft uses it)")


def new_run_folder(out, name):
    """``out/name``, or ``out/name-2``, ... if that exists."""
    try:
        os.makedirs(out, exist_ok=True)
        path, i = os.path.join(out, name), 1
        while True:
            try:
                os.mkdir(path)
                return path
            except FileExistsError:
                i += 1
                path = os.path.join(out, f"{name}-{i}")
    except OSError as err:
        raise UsageError(f"--out {out}: cannot make a run folder there ({err.strerror or err})") from None


def workers_for(jobs, n_runs):
    """Worker processes for n_runs runs: never more than asked, than runs, or than cores."""
    return max(1, min(jobs, n_runs, os.cpu_count() or 1))


def plan_sweep(args, given):
    """The configs a training command asks for, checked (values, then memory) before any is built."""
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(Config)}
    if args.preset == "paper":
        fields.update({k: v for k, v in PAPER.items() if k not in given})
    strategies = list(STRATEGIES) if args.strategy == "all" else [args.strategy]
    try:
        firsts = [Config(**{**fields, "strategy": s}) for s in strategies]
    except ValueError as err:
        raise UsageError(str(err)) from None
    n_runs = len(strategies) * args.seeds
    try:
        env = make_env(firsts[0])  # for a Gymnasium env: are the extras installed, is the id known
        dims, steps = check_env(env), episode_limit(env, firsts[0].resolved())
    except ValueError as err:
        raise UsageError(str(err)) from None
    largest = max((memory_estimate(c, dims, steps) for c in firsts), key=lambda p: sum(p.values()))
    try:
        check_memory(largest, copies=workers_for(args.jobs, n_runs), extra=n_runs * history_bytes(firsts[0]))
    except ValueError as err:
        raise UsageError(str(err)) from None
    return [dataclasses.replace(c, seed=args.seed + i) for c in firsts for i in range(args.seeds)]


def load_plan(folder):
    """--resume: the configs that a sweep's plan.json lists."""
    path = os.path.join(folder, "plan.json")
    try:
        with open(path) as f:
            plan = json.load(f)
        return plan, [Config(**c) for c in plan["configs"]]
    except FileNotFoundError:
        raise UsageError(f"--resume {folder}: no plan.json there (not a run folder of maxher.py)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UsageError(f"--resume {folder}: {path} is not a readable plan ({err})") from None


def summary_table(groups):
    """Per strategy: median and range of episodes to the first 90% (both protocols) and to 90%
    sustained to the end (evaluation), and the final success."""
    width = max(len("strategy"), *map(len, groups))
    runs = {s: f"{len(h)} ({run_notes(h)})" if run_notes(h) else f"{len(h)}" for s, h in groups.items()}
    rw = max(4, *map(len, runs.values()))
    keys = ("episodes_to_90_eval", "episodes_to_sustained_90_eval", "episodes_to_90_train")
    heads = ("first 90% (eval) median [min-max]", "sustained 90% (eval)", "first 90% (last 10 train)")
    cols = [max(len(h), 24) for h in heads]
    lines = [f"{'strategy':{width}s} {'runs':>{rw}s}  " + "  ".join(f"{h:>{c}s}" for h, c in zip(heads, cols))
             + f"  {'final eval':>10s}  {'final train':>11s}"]
    for strategy, hists in groups.items():
        cells = []
        for key in keys:
            hits = [h[key] for h in hists if h[key] is not None]
            missed = len(hists) - len(hits)
            cell = (f"{np.median(hits):g} [{min(hits)}-{max(hits)}]" if hits else "never")
            cells.append(cell + (f", {missed} never" if hits and missed else ""))
        done = [h for h in hists if len(h["episode"])]
        fe = np.mean([np.mean(h["eval_success"][-10:]) for h in done]) if done else np.nan
        ft = np.mean([np.mean(h["train_success"][-10:]) for h in done]) if done else np.nan
        lines.append(f"{strategy:{width}s} {runs[strategy]:>{rw}s}  " + "  ".join(f"{x:>{c}s}" for x, c in zip(cells, cols))
                     + f"  {fe:10.2f}  {ft:11.2f}")
    return "\n".join(lines)


def find_trained_run(folder):
    """The folder holding actor.npz and config.json: ``folder`` itself or its only run."""
    if all(os.path.isfile(os.path.join(folder, name)) for name in ("config.json", "actor.npz")):
        return folder
    leaves = sorted(os.path.dirname(os.path.join(root, "config.json")) for root, _, files in
                    os.walk(folder) if "config.json" in files and "actor.npz" in files)
    if len(leaves) == 1:
        return leaves[0]
    if not leaves:
        raise FileNotFoundError(f"{folder} holds no trained run (no config.json with actor.npz)")
    raise FileNotFoundError(f"{folder} holds {len(leaves)} runs; pass one of them, e.g. {leaves[0]}")


def evaluate_run(folder, episodes, seed):
    """--eval: load a run's actor and critic, run noise-free episodes, plot them."""
    folder = find_trained_run(folder)
    with open(os.path.join(folder, "config.json")) as f:
        cfg = Config(**json.load(f)).resolved()
    env = make_env(cfg)
    dims = check_env(env)  # (obs_dim, act_dim, goal_dim)
    check_memory({"evaluation envs": episodes * 4096 + 8 * episode_limit(env, cfg) * episodes * 2 * dims[2]})
    agent = Agent(*dims, cfg, np.random.default_rng(0))
    for name, net in (("actor.npz", agent.actor), ("critic.npz", agent.critic)):
        net.load(os.path.join(folder, name))
    seeds = np.random.default_rng(seed).integers(2 ** 63, size=episodes)
    result = evaluate(agent.actor, [make_env(cfg) for _ in range(episodes)], seeds, record=True)
    result["walls"] = env.walls() if hasattr(env, "walls") else None
    return folder, cfg, result


def eval_main(args):
    """--eval RUN_DIR: a trained agent's success rate and return over noise-free episodes."""
    try:
        folder, cfg, result = evaluate_run(args.eval, args.eval_episodes, args.seed)
    except (OSError, ValueError, TypeError) as err:  # a missing, corrupt or mismatched file
        raise UsageError(f"--eval {args.eval}: {err}") from None
    print(f"{folder}: success rate {result['success'].mean():.2f} over {len(result['success'])} "
          f"noise-free episodes, average return {result['return'].mean():.1f}")
    if not args.no_plot:
        path = os.path.join(folder, "eval_trajectories.png")
        save_figure(plot_trajectories(result, cfg.dim if cfg.env == "point" else 2, result["walls"]), path)
        print(f"trajectories: {path}")
    return 0


def train_main(args, given):
    """Train what the flags ask for (or what --resume's plan lists), save as it goes, report."""
    if args.resume:
        folder = args.resume
        plan, configs = load_plan(folder)
    else:
        configs = plan_sweep(args, given)
        task = task_label(configs[0]).lower().replace("/", "-")
        tag = f"{time.strftime('%Y%m%d-%H%M%S')}_{task}_{args.strategy}_seed{args.seed}"
        folder = new_run_folder(args.out, tag + (f"x{args.seeds}" if args.seeds > 1 else ""))
        plan = {"dim": args.dim, "env": args.env, "strategy": args.strategy,
                "configs": [dataclasses.asdict(c) for c in configs]}
        atomic_write_text(os.path.join(folder, "plan.json"), _json_text(plan))
    kept = {i: h for i, cfg in enumerate(configs)
            if (h := finished_run(run_folder(folder, cfg.strategy, cfg.seed))) is not None}
    todo = [cfg for i, cfg in enumerate(configs) if i not in kept]
    show = not args.quiet
    in_place = sys.stderr.isatty()  # a terminal: one line updated in place; a log: every 10%
    start, end = ("\r", "") if in_place else ("", "\n")
    write_error = []

    def progress(episode, row):
        total = todo[0].resolved().episodes
        if show and (in_place or episode % max(1, total // 10) == 0):
            print(f"{start}{task_label(todo[0])} {todo[0].strategy} seed {todo[0].seed}:"
                  f" episode {episode}/{total}  eval success {row['eval_success']:.2f}"
                  f"  return {row['train_return']:7.1f}  eps {row['epsilon']:.3f}",
                  end=end, file=sys.stderr, flush=True)

    def run_done(n, hist):
        try:
            save_run(hist, run_folder(folder, hist["config"]["strategy"], hist["config"]["seed"]))
        except OSError as err:
            write_error.append(err)
        if show and len(todo) > 1:
            print(f"{start}runs saved: {len(kept) + n}/{len(configs)}", end=end, file=sys.stderr, flush=True)

    with stop_on_signals() as stop:
        def should_stop():
            return stop.is_set() or bool(write_error)

        if len(todo) == 1:
            run_done(1, train(todo[0], callback=progress, should_stop=should_stop))
        elif todo:
            run_many(todo, workers_for(args.jobs, len(todo)), on_done=run_done, should_stop=should_stop)
        if show and in_place:
            print(file=sys.stderr)
        if write_error:
            raise write_error[0]
        histories = [h for cfg in configs
                     if (h := load_saved(run_folder(folder, cfg.strategy, cfg.seed))) is not None]
        groups = by_strategy(histories)
        table = summary_table(groups) if groups else "no run finished an episode"
        atomic_write_text(os.path.join(folder, "summary.txt"), table + "\n")
        atomic_write_text(os.path.join(folder, "summary.json"), _json_text([summarize(h) for h in histories]))
        if not args.no_plot and groups and not stop.is_set():  # a stop must be quick: --resume draws it
            point = configs[0].env == "point"
            title = task_label(configs[0]) + (" task" if point else "")
            save_figure(plot_curves(groups, title, configs[0].dim if point else None), os.path.join(folder, "curves.png"))
        print(table)
        print(f"results: {folder}")
        for h in histories:
            if h["diverged"]:
                where = run_folder(folder, h["config"]["strategy"], h["config"]["seed"])
                print(f"maxher.py: {h['config']['strategy']} seed {h['config']['seed']} stopped: {h['diverged']}; "
                      f"its results so far are in {where}", file=sys.stderr)
        if stop.is_set():
            partial = sum(bool(h["interrupted"]) for h in histories)
            print(f"maxher.py: stopped by {signal.Signals(stop.signum).name}: {len(histories) - partial} of "
                  f"{len(configs)} runs finished and {partial} saved up to the last finished episode, in {folder}; "
                  f"to finish: python maxher.py --resume {folder}", file=sys.stderr)
            return 128 + stop.signum
        return 1 if any(h["diverged"] for h in histories) else 0


def load_saved(folder):
    """The history saved in ``folder`` (whole or interrupted), or None if nothing was saved there."""
    try:
        return load_history(folder)
    except (OSError, ValueError, KeyError):
        return None


def main(argv=None):
    parser = build_parser()
    args, given = parse_flags(parser, argv)
    import matplotlib

    matplotlib.use("Agg")
    try:
        check_modes(args, given)
        return eval_main(args) if args.eval else train_main(args, given)
    except UsageError as err:
        parser.error(str(err))
    except OSError as err:  # a file that could not be written (reads are UsageErrors): a full disk, say
        parser.error(f"cannot write {err.filename}: {err.strerror or err}")
    except KeyboardInterrupt:  # before training started: nothing to keep
        print("maxher.py: interrupted before any run started", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
