"""The guarded entry point and the checks made before anything runs: the env's contract and the memory.

    checked_train(cfg, ...)              maxher.train() with the env built by name, guarded and probed first
    make_env(cfg)                        the paper's task, or a Gymnasium env by name (tooling/gymgoal.py)
    preflight(cfg, env)                  before train() allocates anything: returns (obs_dim, act_dim, goal_dim)
    check_env(env)                       Gymnasium's goal-env API, probed once: ValueError naming what is off
    episode_limit(env, cfg)              the most steps an episode can last
    memory_estimate(cfg, dims, steps)    bytes one run allocates, by part, from the strategy's registry entry
    check_memory(parts, copies, extra)   ValueError unless that fits in the memory available
"""

import functools
import signal

import numpy as np

import maxher
from envs import PointGoalEnv
from maxher import METRICS, STRATEGIES
from tooling.gymgoal import as_terminated


def make_env(cfg):
    """The env of a config: the paper's task, or (a RunConfig's env) a Gymnasium env by name (the optional extra)."""
    return cfg.make_env()


def checked_train(cfg, env_factory=None, recorder=None, **kwargs):
    """maxher.train() as the command line and the studies run it: the env built by make_env (or
    ``env_factory``), every reset, step and reward computation checked (Guard), its contract and the run's
    memory checked before anything is allocated (preflight), and what the config names besides Alg. 1 (a
    RunConfig: OpenAI baselines' recipe where it asks for it, the repository's recorder).  A broken env is a
    ValueError naming the method before training; once training began, the run ends at the fault, its finished
    episodes kept, and its history's "failed" names the fault.  ``kwargs`` go to train()."""
    if not isinstance(cfg, maxher.Config):
        raise ValueError(f"train() takes a Config, got {cfg!r}")
    faults = []  # what a Guard found wrong, once training began: the run ends there (EnvFault)
    make = guarded(env_factory or cfg.make_env, cfg, faults)
    probed = [make()]  # the env preflight probes is train()'s first, its training env: built once, not twice
    preflight(cfg, probed[0])
    hist = maxher.train(cfg, env_factory=lambda: probed.pop() if probed else make(), recorder=recorder, **kwargs)
    if faults:  # train() kept the finished episodes, as for a stop: the run failed, and says why
        hist["interrupted"], hist["failed"] = False, f"ValueError: {faults[0]}"
    return hist


def preflight(cfg, env):
    """check_env, then check_memory for one run of ``cfg`` on ``env``: (obs_dim, act_dim, goal_dim)."""
    dims = check_env(env)
    check_memory(memory_estimate(cfg, dims, episode_limit(env, cfg)))
    return dims


def check_env(env):
    """Probe a goal env once, before training: returns (obs_dim, act_dim, goal_dim).

    Checks what train() relies on -- Gymnasium's goal-env API: a dict observation
    space with 1-D "observation", "achieved_goal" and "desired_goal" boxes, an
    action box of [-1, 1] (the actor's tanh), and compute_reward /
    compute_terminated vectorised over a batch -- and raises ValueError naming
    the method or space and the shapes it got against those expected.
    """
    env = env.env if isinstance(env, Guard) else env  # the env itself: the Guard checks calls, not this probe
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
        if not np.all(np.isfinite(out.astype(np.float64))):
            raise ValueError(f"the env's {method}() returned a value that is not finite on a batch of {batch} goals: "
                             f"{out.tolist()} (an env fault, not the algorithm's)")
    return spaces["observation"].shape[0], act.shape[0], goal_dim


def episode_limit(env, cfg):
    """The most steps an episode of ``env`` can last: its ``max_steps``, Gymnasium's TimeLimit, or the config's."""
    spec_limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    limit = getattr(env, "max_steps", None) or spec_limit or cfg.resolved().max_steps
    if limit is None:
        raise ValueError("the env has no time limit (no max_steps, no spec.max_episode_steps): give --max-steps")
    return int(limit)


def memory_estimate(cfg, dims, max_steps):
    """Bytes one run allocates, by part ({part: bytes}): an estimate that errs on the high side."""
    cfg = cfg.resolved()
    obs, act, goal = dims
    f, h, deep = 8, cfg.hidden, cfg.depth - 1  # float64
    row = 2 * obs + act + goal + 2  # one transition (s, a, r, s', g, done)
    params = (obs + goal + 1) * h + (h + 1) * act + (obs + act + goal + 1) * h + (h + 1) + 2 * deep * (h + 1) * h
    strategy = STRATEGIES[cfg.strategy]
    per_transition = strategy.goals(cfg.k)  # relabelled goals per transition, from the registry
    parts = {
        "replay buffer": cfg.buffer_size * (row + goal + (goal + 1 if getattr(cfg, "replay_k", 0) else 0)) * f,  # R,
        # the archive, and with replay_k each transition's achieved goal and count of later steps (tooling/recipe.py)
        "networks": 8 * params * f,  # online and target, Adam's m and v, gradients, temporaries
        "minibatch": 12 * cfg.batch_size * (row + 2 * cfg.depth * h) * f,
        "relabelled transitions": 4 * max_steps * per_transition * (row + goal + 2) * f,
        "evaluation envs": cfg.n_eval * 4096 + 8 * cfg.n_eval * (obs + goal) * f
                           + (recorded_paths(cfg.n_eval, max_steps, goal) if getattr(cfg, "ground_truth", 0) else 0),
        "history": history_bytes(cfg),
    }
    if strategy.scored_pairs is not None:  # (transition, goal) pairs through the networks at once
        pairs = strategy.scored_pairs(max_steps, cfg.k)
        parts["scored (transition, goal) pairs"] = 6 * pairs * (row + goal + 2 * cfg.depth * h) * f
    return parts


def recorded_paths(episodes, max_steps, goal_dim):
    """Bytes of the achieved goals that evaluate(record=True) keeps: one small array per step of each episode
    (about 112 bytes of NumPy header each, measured with tracemalloc), then one array per episode of them all."""
    return episodes * (max_steps + 1) * (144 + 16 * goal_dim) + episodes * 4096


def history_bytes(cfg):
    """Memory of one run's history (per-episode metrics and Q snapshots), as kept until it is saved."""
    cfg = cfg.resolved()
    snapshots = cfg.episodes // cfg.snapshot_every + 2 if cfg.snapshot_every else 0
    return 40 * cfg.episodes * (len(METRICS) + 4) + snapshots * 41 * 41 * 8 + 64 * 1024


def available_memory():
    """Bytes a new allocation can get: the machine's MemAvailable, and no more than this process's address-space
    limit (RLIMIT_AS, `ulimit -v`) leaves beyond what it already maps; None if neither is known."""
    limits = []
    try:
        with open("/proc/meminfo") as f:
            fields = dict(line.split(":", 1) for line in f)
        limits.append(int(fields["MemAvailable"].split()[0]) * 1024)
    except (OSError, KeyError, ValueError):
        pass
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            with open("/proc/self/status") as f:
                mapped = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
            limits.append(max(0, soft - mapped))
    except (ImportError, OSError, StopIteration, ValueError):
        pass
    return min(limits) if limits else None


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
# Every reset and step of an env that is not the paper's own, checked as it happens
# ----------------------------------------------------------------------------
OBS_KEYS = ("observation", "achieved_goal", "desired_goal")


def guarded(make, cfg, faults=None):
    """A factory like ``make`` whose envs check every reset, step and reward computation (the Guard); the
    paper's own env, PointGoalEnv, is tested and comes unwrapped.  With ``faults`` (a list), a fault is appended
    there and raised as EnvFault, which ends train() keeping the finished episodes."""
    def make_guarded():
        env = make()
        return env if isinstance(env, PointGoalEnv) else Guard(env, cfg, faults)
    return make_guarded


class EnvFault(maxher.Interrupted):
    """An env fault during training: train() ends the run there as for a stop, keeping its finished episodes, and
    checked_train marks the history failed (its "failed" names the fault)."""


def ends_the_run(method):
    """A Guard method whose ValueError, when the Guard keeps a list of faults, is noted there and becomes EnvFault."""
    @functools.wraps(method)
    def checked(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except ValueError as err:
            if self.faults is None:
                raise
            self.faults.append(str(err))
            raise EnvFault(str(err)) from err
    return checked


def describe(value):
    """A short description of a value for an error message: its type, and its shape or length."""
    shape = getattr(value, "shape", None)
    if shape is not None:
        return f"{type(value).__name__} of shape {tuple(shape)}"
    if isinstance(value, (tuple, list, dict)):
        return f"a {type(value).__name__} of length {len(value)}"
    return f"{value!r} ({type(value).__name__})"


class Guard:
    """A goal env whose reset, step, compute_reward and compute_terminated are checked at every call against
    what train() relies on (Gymnasium's goal-env API), so that a broken env raises a ValueError naming the
    method and what it returned, not a KeyError or a broadcast error deep in NumPy.  It also enforces the
    episode limit that the memory estimate assumed.  Everything else is the env's own."""

    def __init__(self, env, cfg, faults=None):
        self.env, self.cfg, self.steps, self.limit, self.faults = env, cfg, 0, None, faults

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _call(self, method, *args, **kwargs):
        """The env's own ``method``; any exception it raises becomes a ValueError naming it as the env's fault: a
        sys.exit() inside it too, and a KeyboardInterrupt that no Ctrl-C raised (a command's own SIGINT handler, or a
        worker's SIG_IGN, is in place, so only the env can have raised it)."""
        try:
            return getattr(self.env, method)(*args, **kwargs)
        except (Exception, SystemExit, KeyboardInterrupt) as err:
            if isinstance(err, KeyboardInterrupt) and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                raise  # Python's own handler: a real Ctrl-C, a stop and not the env's fault
            if isinstance(err, ValueError) and str(err).startswith("the env's"):
                raise  # the adapter's own check (tooling/gymgoal.py), which says what is wrong already
            raise ValueError(f"the env's {method}() raised {type(err).__name__}: {err}") from err

    def _observation(self, obs, method):
        try:
            arrays = {key: np.asarray(obs[key]) for key in OBS_KEYS}
        except (KeyError, TypeError, IndexError):
            raise ValueError(f"{method} must return an observation dict with {', '.join(OBS_KEYS)}, got "
                             f"{describe(obs)}") from None
        for key, value in arrays.items():
            expected = tuple(self.env.observation_space[key].shape)
            if value.shape != expected:
                raise ValueError(f"{method} returned {key} of shape {value.shape}; its observation_space says "
                                 f"{expected}")
            if not (np.issubdtype(value.dtype, np.number) and np.all(np.isfinite(value))):
                raise ValueError(f"the env's {method} returned a non-finite {key}: "
                                 f"{np.array2string(value, threshold=6)} (an env fault, not the algorithm's)")
        return obs

    @ends_the_run
    def reset(self, seed=None, **kwargs):
        out = self._call("reset", seed=seed, **kwargs)
        if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict)):
            raise ValueError(f"reset() must return (observation, info) as Gymnasium's API does, got {describe(out)}")
        if self.limit is None:
            self.limit = episode_limit(self.env, self.cfg)
        self.steps = 0
        return self._observation(out[0], "reset()"), out[1]

    @ends_the_run
    def step(self, action):
        out = self._call("step", action)
        if not (isinstance(out, tuple) and len(out) == 5):
            raise ValueError(f"step() must return (observation, reward, terminated, truncated, info) as "
                             f"Gymnasium's API does, got {describe(out)}")
        obs, reward, terminated, truncated, info = out
        self._observation(obs, "step()")
        if isinstance(reward, (bool, np.bool_)) or not isinstance(reward, (int, float, np.integer, np.floating)):
            raise ValueError(f"step() must return a number as its reward, got {describe(reward)}")
        if not np.isfinite(reward):
            raise ValueError(f"the env's step() returned the reward {reward} (an env fault, not the algorithm's)")
        for name, flag in (("terminated", terminated), ("truncated", truncated)):
            if not isinstance(flag, (bool, np.bool_)):
                raise ValueError(f"step() must return {name} as a bool, got {describe(flag)}")
        if not isinstance(info, dict):
            raise ValueError(f"step() must return info as a dict, got {describe(info)}")
        self.steps += 1
        if self.steps > self.limit and not (terminated or truncated):
            raise ValueError(f"the env's episode has run {self.steps} steps without ending, past the {self.limit} "
                             "it declares (max_steps or spec.max_episode_steps), which the memory estimate assumed")
        return obs, float(reward), bool(terminated), bool(truncated), info

    def _vectorised(self, method, achieved_goal, desired_goal, info):
        out = np.asarray(self._call(method, achieved_goal, desired_goal, info))
        expected = np.shape(achieved_goal)[:-1]
        if out.shape != expected:
            raise ValueError(f"{method} on goals of shape {np.shape(achieved_goal)} must return shape {expected}, "
                             f"got {describe(out)}")
        if not np.all(np.isfinite(out.astype(np.float64, copy=False))):
            raise ValueError(f"the env's {method}() returned a value that is not finite: "
                             f"{np.array2string(out, threshold=6)} (an env fault, not the algorithm's)")
        return out

    @ends_the_run
    def compute_reward(self, achieved_goal, desired_goal, info):
        return self._vectorised("compute_reward", achieved_goal, desired_goal, info)

    @ends_the_run
    def compute_terminated(self, achieved_goal, desired_goal, info):
        return as_terminated(self._vectorised("compute_terminated", achieved_goal, desired_goal, info))
