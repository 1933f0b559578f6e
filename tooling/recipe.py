"""OpenAI baselines' HER recipe, which maxher.train(cfg, recipe=Baselines) calls at Algorithm 1's points
(docs/reference.md, "OpenAI baselines' recipe, as options"); checked_train passes it where a RunConfig asks for it.

    Baselines                   the recipe: RunConfig's dtype, normalise, action_l2, action_noise, updates,
                                target_update and replay_k
    wanted(cfg)                 whether a config asks for any of them (else train() runs Alg. 1 as it is)
    actor_loss(action_l2)       Eq. (6) plus the action penalty, a loss_pi for maxher.optimise
    relabel_minibatch_future    future's goals drawn when a minibatch is drawn (replay_k), not stored
    RunningNorm, InputNorm      inputs as running z-scores (normalise), and NormalisedMLP, a network behind them
    agent_of(cfg, dims, rng)    an agent as the recipe trains it: maxher.Agent, converted (for --eval and run checks)
"""

import numpy as np

import maxher
from maxher import EpsilonGreedy, minus_j, policy, ring_slots
from nets import MLP, Params, atomic_write


def wanted(cfg):
    """Whether ``cfg`` (resolved) asks for any part of the recipe: with none, train() is Alg. 1's own."""
    cfg = cfg.resolved()
    return bool(getattr(cfg, "updates", 0) or getattr(cfg, "replay_k", 0) or getattr(cfg, "normalise", False)
                or getattr(cfg, "action_l2", 0.0) or getattr(cfg, "action_noise", 0.0)
                or getattr(cfg, "target_update", "step") != "step" or getattr(cfg, "dtype", "float64") != "float64")


class Baselines:
    """OpenAI baselines' recipe at Alg. 1's points of maxher.train: the agent's networks in ``dtype``, behind running
    z-scores of s and g (``normalise``), an action penalty in the actor's loss (``action_l2``), Gaussian action
    noise (``action_noise``), ``updates`` optimisation steps after each episode instead of one after every env step,
    Eq. (7) once after them (``target_update`` "episode"), future's goals drawn at minibatch time (``replay_k``), and
    the stored states and goals added to the input statistics.
    """

    def __init__(self, cfg, agent, buffer, explore, env, rng, bounds, poll):
        self.cfg, self.buffer, self.env, self.rng, self.bounds, self.poll = cfg, buffer, env, rng, bounds, poll
        self.agent = convert(agent, cfg)
        self.explore = NoisyEpsilonGreedy(cfg, env.action_space, explore.rng)  # the same Generator, not yet used
        self.p = 1 - 1 / (1 + cfg.replay_k)  # OpenAI baselines' future_p
        if cfg.replay_k:  # beside R, slot for slot: what each stored transition achieved, and what follows it
            self.ag2 = np.zeros((buffer.size, agent.goal_dim))  # ag_{t+1}
            self.left = np.zeros(buffer.size, dtype=np.int64)  # T - 1 - t: the transitions after t in its episode
        self.steps_in_episode = 0  # optimisation steps since the episode began

    def optimise(self):
        """One optimisation step on a minibatch from R (its goals redrawn with replay_k): the losses."""
        self.steps_in_episode += 1
        i = self.rng.integers(0, self.buffer.n, size=self.cfg.batch_size)  # R.sample's draw, keeping the slots
        batch = self.buffer.rows(i)
        if self.cfg.replay_k:
            batch = relabel_minibatch_future(batch, i, self.ag2, self.left, self.p, self.env, self.rng)
        return maxher.optimise(self.agent, batch, self.cfg, self.bounds, loss_pi=actor_loss(self.cfg.action_l2),
                               targets=None if self.cfg.target_update == "step" else skip_targets)

    def after_step(self):
        """Alg. 1's step of optimisation after each environment step; none with ``updates``, which come after the
        episode: the losses."""
        return [self.optimise()] if not self.cfg.updates and self.buffer.n >= self.cfg.batch_size else []

    def after_episode(self, episode, new):
        """Store the relabelled transitions (store), then ``updates`` optimisation steps and (target_update
        "episode") Eq. (7) once if the episode had any step: the losses."""
        self.store(episode, new)
        losses = []
        for _ in range(self.cfg.updates if self.buffer.n >= self.cfg.batch_size else 0):
            self.poll()
            losses.append(self.optimise())
        if self.cfg.target_update == "episode" and self.steps_in_episode:  # after this episode's steps, if any
            maxher.update_targets(self.agent, self.cfg)
        self.steps_in_episode = 0
        return losses

    def store(self, episode, new):
        """Store the relabelled transitions in R (with replay_k: mark the episode's slots instead, whose goals each
        minibatch draws), and add what is stored to the input statistics (normalise)."""
        if self.cfg.replay_k:
            i = ring_slots(self.buffer.ptr - episode.T, episode.T, self.buffer.size)  # the episode's T transitions
            self.ag2[i], self.left[i] = episode.ag[1:], np.arange(episode.T)[::-1]
        else:
            self.buffer.add(new)
        if self.cfg.normalise:  # the states and goals stored: the original transitions and the relabelled ones
            observe(self.agent, episode.obs[:-1], np.repeat(episode.goal[None], episode.T, axis=0))
            observe(self.agent, new.o, new.g)


def actor_loss(action_l2):
    """maxher.compute_loss_pi, Eq. (6), plus OpenAI baselines' penalty action_l2 * mean(a^2) (not in the paper)."""
    def loss_pi(agent, o, g, out=None):
        a, actor_cache = policy(agent.actor, o, g)  # a = mu(s, g)     (N, act_dim)
        loss, da = minus_j(agent, o, a, g)
        if action_l2:
            da = da + action_l2 * 2.0 * a / a.size  # d/da of action_l2 * mean(a^2)
            loss += action_l2 * float(np.mean(a ** 2))
        grads, _ = agent.actor.backward(da, actor_cache, out=out)  # Eq. (6): grad_a Q times grad_theta mu
        return loss, grads
    return loss_pi


def skip_targets(agent, cfg):
    """No Eq. (7) after this optimisation step: with target_update "episode" it comes once, after the episode."""


def relabel_minibatch_future(batch, i, ag2, left, p, env, rng):
    """``future`` at minibatch time (OpenAI baselines' replay_k): each transition of ``batch``, drawn from the slots
    ``i`` of R, is given with probability p the goal ag[j] for j uniform in {t+1, ..., T} of its own episode, r^ and
    done^ recomputed.  ``ag2[slot]`` is what the slot's transition achieved and ``left[slot]`` how many transitions of
    its episode follow it: R's slots after i hold the rest of its episode (stored in order, overwritten oldest first).
    """
    her = rng.random(len(i)) < p  # which transitions are replayed with a new goal
    j = (i + rng.integers(0, left[i] + 1)) % len(ag2)  # transition t' in {t..T-1}: its ag_{t'+1}
    g = np.where(her[:, None], ag2[j], batch.g)
    r_hat = env.compute_reward(ag2[i], g, {})  # r^ and done^ for the new goals, as maxher.relabelled_transitions
    done_hat = env.compute_terminated(ag2[i], g, {}).astype(np.float64)
    return batch._replace(g=g, r=np.where(her, r_hat, batch.r), done=np.where(her, done_hat, batch.done))


class NoisyEpsilonGreedy(EpsilonGreedy):
    """maxher.EpsilonGreedy, plus Gaussian noise on mu(s, g) (OpenAI baselines' HER): std ``action_noise`` half-widths
    of the action range, the action clipped to the box."""

    def action(self, agent, o, g):
        if self.rng.random() < self.eps:
            return self.low + (self.high - self.low) * self.rng.random(self.low.shape)  # uniform over the box
        a = agent.act(o, g)
        if self.cfg.action_noise:  # mu(s, g) + N(0, (noise * half-width)^2), clipped
            a = np.clip(a + self.cfg.action_noise * (self.high - self.low) / 2 * self.rng.normal(size=a.shape),
                        self.low, self.high)
        return a


# ---- The agent's networks: dtype, and inputs as running z-scores --------------
def convert(agent, cfg):
    """``agent`` (a maxher.Agent just built) with its networks in cfg.dtype (the same draws, rounded) and, with
    cfg.normalise, behind running z-scores of s and g; the targets and optimisers made again from them.  In place."""
    agent.obs_norm = agent.goal_norm = None
    for name in ("actor", "critic"):
        net = getattr(agent, name)
        net.params = Params(net.params.shapes, net.params.flat.astype(cfg.dtype))
    if cfg.normalise:  # not the paper: s and g enter both networks as running z-scores (OpenAI baselines' HER)
        agent.obs_norm = RunningNorm(agent.obs_dim, cfg.norm_clip)
        agent.goal_norm = RunningNorm(agent.goal_dim, cfg.norm_clip)
        agent.actor = NormalisedMLP.of(agent.actor, InputNorm((agent.obs_norm, agent.obs_dim),
                                                              (agent.goal_norm, agent.goal_dim)))
        agent.critic = NormalisedMLP.of(agent.critic, InputNorm((agent.obs_norm, agent.obs_dim), (None, agent.act_dim),
                                                                (agent.goal_norm, agent.goal_dim)))
    agent.copy_targets(cfg)
    return agent


def agent_of(cfg, dims, rng):
    """An agent of ``cfg`` for an env of ``dims`` = (obs_dim, act_dim, goal_dim), as train() builds it."""
    cfg = cfg.resolved()
    agent = maxher.Agent(*dims, cfg, rng)
    return convert(agent, cfg) if wanted(cfg) else agent


def observe(agent, o, g):
    """Add states (B, obs_dim) and goals (B, goal_dim) to the agent's running statistics (normalise)."""
    agent.obs_norm.update(o)
    agent.goal_norm.update(g)


class RunningNorm:
    """x -> clip((x - mean) / std, -clip, clip), with the mean and std of every x seen so far.

    OpenAI baselines' HER (her/normalizer.py) does this to the observation and the
    goal: std = sqrt(max(eps^2, E[x^2] - E[x]^2)) with eps = 0.01, x first clipped to
    +-200 (its clip_obs), the result to +-5 (norm_clip).  Before any update it is
    mean 0 and std 1: x clipped.
    """

    def __init__(self, size, clip=5.0, eps=0.01, clip_raw=200.0):
        self.clip, self.eps, self.clip_raw = float(clip), float(eps), float(clip_raw)
        self.sum, self.sumsq, self.count = np.zeros(size), np.zeros(size), 0
        self.mean, self.std = np.zeros(size), np.ones(size)

    def update(self, x):
        """Add the rows of x, (B, size), to the statistics."""
        x = np.clip(x, -self.clip_raw, self.clip_raw)
        self.sum += x.sum(axis=0)
        self.sumsq += (x * x).sum(axis=0)
        self.count += len(x)
        self.recompute()

    def recompute(self):
        """mean and std from the sums."""
        self.mean = self.sum / self.count  # E[x]
        self.std = np.sqrt(np.maximum(self.eps ** 2, self.sumsq / self.count - self.mean ** 2))  # E[x^2] - E[x]^2

    def __call__(self, x):
        z = (np.clip(x, -self.clip_raw, self.clip_raw) - self.mean) / self.std
        return np.clip(z, -self.clip, self.clip)


class InputNorm:
    """A network's input stage when its input is [x_1 | x_2 | ...]: each part through its RunningNorm, or as
    is where that is None (the critic's action, already in [-1, 1])."""

    def __init__(self, *parts):
        self.parts = parts  # (RunningNorm or None, width), in the order of the input's columns

    def __call__(self, x):
        out, start = [], 0
        for norm, width in self.parts:
            block = x[:, start:start + width]
            out.append(block if norm is None else norm(block))
            start += width
        return np.concatenate(out, axis=1)

    def state(self):
        """The statistics as arrays named norm<part>_<what>, for save."""
        return {f"norm{i}_{what}": np.asarray(getattr(norm, what), dtype=np.float64)
                for i, (norm, _) in enumerate(self.parts) if norm is not None for what in ("sum", "sumsq", "count")}

    def load_state(self, arrays, path):
        """Set the statistics from arrays that state() wrote; ValueError naming ``path`` if they do not fit."""
        want = self.state()
        if {k: v.shape for k, v in arrays.items()} != {k: v.shape for k, v in want.items()}:
            raise ValueError(f"{path} holds input statistics {sorted(arrays)} that do not fit this network's "
                             f"{sorted(want)}")
        for name, value in arrays.items():
            if name.endswith("_count") and not (value >= 0 and value == int(value)):
                raise ValueError(f"{path} holds the count {value} in {name}, which must be a whole number >= 0")
        for i, (norm, _) in enumerate(self.parts):
            if norm is not None:
                norm.sum, norm.sumsq = arrays[f"norm{i}_sum"].copy(), arrays[f"norm{i}_sumsq"].copy()
                norm.count = int(arrays[f"norm{i}_count"])
                if norm.count:
                    norm.recompute()


class NormalisedMLP(MLP):
    """An MLP whose every input passes its InputNorm first (``inputs``, shared with its copies: a target network
    normalises with the same statistics).  dx of backward is then the gradient with respect to the normalised
    input: for a part that is not normalised (the critic's action) that is dL/dx."""

    @classmethod
    def of(cls, net, inputs):
        """The network ``net`` (its parameters, not a copy) behind ``inputs``."""
        other = cls.__new__(cls)
        vars(other).update(vars(net))
        other.inputs = inputs
        return other

    def forward(self, x):
        return super().forward(self.inputs(x))

    def save(self, path):
        """The parameters and the input statistics, to ``path`` (.npz), atomically."""
        arrays = {**dict(self.params.items()), **self.inputs.state()}
        atomic_write(path, lambda f: np.savez(f, **arrays))

    def load_extra(self, stored, path):
        """The input statistics saved beside the parameters (ValueError naming ``path`` if there are none)."""
        statistics = {name: stored.pop(name) for name in list(stored) if name.startswith("norm")}
        if not statistics:
            raise ValueError(f"{path} holds no input statistics, but this network's inputs are normalised")
        self.inputs.load_state(statistics, path)
