"""OpenAI baselines' HER recipe as a maxher.Schedule (docs/reference.md, "OpenAI baselines' recipe, as options").

    Baselines                   train(cfg, schedule=Baselines): Config's updates, target_update, replay_k and
                                normalise at Algorithm 1's points (checked_train passes it)
    relabel_minibatch_future    future's goals drawn when a minibatch is drawn (replay_k), not stored
"""

import numpy as np

import maxher
from maxher import Schedule, hindsight_outcome, never, ring_slots


def relabel_minibatch_future(batch, i, ag2, left, p, env, rng):
    """``future`` at minibatch time (OpenAI baselines' replay_k): each transition of ``batch``, drawn from the slots
    ``i`` of R, is given with probability p the goal ag[j] for j uniform in {t+1, ..., T} of its own episode, r^ and
    done^ recomputed.  ``ag2[slot]`` is what the slot's transition achieved and ``left[slot]`` how many transitions of
    its episode follow it: R's slots after i hold the rest of its episode (stored in order, overwritten oldest first).
    """
    her = rng.random(len(i)) < p  # which transitions are replayed with a new goal
    j = (i + rng.integers(0, left[i] + 1)) % len(ag2)  # transition t' in {t..T-1}: its ag_{t'+1}
    g = np.where(her[:, None], ag2[j], batch.g)
    r_hat, done_hat = hindsight_outcome(ag2[i], g, env)
    return batch._replace(g=g, r=np.where(her, r_hat, batch.r), done=np.where(her, done_hat, batch.done))


class Baselines(Schedule):
    """maxher.Schedule with OpenAI baselines' recipe, by Config: ``updates`` optimisation steps after each episode
    instead of one after every env step, Eq. (7) once after them (``target_update`` "episode"), future's goals drawn
    at minibatch time (``replay_k``), and the stored states and goals added to the input statistics (``normalise``).
    With all four off it is Alg. 1's Schedule, number for number.
    """

    runs = staticmethod(lambda cfg: True)

    def __init__(self, cfg, agent, buffer, env, rng, bounds, should_stop=never):
        super().__init__(cfg, agent, buffer, env, rng, bounds, should_stop)
        self.env, self.p = env, 1 - 1 / (1 + cfg.replay_k)  # what rewards the new goals; OpenAI baselines' future_p
        if cfg.replay_k:  # beside R, slot for slot: what each stored transition achieved, and what follows it
            self.ag2 = np.zeros((buffer.size, agent.goal_dim))  # ag_{t+1}
            self.left = np.zeros(buffer.size, dtype=np.int64)  # T - 1 - t: the transitions after t in its episode
        self.steps_in_episode = 0  # optimisation steps since the episode began

    def optimise(self):
        """One optimisation step on a minibatch from R (its goals redrawn with replay_k): the losses."""
        self.steps_in_episode += 1
        if not self.cfg.replay_k:
            return super().optimise()
        i = self.buffer.slots(self.cfg.batch_size, self.rng)
        batch = relabel_minibatch_future(self.buffer.rows(i), i, self.ag2, self.left, self.p, self.env, self.rng)
        return maxher.optimise(self.agent, batch, self.cfg, self.bounds)

    def after_step(self):
        """Alg. 1's step of optimisation after each environment step; none with ``updates``, which come after the
        episode: the losses."""
        if not self.cfg.updates:
            return super().after_step()
        self.poll()
        return []

    def store(self, episode, new):
        """Store the relabelled transitions in R (with replay_k: mark the episode's slots instead, whose goals each
        minibatch draws), and add what is stored to the input statistics (normalise)."""
        if self.cfg.replay_k:
            i = ring_slots(self.buffer.ptr - episode.T, episode.T, self.buffer.size)  # the episode's T transitions
            self.ag2[i], self.left[i] = episode.ag[1:], np.arange(episode.T)[::-1]
        else:
            self.buffer.add(new)
        if self.cfg.normalise:  # the states and goals stored: the original transitions and the relabelled ones
            self.agent.observe(episode.obs[:-1], np.repeat(episode.goal[None], episode.T, axis=0))
            self.agent.observe(new.o, new.g)

    def after_episode(self):
        """``updates`` optimisation steps after the episode, then (target_update "episode") Eq. (7) once if the
        episode had any step: the losses."""
        losses = []
        for _ in range(self.cfg.updates if self.buffer.n >= self.cfg.batch_size else 0):
            self.poll()
            losses.append(self.optimise())
        if self.cfg.target_update == "episode" and self.steps_in_episode:  # after this episode's steps, if any
            maxher.update_targets(self.agent, self.cfg)
        self.steps_in_episode = 0
        return losses
