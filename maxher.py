"""DDPG + Hindsight Experience Replay with the paper's Max HER goal selection.

Algorithm 1 of "Efficient Goal Selection Method for Hindsight Experience Replay", in reading order (line: part):

      66  Config ............ the paper's hyperparameters, documented            Sec. IV, README
     169  Agent ............. actor mu(s, g), critic Q(s, a, g), targets         Sec. II-B, II-C (UVFA)
     227  ReplayBuffer ...... preallocated ring of (s, a, r, s', g, done)
     294  compute_loss_q .... Bellman target and critic loss                  Eq. (4), (5)
     303  compute_loss_pi ... deterministic policy gradient                   Eq. (6)
     326  optimise .......... one optimisation step and the soft update       Eq. (7)
     399  relabel_none ...... HER's strategies relabel_none, _final, _future, _episode, _random
     451  max_her_scores .... Max HER's delta(g^) for every candidate          Eq. (8)-(10)
     493  STRATEGIES ........ the one registry of goal strategies, relabel(ep, ctx) -> (t, goals)
     575  train ............. the episode loop of Algorithm 1, line by line
     667  Recorder .......... metrics by name, the paper's evaluation, Q-landscape snapshots
    1104  main .............. python maxher.py --dim 1 --strategy max: runs over seeds, table, CSV, figure

This file, nets.py and envs.py stand alone (NumPy, and matplotlib for figures).  The repository's tooling/ extends
them -- other tasks and its config (tooling/config.py), OpenAI baselines' recipe (tooling/recipe.py), strategies
beyond the paper (tooling/variants.py), run folders, --resume, Dask -- and this file's entry point hands the command
line to it when it is there.  Where the paper is wrong or silent, a comment says so and points to the README's
"Errata" and "Choices the paper leaves open".
"""

import os

if __name__ == "__main__":  # before NumPy is imported: one BLAS thread per process (tiny matrices, one run per core)
    for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_name, "1")
    import signal  # and Ctrl-C while the imports run is one line and 130, not a traceback (nothing is written yet)

    signal.signal(signal.SIGINT, lambda signum, frame: (os.write(2, b"maxher.py: interrupted before any run "
                                                                    b"started\n"), os._exit(130)))

import argparse
import collections
import dataclasses
import math
import multiprocessing
import signal
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from envs import PointGoalEnv, is_finite_number, is_integer, landscape_points, rollouts

from nets import MLP, Adam, atomic_write, atomic_write_text, soft_update


# ---- Config ------------------------------------------------------------------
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
    strategy: str = _field("max", "goal-selection strategy, a key of STRATEGIES")
    episodes: int = _field(None, "training episodes")
    seed: int = _field(0, "seed of every random number generator in the run")
    hidden: int = _field(None, "hidden units per layer of actor and critic (Sec. IV-A for the paper's tasks)")
    depth: int = _field(None, "hidden layers of actor and critic (Sec. IV-A: one)")
    dt: float = _field(0.1, "time step of s' = s + a dt (paper silent)")
    max_steps: int = _field(None, "steps before an episode is truncated (paper silent)")
    tolerance: float = _field(0.05, "goal reached within this distance (Sec. V)")
    gamma: float = _field(0.98, "discount factor (paper silent)")
    tau: float = _field(0.05, "soft-update rate of Eq. (7), tau << 1 (paper silent)")
    lr_actor: float = _field(1e-3, "Adam learning rate of the actor (paper silent)")
    lr_critic: float = _field(None, "Adam learning rate of the critic; large for the paper's Q in [-50, 100] (silent)")
    batch_size: int = _field(None, "minibatch size N of Alg. 1 (paper silent)")
    buffer_size: int = _field(200_000, "replay capacity, a ring that overwrites its oldest transition (paper silent)")
    k: int = _field(4, "relabelled goals per transition (HER paper's 4)")
    eps_start: float = _field(None, "initial exploration factor epsilon (Sec. IV-B)")
    eps_decay: float = _field(0.999, "epsilon <- max(eps_min, eps_decay * epsilon) (Sec. IV-B)")
    eps_min: float = _field(None, "floor of epsilon (Sec. IV-B for the paper's tasks)")
    eps_schedule: str = _field("step", "decay epsilon every 'step' or every 'episode' (README, erratum 4)")
    clip_target: bool = _field(True, "clip the Bellman target to Q's attainable range (target_bounds)")
    terminal_in_target: bool = _field(True, "no bootstrap past a reached goal (False: as printed, erratum 5)")
    max_her_critic: str = _field("target", "critic in Max HER's target: 'target' or 'online' (as printed, erratum 3)")
    printed_target_update: bool = _field(False, "Eq. (7)'s target update as printed, Q' <- Q (erratum 1)")
    n_eval: int = _field(10, "noise-free evaluation episodes at each evaluation (Sec. VI-A)")
    eval_every: int = _field(None, "training episodes between evaluations (Sec. VI-A: every episode)")
    snapshot_every: int = _field(10, "episodes between Q-landscape snapshots (Fig. 5, 6), also the first, last; 0: none")

    recipe = recorder = None  # what train() builds besides Alg. 1's own parts: none here (the repository's config
    # names OpenAI baselines' recipe where it asks for it, and its recorder: tooling/config.py)

    def __post_init__(self):
        check_config(self)  # plain ifs on every field; ValueError naming the field

    def defaults(self):
        """What ``None`` means for each field that may be None, in this config's task (TASK_DEFAULTS)."""
        return TASK_DEFAULTS[self.dim]

    def resolved(self):
        """The same config with every ``None`` replaced by its task's default."""
        return dataclasses.replace(self, **{k: v for k, v in self.defaults().items() if getattr(self, k) is None})

    def make_env(self):
        """The paper's task of this config (Sec. V)."""
        return PointGoalEnv(self.dim, dt=self.dt, max_steps=self.resolved().max_steps, tolerance=self.tolerance)


# The defaults that differ between the paper's two tasks, each None in Config (README, "Choices the paper leaves open").
TASK_DEFAULTS = {
    1: dict(episodes=100, hidden=4, depth=1, max_steps=100, lr_critic=3e-2, batch_size=64, eps_start=1.0,
            eps_min=0.05, eval_every=1),
    2: dict(episodes=300, hidden=20, depth=1, max_steps=100, lr_critic=3e-2, batch_size=64, eps_start=1.0,
            eps_min=0.05, eval_every=1),
}
KINDS = {bool: "True or False", int: "an integer", float: "a finite number", str: "a string"}
IS_KIND = {bool: lambda v: isinstance(v, bool), int: is_integer, float: is_finite_number, str: lambda v: isinstance(v, str)}


def require(*rules):
    """ValueError with the message of the first (holds, message) that does not hold."""
    for holds, message in rules:
        if not holds:
            raise ValueError(message)


def check_config(cfg):
    """ValueError naming the first field of ``cfg`` whose type or value is out of range."""
    require((is_integer(cfg.dim), f"dim must be an integer, got {cfg.dim!r}"),  # first: what the task is
            (cfg.dim in (1, 2), f"dim must be 1 or 2, got {cfg.dim!r}"))
    may_be_none = cfg.defaults()
    for f in dataclasses.fields(cfg):  # types first: booleans are booleans, counts are integers, nan is no number
        value = getattr(cfg, f.name)
        if not (value is None and f.name in may_be_none or IS_KIND[f.type](value)):
            raise ValueError(f"{f.name} must be {KINDS[f.type]}, got {value!r}")
        if isinstance(value, np.generic):  # a NumPy scalar: keep the Python number (JSON, repr)
            object.__setattr__(cfg, f.name, value.item())
        if f.name in TASK_DEFAULTS[1] and f.type is int and value is not None and value < 1:
            raise ValueError(f"{f.name} must be positive")
    require((cfg.strategy in STRATEGIES, f"strategy must be one of {', '.join(STRATEGIES)}, got {cfg.strategy!r}"),
            (isinstance(STRATEGIES.get(cfg.strategy), Strategy), f"STRATEGIES[{cfg.strategy!r}] must be a "
             f"Strategy(relabel, goals=..., ...), got {STRATEGIES.get(cfg.strategy)!r}"))
    value = {**may_be_none, **{k: getattr(cfg, k) for k in may_be_none if getattr(cfg, k) is not None}}
    require(
        (cfg.seed >= 0, f"seed must be non-negative, got {cfg.seed}"),
        (0 < cfg.gamma < 1, "gamma must lie in (0, 1)"),
        (0 < cfg.tau <= 1, "tau must lie in (0, 1]"),
        (cfg.lr_actor > 0 and (cfg.lr_critic is None or cfg.lr_critic > 0), "learning rates must be positive"),
        (cfg.buffer_size >= value["batch_size"], "buffer_size must be at least batch_size"),
        (cfg.k >= 1, "k must be positive"),
        (0 <= value["eps_min"] <= value["eps_start"] <= 1, "need 0 <= eps_min <= eps_start <= 1"),
        (0 < cfg.eps_decay <= 1, "eps_decay must lie in (0, 1]"),
        (cfg.eps_schedule in EPS_SCHEDULES, "eps_schedule must be 'step' or 'episode'"),
        (cfg.max_her_critic in ("target", "online"), "max_her_critic must be 'target' or 'online'"),
        (cfg.n_eval >= 0, "n_eval must be non-negative"),
        (cfg.snapshot_every >= 0, "snapshot_every must be non-negative"))
    PointGoalEnv(cfg.dim, dt=cfg.dt, tolerance=cfg.tolerance)  # checks dt and tolerance


# ---- Networks: actor mu(s, g | theta^mu) and critic Q(s, a, g | theta^Q) -----
# UVFA (Sec. II-C): one actor and one critic serve every goal, because the goal is part of their input.
class Agent:
    """Actor, critic, their target copies (Alg. 1, lines 1-2) and their optimisers."""

    def __init__(self, obs_dim, act_dim, goal_dim, cfg, rng):
        hidden = [cfg.hidden] * cfg.depth
        self.obs_dim, self.act_dim, self.goal_dim = obs_dim, act_dim, goal_dim
        self.actor = MLP([obs_dim + goal_dim, *hidden, act_dim], out_activation="tanh", rng=rng)
        self.critic = MLP([obs_dim + act_dim + goal_dim, *hidden, 1], rng=rng)
        self.copy_targets(cfg)

    def copy_targets(self, cfg):
        """Alg. 1, line 2: the targets as copies; the optimisers and gradient buffers (tooling/recipe.py calls it too)."""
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
    return actor.forward(np.concatenate([o, g], axis=1))  # Eq. (2)'s arg max_a Q(s, a, g), learnt as mu(s, g)


# ---- Replay buffer R ---------------------------------------------------------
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
        """A uniform minibatch of N transitions (with replacement): N slots drawn uniformly from the filled ones."""
        return self.rows(rng.integers(0, self.n, size=batch_size))  # sample a random minibatch of N transitions from R

    def rows(self, i):
        """The transitions in slots ``i``, as a Batch (x.take(i, axis=0) is x[i])."""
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


# ---- DDPG losses and the optimisation step, Eq. (4)-(7) ----------------------
def target_bounds(cfg, reward_range):
    """The attainable range of Q, which clips the Bellman target (README, choices): [r_min / (1 - gamma), r_max], as
    r_max is paid only on the terminal step (the paper's +100); unclipped without a reward range or clip_target.
    """
    if not cfg.clip_target or reward_range is None:
        return -np.inf, np.inf
    r_min, r_max = reward_range
    return min(r_min / (1 - cfg.gamma), r_min), r_max


def bellman_target(agent, r, o2, g, done, gamma, bounds, critic="target"):
    """y for a batch, with the target networks (Alg. 1).  A transition that reached its goal (done = 1) does not
    bootstrap (erratum 5); a time-limit cut-off is not terminal.  ``critic="online"``: theta^Q in Q's place (erratum 3).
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


def compute_loss_pi(agent, o, g, out=None):
    """Eq. (6): ascend J = 1/N sum Q(s, mu(s, g), g).  Returns -J and d(-J)/dtheta^mu (into ``out`` if given).

    dJ/dtheta^mu is dQ/da, the critic's *input* gradient, times da/dtheta^mu, the actor's backward pass.
    """
    a, actor_cache = policy(agent.actor, o, g)  # a = mu(s, g)     (N, act_dim)
    loss, da = minus_j(agent, o, a, g)
    grads, _ = agent.actor.backward(da, actor_cache, out=out)  # Eq. (6): grad_a Q times grad_theta mu
    return loss, grads


def minus_j(agent, o, a, g):
    """-J = -1/N sum Q(s, a, g) at the actions a (N, act_dim), and d(-J)/da, the critic's input gradient there."""
    q, critic_cache = q_value(agent.critic, o, a, g)
    dq = np.full((len(q), 1), -1.0 / len(q))  # d(-J)/dQ
    _, dx = agent.critic.backward(dq, critic_cache, param_grads=False)  # dx = d(-J)/d[s, a, g]: grad_a Q
    return -float(q.sum()) / len(q), dx[:, agent.obs_dim:agent.obs_dim + agent.act_dim]  # keep the action columns


class Diverged(RuntimeError):
    """A loss became non-finite: training cannot go on."""


def optimise(agent, batch, cfg, bounds, loss_pi=None, targets=None):
    """Alg. 1, "Perform one step of optimization" on a minibatch: critic, actor, targets.  Returns (critic loss, actor
    loss); Diverged if either is not finite.  ``loss_pi`` and ``targets(agent, cfg)``: Eq. (6) and Eq. (7) unless the
    caller passes others (OpenAI baselines' recipe: tooling/recipe.py).
    """
    with np.errstate(over="ignore", invalid="ignore"):  # a non-finite loss is reported below
        # The gradients go into the agent's two reused buffers (out=): the same numbers as fresh
        # arrays, about 10% of a training step faster (studies/benchmark.py, "gradient buffers").
        if not cfg.terminal_in_target:  # Alg. 1 as printed: every target bootstraps (README, erratum 5)
            batch = batch._replace(done=np.zeros_like(batch.done))
        loss_q, grads_q = compute_loss_q(agent, batch, cfg.gamma, bounds, out=agent.critic_grads)  # y_t; Eq. (4)
        agent.critic_opt.step(grads_q)  # update the critic by minimising L (Eq. 3's step, by gradient descent)
        loss_pi, grads_pi = (loss_pi or compute_loss_pi)(agent, batch.o, batch.g, out=agent.actor_grads)  # Eq. (6)
        agent.actor_opt.step(grads_pi)  # one step of gradient ascent on J
        (targets or update_targets)(agent, cfg)  # Eq. (7)
    if not (math.isfinite(loss_q) and math.isfinite(loss_pi)):
        raise Diverged(f"critic {loss_q}, actor {loss_pi}")
    return loss_q, loss_pi


def update_targets(agent, cfg):
    """Alg. 1, "update the target networks", Eq. (7)."""
    # Alg. 1 prints theta^Q' <- tau theta^Q + (1 - tau) theta^Q, a typo for (1 - tau) theta^Q' (README, erratum 1);
    # printed_target_update runs the line as printed: theta^Q' <- theta^Q, a soft update with tau = 1.
    soft_update(agent.critic_targ, agent.critic, 1.0 if cfg.printed_target_update else cfg.tau)  # Eq. (7): Q'
    soft_update(agent.actor_targ, agent.actor, cfg.tau)  # Eq. (7): mu'; update the target networks


def never():
    """A should_stop (or poll) that never stops."""
    return False


# ---- Episodes and hindsight relabelling --------------------------------------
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
    r_hat = env.compute_reward(ep.ag[t + 1], goals, {})  # r^_t for the new goal
    done_hat = env.compute_terminated(ep.ag[t + 1], goals, {}).astype(np.float64)  # reached the new goal: terminal
    return Batch(ep.obs[t], ep.actions[t], r_hat, ep.obs[t + 1], goals, done_hat)


@dataclass(kw_only=True)
class RelabelContext:
    """What a strategy may use besides the episode."""

    rng: np.random.Generator
    k: int  # goals per transition: Config.k
    agent: Agent = None  # Max HER scores goals with the critic
    env: object = None  # for compute_reward / compute_terminated
    gamma: float = None  # the discount in Max HER's target (Config.gamma)
    bounds: tuple = (-np.inf, np.inf)  # the clip of the Bellman target (target_bounds)
    seen: np.ndarray = None  # (M, goal_dim) goals achieved so far in training (random)
    terminal: bool = True  # Config.terminal_in_target: False scores with Alg. 1's printed target (erratum 5)
    critic: str = "target"  # the critic inside the scores' target: "target" (theta^Q') or "online" (erratum 3)
    poll: Callable = never  # raises Interrupted once the run is asked to stop: long scorings check it
    cfg: object = None  # the run's Config, for a registered strategy's own settings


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
    """delta_t^2 of Eq. (8) for transitions ``t`` of ``ep``, each with its own goal: (M,).  r^ and done^ are recomputed
    for each goal; ``terminal=False`` and ``critic="online"`` give the printed target (errata 5 and 3).
    """
    batch = relabelled_transitions(ep, t, goals, env)
    done = batch.done if terminal else np.zeros_like(batch.done)
    y = bellman_target(agent, batch.r, batch.o2, batch.g, done, gamma, bounds, critic)
    q, _ = q_value(agent.critic, batch.o, batch.a, batch.g)
    return (q - y) ** 2  # Eq. (8): delta = Q(s_t, a_t, g) - y_t, squared


MAX_HER_WHOLE = 2 ** 14  # (candidate, transition) pairs scored in one batch: the paper's T <= 128 episodes
MAX_HER_ROWS = 6144  # longer episodes in batches of at most this many pairs (studies/benchmark.py)


def max_her_rows(T):
    """Pairs per batch for an episode of T steps: all T x T if they fit MAX_HER_WHOLE, else MAX_HER_ROWS."""
    return T * T if T * T <= MAX_HER_WHOLE else MAX_HER_ROWS


def max_her_scores(ep, agent, env, gamma, bounds, terminal=True, critic="target", rows=None, poll=never):
    """Max HER (Alg. 1, bottom; Eq. 9-10).  Returns (g_new, delta for every candidate).

    The candidates are every state the episode reached, g^ = ag[i], i = 1..T; for each, every transition's r^_t and
    done^_t are recomputed and

        delta(g^) = sum_t ( Q(s_t, a_t, g^) - (r^_t + gamma Q'(s_{t+1}, mu'(s_{t+1}, g^), g^)) )^2

    with the *target* networks in the target, as in Alg. 1's training target (the paper prints theta^Q: erratum 3).
    The T x T pairs go through the networks in batches of about ``rows`` pairs (max_her_rows): one for T = 100,
    several for longer episodes, the same deltas to rounding with bounded memory.
    """
    T = ep.T
    cand = ep.ag[1:]  # (T, goal_dim) candidate goals: for g^ in E, every state the episode reached
    delta = np.empty(T)
    per = max(1, (rows or max_her_rows(T)) // T)  # candidates per batch
    for c in range(0, T, per):
        poll()  # a stop reaches a long episode's scoring between its batches
        block = cand[c:c + per]  # (n, goal_dim)
        t = np.tile(np.arange(T), len(block))  # row i*T + t pairs candidate c+i with transition t   (n*T,)
        g = np.repeat(block, T, axis=0)  # (n*T, goal_dim)
        errors = squared_bellman_errors(ep, t, g, agent, env, gamma, bounds, terminal, critic)  # (n*T,)
        delta[c:c + len(block)] = errors.reshape(len(block), T).sum(axis=1)  # Eq. (9)-(10)
    return cand[np.argmax(delta)], delta  # g_new: the candidate of largest delta (ties: the earliest)


def relabel_max(ep, ctx):
    """Max HER: the whole episode replayed with the candidate of largest delta."""
    g_new, _ = max_her_scores(ep, ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic, poll=ctx.poll)
    return np.arange(ep.T), np.repeat(g_new[None], ep.T, axis=0)


@dataclass(frozen=True)
class Strategy:
    """A registry entry: the relabel function and everything the rest of the code needs to know about it."""

    relabel: Callable  # relabel(ep, ctx) -> (t, goals)
    goals: Callable  # goals(k): relabelled goals per transition (for a memory estimate)
    uses_k: bool = False  # reads ctx.k (the repository's command line refuses --k otherwise)
    scored_pairs: Callable = None  # scored_pairs(T, k): (transition, goal) pairs the critic scores at once, or None


STRATEGIES = {  # the paper's and HER's; the repository registers more (tooling/variants.py)
    "none": Strategy(relabel_none, goals=lambda k: 0),
    "final": Strategy(relabel_final, goals=lambda k: 1),
    "future": Strategy(relabel_future, goals=lambda k: k, uses_k=True),
    "episode": Strategy(relabel_episode, goals=lambda k: k, uses_k=True),
    "random": Strategy(relabel_random, goals=lambda k: k, uses_k=True),
    "max": Strategy(relabel_max, goals=lambda k: 1,
                    scored_pairs=lambda T, k: T * min(T, max(1, max_her_rows(T) // T))),  # max_her_scores' batches
}


# ---- Exploration, Sec. IV-B --------------------------------------------------
class EpsilonGreedy:
    """With probability eps a uniform random action, else mu(s, g) (Sec. IV-B).  eps <- max(eps_min, eps_decay * eps)
    after every step or every episode (cfg.eps_schedule; erratum 4).  Random actions come from the run's own Generator.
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
            self.eps = max(self.cfg.eps_min, self.eps * self.cfg.eps_decay)  # decay exploration factor


# ---- Training: Algorithm 1 ---------------------------------------------------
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
        """E as an Episode of arrays (float64, whatever the env's dtype)."""
        return Episode(*(np.array(x, dtype=np.float64) for x in (self.obs, self.ag, self.actions, self.goal)))


class Interrupted(Exception):
    """Training was asked to stop (Ctrl-C or SIGTERM): the unfinished episode is dropped."""


# What train() holds from one episode to the next: all a checkpoint needs to go on bit for bit (env: the training
# env, whose Generator env.np_random draws the next episode).
RunState = collections.namedtuple("RunState", "cfg agent buffer archive explore rng log env recipe")


def train(cfg, env_factory=None, callback=None, should_stop=never, recorder=None, checkpoint=None, recipe=None):
    """Train one agent by Algorithm 1; returns the history (a dict of arrays, docs/reference.md).

    ``env_factory()``: a goal env (default: cfg.make_env, the paper's task).  ``callback(episode, row)`` after every
    episode.  ``should_stop()``: once true, the unfinished episode is dropped and the history marked "interrupted".
    ``recorder(cfg, env, eval_envs, eval_rng)``: default cfg.recorder or Recorder.  The repository's seams:
    ``checkpoint`` (tooling/checkpoint.py) is restored first and saved after every episode; ``recipe(cfg, agent,
    buffer, explore, env, rng, bounds, poll)`` (default cfg.recipe; tooling/recipe.py) takes over the agent, the
    exploration, the optimisation steps and the storing of relabelled transitions at their lines below.
    """
    if not isinstance(cfg, Config):
        raise ValueError(f"train() takes a Config, got {cfg!r}")
    cfg = cfg.resolved()
    rng = RunGenerators.from_seed(cfg.seed)
    make = env_factory or cfg.make_env
    env = make()
    obs_dim, goal_dim = env.observation_space["observation"].shape[0], env.observation_space["desired_goal"].shape[0]
    act_dim = env.action_space.shape[0]
    relabel = STRATEGIES[cfg.strategy].relabel
    bounds = target_bounds(cfg, getattr(env, "reward_range", None))
    def poll():  # after every env step, in Max HER's scoring and in the evaluation episodes: a stop ends the run there
        if should_stop():
            raise Interrupted
    agent = Agent(obs_dim, act_dim, goal_dim, cfg, rng.init)  # lines 1-2: Q, mu at random; Q' <- Q, mu' <- mu
    buffer = ReplayBuffer(obs_dim, act_dim, goal_dim, cfg.buffer_size)  # line 3: initialise replay buffer R
    explore = EpsilonGreedy(cfg, env.action_space, rng.explore)
    recipe = recipe or cfg.recipe
    if recipe is not None:  # not the paper: OpenAI baselines' recipe, at the lines marked "recipe" below
        recipe = recipe(cfg, agent, buffer, explore, env, rng.replay, bounds, poll)
        agent, explore = recipe.agent, recipe.explore
    archive = GoalArchive(goal_dim, cfg.buffer_size)  # every achieved goal so far, for `random`
    log = (recorder or cfg.recorder or Recorder)(cfg, env, [make() for _ in range(cfg.n_eval)], rng.eval)
    log.poll = poll  # a stop reaches the evaluation episodes too
    env_seed = int(rng.env.integers(2 ** 63))
    state = RunState(cfg, agent, buffer, archive, explore, rng, log, env, recipe)
    first = checkpoint.restore(state) + 1 if checkpoint else 1  # 1, or the episode after the checkpoint's
    try:
        for m in range(first, cfg.episodes + 1):  # for episode = 1, M
            E = EpisodeRecorder(env.reset(seed=env_seed if m == 1 else None)[0])  # E = []; reset: s_t, g
            o, g = E.obs[0], E.goal
            while not E.over:  # for t = 1, T
                a = explore.action(agent, o, g)  # select a_t by the exploration factor and the actor
                obs, r, terminated, truncated, info = env.step(a)  # execute a_t, observe r_t and s_{t+1}
                buffer.add(Batch.one(o, a, r, obs["observation"], g, terminated))  # store (s_t,a_t,r_t,s_t+1,g) in R
                E.add(a, obs, r, terminated, truncated, info)  # add (s_t, a_t, s_{t+1}) to E
                poll()
                if recipe is not None:  # recipe: its optimisation steps (none while it learns after episodes)
                    E.losses += recipe.after_step()
                elif buffer.n >= cfg.batch_size:  # once R holds a minibatch:
                    batch = buffer.sample(cfg.batch_size, rng.replay)  # sample a random minibatch of N transitions
                    E.losses.append(optimise(agent, batch, cfg, bounds))  # perform one step of optimisation
                explore.decay("step")  # decay the exploration factor, if per step (the default; erratum 4)
                o = obs["observation"]
            episode = E.episode()
            archive.add(episode.ag[1:])
            ctx = RelabelContext(rng=rng.relabel, k=cfg.k, agent=agent, env=env, gamma=cfg.gamma, bounds=bounds,
                                 seen=archive.seen(), terminal=cfg.terminal_in_target, critic=cfg.max_her_critic,
                                 poll=poll, cfg=cfg)  # what the strategy may read
            t, goals = relabel(episode, ctx)  # the strategy's new goals (Max HER: g_new = arg max delta, Eq. 9-10)
            new = relabelled_transitions(episode, t, goals, env)  # compute r^_t (and done^_t) for the new goals
            if recipe is not None:  # recipe: it stores them (or marks the episode's slots), then its updates
                E.losses += recipe.after_episode(episode, new)
            else:
                buffer.add(new)  # store the new transitions (s_t, a_t, r^_t, s_{t+1}, g_new) in R
            explore.decay("episode")  # decay the exploration factor, if per episode (--eps-schedule episode)
            row = log.record(m, E, episode, new, agent, explore.eps)  # metrics, evaluation, Q snapshots
            if checkpoint:
                checkpoint.save(state, m)
            if callback is not None:
                callback(m, row)
    except Diverged as err:
        log.diverged = log.failed = f"non-finite loss at episode {m}, step {len(E.actions)} ({err})"
    except Interrupted:
        log.interrupted = True
    return log.history(agent)


# ---- What train() records besides learning: metrics, the paper's evaluation, Q-landscape snapshots ----
# A critic whose mean squared Bellman error stays above (DIVERGED_SPAN x the width of Q's attainable
# range)^2 for DIVERGED_EPISODES episodes has diverged, though its numbers are finite (the paper's
# algorithm as printed: |Q| near 1e8).  A run that reached 0.9 evaluation success and ends below
# COLLAPSED_BELOW has collapsed (studies/README.md, "Why 1D runs collapse").
DIVERGED_SPAN, DIVERGED_EPISODES, COLLAPSED_BELOW = 100.0, 5, 0.6

METRICS = ("train_return", "train_success", "train_length", "epsilon", "critic_loss",
           "actor_loss", "eval_success", "eval_return", "relabel_success", "relabel_time",
           "relabel_distance", "relabel_spread", "wall_time", "eval_success_any", "eval_success_last")
# eval_success is the task's own measure, env.success_at: "any" (the goal reached at some step: the paper's tasks,
# PointMaze) or "last" (info["is_success"] at the last step: Fetch, as OpenAI baselines and Stable-Baselines3 report).
EVALUATED = ("eval_success", "eval_return", "eval_success_any", "eval_success_last")


class Recorder:
    """train()'s recording hook: per-episode metrics by name (METRICS), the paper's evaluation, Q-landscape snapshots.
    A replacement (``train(cfg, recorder=...)``; the repository's is tooling/record.py's) is built the same way and has
    the same attributes."""

    record_paths = False  # whether evaluations at snapshots keep their episodes' paths (for a subclass that reads them)

    def __init__(self, cfg, env, eval_envs, eval_rng):
        self.cfg, self.env, self.eval_envs, self.eval_rng = cfg, env, eval_envs, eval_rng
        self.success_at = getattr(env, "success_at", "any")  # the task's measure of eval_success (METRICS)
        require((self.success_at in ("any", "last"), f"env.success_at must be 'any' or 'last', got {self.success_at!r}"))
        self.rows = {m: [] for m in METRICS}
        self.snapshots = {"episode": [], "q": [], "axes": None}
        self.diverged = self.failed = None  # failed: why the run could not complete (a non-finite loss)
        self.poll = never  # train() sets its Schedule.poll: a stop reaches the evaluation episodes
        self.interrupted = False
        self.above = 0  # consecutive episodes with the critic loss beyond what Q's range allows
        reward_range = getattr(env, "reward_range", None)  # None: no range to judge by, no limit
        lo, hi = (0, np.inf) if reward_range is None else target_bounds(dataclasses.replace(cfg, clip_target=True),
                                                                         reward_range)
        self.loss_limit = (DIVERGED_SPAN * (hi - lo)) ** 2
        self.start = time.perf_counter()

    def record(self, episode, E, ep, relabelled, agent, eps):
        """Record episode ``episode`` (1-based); returns its row of metrics."""
        row = {"train_return": E.ret, "train_success": E.success, "train_length": ep.T, "epsilon": eps}
        row["critic_loss"], row["actor_loss"] = np.mean(E.losses, axis=0) if E.losses else (np.nan, np.nan)
        every = self.cfg.snapshot_every
        snapshot = every and (episode % every == 0 or episode in (1, self.cfg.episodes))
        row.update(dict.fromkeys(EVALUATED, np.nan))
        ev = None
        if self.eval_envs and evaluation_due(episode, self.cfg.eval_every, self.cfg.episodes):
            ev = self.evaluate(agent, self.eval_rng.integers(2 ** 63, size=len(self.eval_envs)),
                               record=snapshot and self.record_paths)
            row["eval_success_any"], row["eval_success_last"] = ev["success"].mean(), ev["final"].mean()
            row["eval_success"], row["eval_return"] = row[f"eval_success_{self.success_at}"], ev["return"].mean()
        elif self.eval_envs:  # between evaluations: the latest one
            row.update({m: self.rows[m][-1] for m in EVALUATED})
        (row["relabel_success"], row["relabel_time"], row["relabel_distance"],
         row["relabel_spread"]) = relabel_stats(ep, relabelled.g, relabelled.done)
        row["wall_time"] = time.perf_counter() - self.start
        self.watch_divergence(episode, row["critic_loss"])
        for m in METRICS:
            self.rows[m].append(row[m])
        if snapshot:
            self.snapshot(episode, agent, ev)
        return row

    def evaluate(self, agent, seeds, record):
        """The paper's evaluation of the current actor: one noise-free episode in each evaluation env."""
        return evaluate(agent.actor, self.eval_envs, seeds, record, poll=self.poll)

    def snapshot(self, episode, agent, ev):
        """Keep Q over the landscape grid (Fig. 5, 6) after ``episode``; whether there is one for this env."""
        land = q_landscape(agent.critic, self.env)
        if land is not None:
            self.snapshots["episode"].append(episode)
            self.snapshots["q"].append(land[0])
            self.snapshots["axes"] = land[1:]
        return land is not None

    def watch_divergence(self, episode, critic_loss):
        """Mark the run diverged once its critic loss has stayed beyond loss_limit for DIVERGED_EPISODES."""
        self.above = self.above + 1 if critic_loss > self.loss_limit else 0
        if self.above == DIVERGED_EPISODES and self.diverged is None:
            self.diverged = (f"the critic diverged though its numbers stay finite: its loss has been above "
                             f"{self.loss_limit:.3g}, a Bellman error {DIVERGED_SPAN:g} times the width of Q's "
                             f"attainable range, since episode {episode - DIVERGED_EPISODES + 1}")

    def history(self, agent):
        """The history dict of the run: every metric as an array, plus summaries and the agent."""
        out = {"config": dataclasses.asdict(self.cfg), "diverged": self.diverged, "failed": self.failed,
               "interrupted": self.interrupted}
        for m in METRICS:
            out[m] = np.array(self.rows[m], dtype=np.float64)
        out["episode"] = np.arange(1, len(out["train_return"]) + 1)
        out["train_success_last10"] = trailing_mean(out["train_success"])
        out["train_return_last10"] = trailing_mean(out["train_return"])
        out["episodes_to_90_eval"] = first_reach(out["eval_success"])
        out["episodes_to_90_train"] = first_reach(out["train_success_last10"])
        out["episodes_to_sustained_90_eval"] = sustained_from(out["eval_success"])
        completed = not (self.interrupted or self.failed)  # a run cut short has no end to judge
        out["collapsed"] = collapse(out["eval_success"], out["episodes_to_90_eval"], self.cfg.defaults()["episodes"]) \
            if completed else None
        out["q_snapshots"] = {"episode": np.array(self.snapshots["episode"]),
                              "q": np.array(self.snapshots["q"]), "axes": self.snapshots["axes"]}
        out["agent"] = agent
        return out


def evaluation_due(episode, eval_every, episodes):
    """Whether train() evaluates after episode ``episode`` (1-based): the first, every eval_every-th, the last."""
    return (episode - 1) % eval_every == 0 or episode == episodes


def collapse(eval_success, reached, task_episodes):
    """'reached 0.9 ... ended at 0.29' if a run that reached 0.9 evaluation success ends (its last 10 episodes) below
    COLLAPSED_BELOW, else None.  Judged only for a run of at least half its task's default length and 10 episodes
    past its first 90%, so that the end it is judged by is not the episodes that reached it."""
    if reached is None or len(eval_success) < max(reached + 10, task_episodes // 2):
        return None
    final = float(np.mean(eval_success[-10:]))
    return f"it reached 0.9 evaluation success at episode {reached} but ended at {final:.2f}" \
        if final < COLLAPSED_BELOW else None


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


def bootstrap_ci(x, stat, rng, n_boot=10_000, level=0.95):
    """Percentile bootstrap confidence interval of stat(x) over runs: stat of n_boot resamples of x (with
    replacement), and the (1 - level) / 2 and (1 + level) / 2 percentiles of those: (low, high)."""
    return _percentiles(_bootstrap(x, stat, rng, n_boot), level)


def bootstrap_diff_ci(x, y, stat, rng, n_boot=10_000, level=0.95, paired=False):
    """Percentile bootstrap CI of stat(x) - stat(y): each group resampled on its own (x first, then y), or, if
    ``paired`` (x[i] and y[i] share seed i), both at the same resampled indices, so a seed's own luck cancels."""
    if not paired:
        return _percentiles(_bootstrap(x, stat, rng, n_boot) - _bootstrap(y, stat, rng, n_boot), level)
    require((len(x) == len(y), f"paired groups need one run per seed in each: x has {len(x)} runs, y {len(y)}"))
    diff = lambda runs, axis: stat(runs[..., 0], axis=axis) - stat(runs[..., 1], axis=axis)  # noqa: E731
    return _percentiles(_bootstrap(np.stack([x, y], axis=-1), diff, rng, n_boot), level)  # rows: (x[i], y[i])


def _bootstrap(x, stat, rng, n_boot):
    """stat of n_boot resamples (with replacement) of x: (n_boot,)."""
    x = np.asarray(x, dtype=np.float64)
    return stat(x[rng.integers(0, len(x), size=(n_boot, len(x)))], axis=1)


def _percentiles(values, level):
    tail = 100 * (1 - level) / 2
    return tuple(float(v) for v in np.percentile(values, [tail, 100 - tail]))


def relabel_stats(ep, goals, done):
    """What the relabelling added: (fraction of successful transitions, mean j / T of goals ag[j] (NaN if from
    elsewhere), mean distance to the episode's true goal, spread: RMS distance from their mean); NaNs if nothing.
    """
    if len(goals) == 0:
        return np.nan, np.nan, np.nan, np.nan
    match = np.all(goals[:, None, :] == ep.ag[None, 1:, :], axis=2)  # (M, T): goal == ag[j]
    j = np.where(match.any(axis=1), match.argmax(axis=1) + 1.0, np.nan)
    when = float(np.nanmean(j)) / ep.T if np.isfinite(j).any() else np.nan
    distance = np.sqrt(np.sum((goals - ep.goal) ** 2, axis=1))
    spread = np.sqrt(np.mean(np.sum((goals - goals.mean(axis=0)) ** 2, axis=1)))
    return float(np.mean(done)), when, float(np.mean(distance)), float(spread)


def evaluate(actor, envs, seeds, record=False, poll=never):
    """envs.rollouts of the actor's policy mu(s, g): one noise-free episode in each env of the paper's task (Sec.
    VI-A).  The repository's tooling/gymgoal.py runs any goal env."""
    return rollouts(lambda o, g: policy(actor, o, g)[0], envs, seeds, record, poll)


def q_landscape(critic, env, n=41):
    """Fig. 5 / Fig. 6: Q over envs.landscape_points' grid, as (grid (rows, cols), column axis, row axis), or None."""
    points = landscape_points(env, n)
    if points is None:
        return None
    o, a, g, xs, ys = points
    q, _ = q_value(critic, o, a, g)
    return q.reshape(n, n), xs, ys


# ---- The command line: python maxher.py --dim 1 --strategy max ---------------
# One colour per strategy in every figure of the project (notebook, READMEs, studies), from Okabe and Ito's palette
# for colour-blind readers: max, future and episode are blue, orange and reddish purple.  Others take the cycle.
COLOURS = {"none": "#999999", "final": "#009E73", "future": "#E69F00", "episode": "#CC79A7", "random": "#D55E00",
           "max": "#0072B2"}  # (tooling/variants.py adds its strategies')
# And one dash pattern: where two strategies' curves lie on each other (at success 1.0), the dashed one, drawn on top,
# lets the solid one show through its gaps.
DASHES = {"none": (0, (1, 1.5)), "final": (0, (6, 2)), "future": (0, (3, 1.5)), "episode": (0, (6, 1.5, 1, 1.5)),
          "random": (0, (1, 1)), "max": "-"}
PANELS = (("eval_success", "success rate, 10 noise-free evaluation episodes", "success rate", 1, 1),
          ("eval_return", "average return, 10 evaluation episodes", "return", 2, 1),
          ("train_success_last10", "success rate, last 10 training episodes", "success rate", 3, 2),
          ("train_return_last10", "average return, last 10 training episodes", "return", 4, 2))
# (history key, title, y label, the paper's figure number, the task that figure is of): the paper
# shows the evaluation measure only for 1D (Fig. 1-2) and the training measure only for 2D (Fig. 3-4).
# The repository's flags (tooling/config.py's fields, tooling/cli.py's modes): here, each is one line that says so.
REPOSITORY_FLAGS = ("env", "continuing", "alpha", "action_l2", "action_noise", "normalise", "norm_clip", "updates",
                    "target_update", "replay_k", "dtype", "ground_truth", "preset", "dask", "quiet", "strict", "eval",
                    "eval_episodes", "checkpoint_every", "resume")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)  # each stops a command, keeping what finished


def task_defaults_help(name, tasks):
    """'; None: 100 for dim 1, 300 for dim 2' for a field that may be None; ``tasks``: {where: defaults}."""
    if name not in next(iter(tasks.values())):
        return ""
    shown = lambda v: "its own" if v is None else ("on" if v else "off") if isinstance(v, bool) else (  # noqa: E731
        v if isinstance(v, str) else format(v, "g"))
    return "; None: " + ", ".join(f"{shown(d[name])} for {where}" for where, d in tasks.items())


def count_type(least):
    """An argparse type: an integer of at least ``least``, else a one-line error."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < least:
            raise argparse.ArgumentTypeError(f"expected a {'positive' if least else 'non-negative'} integer, "
                                             f"got {text!r}")
        return value
    return parse


def config_flags(parser, config=Config, tasks=None, off_at_zero=()):
    """One flag per field of ``config`` (Config, or the repository's), from its type, default and help.  ``tasks``:
    {where: defaults} for the help (default: the paper's two tasks); ``off_at_zero``: counts for which 0 is "not used".
    """
    tasks = tasks or {f"dim {d}": defaults for d, defaults in TASK_DEFAULTS.items()}
    for f in dataclasses.fields(config):
        flag, help = "--" + f.name.replace("_", "-"), f.metadata["help"] + task_defaults_help(f.name, tasks)
        kind = f.type  # counts that None may leave open are positive, or non-negative where 0 means "not used"
        if f.name in next(iter(tasks.values())) and f.type is int:
            kind = count_type(0 if f.name in off_at_zero else 1)
        choices = {"eps_schedule": EPS_SCHEDULES, "strategy": [*STRATEGIES, "all"], "dim": (1, 2)}.get(f.name)
        if f.name == "strategy":
            help += "; 'all' trains every one"
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help)
        else:
            parser.add_argument(flag, type=int if f.name == "dim" else kind, choices=choices, default=f.default, help=help)


class Parser(argparse.ArgumentParser):
    def error(self, message):
        """One line, exit status 2: ``maxher.py: error: ...`` (no usage block, no traceback)."""
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def by_strategy(histories):
    """Group histories into {strategy: [history, ...]} in registry order."""
    groups = {}
    for h in histories:
        groups.setdefault(h["config"]["strategy"], []).append(h)
    return {s: groups[s] for s in STRATEGIES if s in groups}


def run_notes(hists):
    """'' or '1 diverged, 2 interrupted' for a group of runs."""
    counts = (("diverged", sum(bool(h["diverged"]) for h in hists)),
              ("collapsed", sum(bool(h.get("collapsed")) for h in hists)),
              ("interrupted", sum(bool(h["interrupted"]) for h in hists)))
    return ", ".join(f"{n} {what}" for what, n in counts if n)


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


def plot_curves(groups, title="", dim=None):
    """Fig. 1-4 for {strategy: [history, ...]}: mean over seeds, band +-1 std (within the data's range).  Shorter runs
    (diverged, interrupted) are padded with NaN, so each episode's mean is over the runs that got there.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, (key, label, ylabel, figure, paper_dim) in zip(axes.ravel(), PANELS):
        tag = f" (the paper's Fig. {figure})" if dim == paper_dim else " (not in the paper for this task)"
        for order, (strategy, hists) in enumerate(groups.items()):
            n = max(len(h[key]) for h in hists)
            if n == 0:
                continue
            ys = np.full((len(hists), n), np.nan)
            for row, h in zip(ys, hists):
                row[:len(h[key])] = h[key]
            with np.errstate(all="ignore"), warnings.catch_warnings():  # all-NaN columns (before a full window)
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)
                lo, hi = np.nanmin(ys), np.nanmax(ys)  # keep the band within the values the seeds took
            notes = run_notes(hists)
            line, = ax.plot(np.arange(1, n + 1), mean, color=COLOURS.get(strategy), ls=DASHES.get(strategy, "-"),
                            lw=1.8, zorder=3 + len(groups) - order,  # the first on top: dashed over solid
                            label=f"{strategy} ({len(hists)} seeds{', ' + notes if notes else ''})")
            ax.fill_between(np.arange(1, n + 1), np.clip(mean - std, lo, hi), np.clip(mean + std, lo, hi),
                            color=line.get_color(), alpha=0.1, lw=0)  # light: overlapping bands stay apart
            for h in hists:
                if h["diverged"] and len(h[key]):
                    ax.plot(len(h[key]), h[key][-1], "x", color=line.get_color(), ms=8)
        ax.set_title(label + (tag if dim else ""), fontsize=10)
        ax.set(ylabel=ylabel)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("training episode")
    marked = any(h["diverged"] for hists in groups.values() for h in hists)
    fig.suptitle(title + "  (line: mean over seeds; band: +-1 std" + ("; x: a run that diverged)" if marked else ")"),
                 fontsize=11)
    return legend_below(fig, axes[0, 0])


def legend_below(fig, ax, per_row=4):
    """One legend for every panel of ``fig``, from ``ax``'s lines, below the panels (off the data); then the layout."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(len(handles), per_row), fontsize=10, frameon=False)
    fig.tight_layout(rect=(0, 0.045 * -(-len(handles) // per_row), 1, 1))  # room for the legend's rows
    return fig


def save_figure(fig, path):
    """Write a matplotlib figure as PNG, atomically."""
    import matplotlib.pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))
    plt.close(fig)


def metrics_csv(hist, columns=("episode", *METRICS)):
    """One run's per-episode metrics as CSV text: a row per episode, a column per metric (10 significant digits)."""
    rows = [",".join(columns)] + [",".join(f"{v:.10g}" for v in row) for row in zip(*(hist[c] for c in columns))]
    return "\n".join(rows) + "\n"


def train_stoppable(cfg):
    """train(cfg), stopped by SIGINT, SIGTERM or SIGHUP at its last finished episode (a task of run_seeds' workers)."""
    stop = []
    for s in STOP_SIGNALS:
        signal.signal(s, lambda signum, frame: stop.append(signum))
    return train(cfg, should_stop=lambda: bool(stop))


def die_with_parent():
    """Linux: a worker process is killed when its parent dies, so that no orphan outlives a killed command."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def start_worker():
    """A worker of run_seeds: it dies with its parent, and between tasks outlives the stop signals (the stop is
    for its task, train_stoppable)."""
    die_with_parent()
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)


def started_since(before):
    """The child processes started since ``before`` (a set of multiprocessing.active_children()): a pool's workers."""
    return [p for p in multiprocessing.active_children() if p not in before]


def usable_cpus():
    """The CPUs this process may run on (its affinity: `taskset -c 0` gives 1), else the machine's count."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def workers_for(jobs, n_runs):
    """Worker processes for n_runs runs: never more than asked, than runs, or than usable CPUs."""
    return max(1, min(jobs, n_runs, usable_cpus()))


def run_seeds(configs, jobs=2, on_done=lambda hist: None, should_stop=never):
    """Train every config in at most ``jobs`` worker processes (never more than runs or usable CPUs); the histories
    in input order, the same numbers for any ``jobs``.  Once ``should_stop()``, no run starts and the running ones
    stop at their last finished episode.  A dead worker raises BrokenProcessPool, after on_done of every run that
    finished; the pool's other workers are killed."""
    workers, histories = workers_for(jobs, len(configs)), {}
    if workers == 1:
        for i, cfg in enumerate(configs):
            if not should_stop():
                histories[i] = train(cfg, should_stop=should_stop)
                on_done(histories[i])
        return [histories[i] for i in sorted(histories)]
    import concurrent.futures

    others = set(multiprocessing.active_children())  # child processes from before the pool: never signalled here
    with concurrent.futures.ProcessPoolExecutor(workers, initializer=start_worker) as pool:
        pending, stopping = {pool.submit(train_stoppable, cfg): i for i, cfg in enumerate(configs)}, False
        try:
            while pending:
                done, _ = concurrent.futures.wait(pending, timeout=0.2, return_when="FIRST_COMPLETED")
                for future in sorted(done, key=lambda f: f.exception() is not None):  # the finished runs first
                    histories[pending.pop(future)] = future.result()  # a dead worker: BrokenProcessPool
                    on_done(future.result())
                if should_stop() and not stopping:  # queued runs never start; running ones get SIGTERM
                    stopping = True
                    pending = {f: i for f, i in pending.items() if not f.cancel()}
                    for worker in started_since(others):
                        worker.terminate()
        except BaseException:  # a broken pool returns no more results: kill its workers, whom its SIGTERM does not
            for worker in started_since(others):  # stop (start_worker), or its exit waits for them for
                worker.kill()  # ever
            raise
    return [histories[i] for i in sorted(histories)]


def main(argv=None):
    """The six files' command line (python maxher.py where tooling/ is absent): runs over seeds in parallel, the
    table, each run's CSV and the PNG.
    Exit 0 when every run completed (a collapse is a warning), 1 when one could not, 128 + the signal when stopped
    (what finished is kept), 2 for a bad flag or a failed write (a full disk: the runs stop; one line names the file).
    """
    p = Parser(prog="maxher.py", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
               description="DDPG + HER with Max HER goal selection on the paper's 1D and 2D tasks.  This is the "
               "command line of the six design files alone; the flags of other envs, the recipe, the variants and "
               "the ground truth, and the modes (run folders, --resume, --eval, --dask) need the repository's tooling/.")
    config_flags(p)
    p.add_argument("--seeds", type=count_type(1), default=1, help="repeat over seeds seed, seed+1, ...")
    p.add_argument("--jobs", type=count_type(1), default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--out", default="runs", help="folder in which the run's folder is made")
    p.add_argument("--no-plot", action="store_true", help="write no PNG")
    argv = sys.argv[1:] if argv is None else list(argv)
    for arg in argv:  # a flag of the repository's: say so, rather than argparse's "unrecognized arguments"
        name = arg.split("=")[0]
        if name.startswith("--") and name[2:].replace("-", "_").removeprefix("no_") in REPOSITORY_FLAGS:
            p.error(f"{name} needs the repository's tooling/ (only the six files are here)")
    args = p.parse_args(argv)
    need = args.seeds * len(STRATEGIES if args.strategy == "all" else [1]) * 40 * (len(METRICS) + 4) * (  # histories,
        args.episodes or TASK_DEFAULTS[args.dim]["episodes"])  # as tooling/checks.py's history_bytes counts them
    if need > os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"):  # before a billion configs are made
        p.error(f"--seeds {args.seeds:,}: the runs' histories alone need at least {need / 2 ** 30:.1f} GiB of memory")
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(Config)}
    try:
        configs = [Config(**{**fields, "strategy": s, "seed": args.seed + i}) for s in
                   (STRATEGIES if args.strategy == "all" else [args.strategy]) for i in range(args.seeds)]
        folder = os.path.join(args.out, f"{time.strftime('%Y%m%d-%H%M%S')}_{args.dim}d_{args.strategy}_seed{args.seed}"
                              + (f"x{args.seeds}" if args.seeds > 1 else ""))
        os.makedirs(folder)
        atomic_write_text(os.path.join(folder, "summary.txt"), "training\n")  # a write probe, before any training
    except (ValueError, OSError) as err:
        p.error(str(err))
    stopped, unwritten = [], []  # the stop signals received; the writes that failed (a full disk)
    for s in STOP_SIGNALS:  # stop every run at its last finished episode, keep what finished
        signal.signal(s, lambda signum, frame: stopped.append(signum))

    def keep(write, *args):
        """write(*args), atomic: none is half-written.  One that fails stops the runs (nothing more can be kept)."""
        try:
            write(*args)
        except OSError as err:
            unwritten.append(err)

    finished = {}  # each run's history as it finishes, in case a later one breaks the pool

    def save(h):
        finished[h["config"]["strategy"], h["config"]["seed"]] = h
        keep(atomic_write_text, os.path.join(folder, f"{h['config']['strategy']}_seed{h['config']['seed']}.csv"),
             metrics_csv(h))

    try:
        run_seeds(configs, args.jobs, on_done=save, should_stop=lambda: bool(stopped or unwritten))
        failed = []
    except Exception as err:  # a dead worker (BrokenProcessPool), a broken env: the run could not complete
        failed = [f"{type(err).__name__}: {err}"]
    histories = [finished[c.strategy, c.seed] for c in configs if (c.strategy, c.seed) in finished]  # in input order
    failed += [f"{h['config']['strategy']} seed {h['config']['seed']}: {h['failed']}" for h in histories if h["failed"]]
    groups = by_strategy([h for h in histories if len(h["episode"])])
    table = summary_table(groups) if groups else "no run finished an episode"
    keep(atomic_write_text, os.path.join(folder, "summary.txt"), table + "\n")
    if groups and not args.no_plot and not unwritten:
        import matplotlib

        matplotlib.use("Agg")
        keep(save_figure, plot_curves(groups, f"{args.dim}D task", args.dim), os.path.join(folder, "curves.png"))
    print(f"{table}\nresults: {folder}")
    for h in histories:
        for what in ("diverged", "collapsed"):
            if h[what] and not h["failed"]:
                print(f"maxher.py: warning: {h['config']['strategy']} seed {h['config']['seed']} {what}: {h[what]}",
                      file=sys.stderr)
    for line in failed:
        print(f"maxher.py: failed: {line}", file=sys.stderr)
    if unwritten:  # as the repository's command line says it
        p.error(f"cannot write {unwritten[0].filename}: {unwritten[0].strerror}")
    if stopped:
        print(f"maxher.py: stopped by {signal.Signals(stopped[0]).name}: the finished episodes of each run are in "
              f"{folder}", file=sys.stderr)
        return 128 + stopped[0]
    return 1 if failed else 0


if __name__ == "__main__":  # the entry point: the repository's command line (tooling/cli.py) where it is there
    try:
        from tooling import cli  # run folders, --resume, --eval, --dask, Gymnasium envs
    except ModuleNotFoundError as err:
        if err.name != "tooling":
            raise
        cli = None  # the six files alone: this file's main()
    code = cli.main() if cli else main()
    for s in STOP_SIGNALS:  # ended: a stop now (a flood of Ctrl-C) would only kill the interpreter's exit
        signal.signal(s, signal.SIG_IGN)
    raise SystemExit(code)
