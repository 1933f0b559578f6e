"""Episode-level checkpoints of one run: train(cfg, checkpoint=Checkpoint(path, every, key)) saves the state
between two episodes (maxher.RunState) every ``every`` episodes and, if the file exists, goes on from it."""

import dataclasses
import os
import pickle
import sys
import time

import numpy as np

from envs import is_integer
from maxher import require
from nets import atomic_write


class Checkpoint:
    """Episode-level checkpoints of one run in the file ``path``: every ``every`` episodes, the state between two
    episodes (RunState: the networks, their optimisers and statistics, R and the archive (their filled rows), the
    recipe's arrays beside R, epsilon, every Generator, the training env's Generator and the recorder's rows),
    written atomically with pickle. A stopped run trained again with the same checkpoint resumes after the last
    episode saved, with the numbers of a run never stopped. ``key`` (the repository's: a digest of the code) must
    match the saved one, else the file is stale and the run starts afresh. A checkpoint is a pickle: load only your
    own."""

    def __init__(self, path, every=50, key=None):
        require((is_integer(every) and every >= 1, f"every must be a positive integer, got {every!r}"))
        self.path, self.every, self.key = os.fspath(path), every, key
        self.unwritten = False  # a save failed (said once)

    def save(self, state, episode):
        """After episode ``episode``: write the checkpoint if it is due."""
        if episode % self.every:
            return
        head = {"episode": episode, "key": self.key, "config": dataclasses.asdict(state.cfg)}
        log, n = state.log, state.buffer.n
        blob = {"agent": state.agent, "buffer": filled(vars(state.buffer), n),
                "archive": filled(vars(state.archive), state.archive.n), "eps": state.explore.eps,
                "recipe": filled(recipe_arrays(state.recipe), n),
                "rng": [g.bit_generator.state for g in state.rng], "env_rng": state.env.np_random.bit_generator.state,
                "log": {"rows": log.rows, "snapshots": log.snapshots, "diverged": log.diverged, "above": log.above,
                        "elapsed": time.perf_counter() - log.start}}
        try:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            atomic_write(self.path, lambda f: [pickle.dump(x, f, protocol=pickle.HIGHEST_PROTOCOL) for x in (head, blob)])
        except OSError as err:  # a full disk: the previous checkpoint stays whole (atomic_write) and the run goes on
            if not self.unwritten:
                print(f"maxher.py: warning: cannot write the checkpoint {self.path} after episode {episode} "
                      f"({err.strerror or err}): the previous one stays, and the run goes on", file=sys.stderr)
            self.unwritten = True

    def read(self, whole=False):
        """The file's head, {"episode", "key", "config"} (read alone: cheap), or (head, state) if ``whole``; None if
        there is no file."""
        try:
            with open(self.path, "rb") as f:
                head = pickle.load(f)
                require((isinstance(head, dict) and {"episode", "key", "config"} <= head.keys(), "no checkpoint head"))
                return (head, pickle.load(f)) if whole else head
        except FileNotFoundError:
            return None
        except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError, ValueError) as err:
            raise ValueError(f"{self.path} is not a readable checkpoint ({type(err).__name__}: {err})") from None

    def current(self, cfg):
        """The episode the checkpoint of ``cfg`` would go on after (0: none, made by other code, or its state cut
        short or damaged, which ``self.damaged`` then says: the run starts afresh)."""
        return self.usable(cfg)[0]

    def usable(self, cfg):
        """(current(cfg), the saved state it would go on from, or None): the file is read once for both."""
        self.damaged = None
        try:
            head = self.read()
        except ValueError as err:  # cut short or damaged from its first byte: the run starts afresh, every time
            self.damaged = str(err)
            return 0, None
        if head is None:
            return 0, None
        require((head["config"] == dataclasses.asdict(cfg.resolved()), f"{self.path} is the checkpoint of another run (its "
                 "config differs)"))
        if head["key"] != self.key:  # other code: the run starts afresh
            return 0, None
        try:
            _, blob = self.read(whole=True)
        except ValueError as err:  # a head that reads, a state that does not: not a way to fail for ever
            self.damaged = str(err)
            return 0, None
        return head["episode"], blob

    def restore(self, state):
        """Put the saved state into ``state`` (in place); returns the last episode saved, 0 if there is none."""
        episode, blob = self.usable(state.cfg)
        if not episode:
            return 0
        vars(state.agent).update(vars(blob["agent"]))  # in place: the recipe and the strategies hold these objects
        vars(state.buffer).update(unfilled(blob["buffer"], state.buffer.size))
        vars(state.archive).update(unfilled(blob["archive"], state.archive.size))
        if state.recipe is not None:  # the recipe's arrays beside R
            vars(state.recipe).update(unfilled(blob["recipe"], state.buffer.size))
        state.explore.eps = blob["eps"]
        for g, saved in zip(state.rng, blob["rng"]):
            g.bit_generator.state = saved
        state.env.np_random.bit_generator.state = blob["env_rng"]
        saved = blob["log"]  # wall_time counts on from the saved run's
        state.log.rows, state.log.snapshots, state.log.diverged, state.log.above = (
            saved[k] for k in ("rows", "snapshots", "diverged", "above"))
        state.log.start = time.perf_counter() - saved["elapsed"]
        return episode


def recipe_arrays(recipe):
    """The arrays a recipe (tooling/recipe.py) keeps beside R, slot for slot: {name: array}; none without one."""
    return {k: v for k, v in vars(recipe).items() if isinstance(v, np.ndarray)} if recipe is not None else {}


def filled(attributes, n):
    """A ring's attributes with each array cut to its n filled rows (a ring fills from slot 0 before it wraps)."""
    return {k: v[:n] if isinstance(v, np.ndarray) else v for k, v in attributes.items()}


def unfilled(attributes, size):
    """filled() undone: each array padded with zero rows to the ring's ``size``."""
    return {k: np.concatenate([v, np.zeros((size - len(v), *v.shape[1:]), dtype=v.dtype)]) if isinstance(v, np.ndarray)
            else v for k, v in attributes.items()}
