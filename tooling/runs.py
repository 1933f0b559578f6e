"""Many runs and their folders: sweeps over processes, stopping on a signal, saving and loading.

    run_many(configs, jobs)        train every config in up to ``jobs`` worker processes
    stop_on_signals()              SIGINT, SIGTERM and SIGHUP set a flag that train() polls
    save_run / load_history        one run's folder: config.json, metrics.csv, history.npz, networks, summary.json
    recorded_config(cfg)           the fields of a config that apply to its task (what config.json holds)
    by_strategy, run_notes, summarize    grouping and describing runs
"""

import contextlib
import dataclasses
import functools
import json
import multiprocessing
import multiprocessing.connection
import os
import platform
import signal
import zipfile

import numpy as np

from maxher import (METRICS, STOP_SIGNALS, STRATEGIES, die_with_parent, metrics_csv, never, sustained_from, workers_for)
from nets import atomic_write, atomic_write_text
from tooling import json_text, variants  # noqa: F401  (variants: the registry below holds the repository's strategies)
from tooling.checks import checked_train
from tooling.cluster import bounded
from tooling.recipe import agent_of
from tooling.record import TRUTH

# The registry as importing maxher and tooling makes it, which is all that a worker started by "spawn" or "forkserver"
# (macOS, Windows, Linux from Python 3.14) sees: a strategy registered later reaches only forked workers.
AS_IMPORTED = dict(STRATEGIES)

# Fields that only the paper's point tasks read, and only the maze envs (README, reference).
POINT_ONLY = ("dim", "dt", "tolerance", "ground_truth")
GYM_ONLY = ("continuing",)


class StopFlag:
    """Set by a signal handler; polled by train() (``should_stop=flag.is_set``)."""

    def __init__(self):
        self.signum = None

    def set(self, signum, frame=None):
        if self.signum is None:  # the first stop is the one reported
            self.signum = signum

    def is_set(self):
        return self.signum is not None


@contextlib.contextmanager
def stop_on_signals():
    """Within the block, SIGINT, SIGTERM and SIGHUP (a closed terminal) set the yielded StopFlag instead of killing
    the process.  After a stop the flag keeps them: the command is ending, and a second Ctrl-C (or a flood of them)
    must not interrupt what it does to end (its one line, the pool's shut-down, the interpreter's exit)."""
    flag = StopFlag()
    previous = {s: signal.signal(s, flag.set) for s in STOP_SIGNALS}
    try:
        yield flag
    finally:
        for s, handler in previous.items():
            if not flag.is_set():
                signal.signal(s, handler)


class RunFailed(RuntimeError):
    """A run ended without a history: its worker died (killed, out of memory) or its training raised."""


def train_reporting(cfg, should_stop, checkpoint=None, progress=None):
    """checked_train(cfg) as a command runs it: stopped by ``should_stop``, going on from ``checkpoint``, and
    calling ``progress(cfg, episode, row)`` after every episode if it is given."""
    callback = None if progress is None else functools.partial(progress, cfg)
    return checked_train(cfg, callback=callback, should_stop=should_stop, checkpoint=checkpoint)


def _run_in_worker(cfg, conn, stop, checkpoint=None, progress=None):
    """A worker process's whole life: train ``cfg``, send ("ok", history) or ("failed", why), exit.

    The parent's ``stop`` event, SIGINT and SIGTERM (from the terminal, or anyone) stop the run at
    its last finished episode (the history is then marked "interrupted").  The event also covers a
    stop that came before this process had its own signal handlers.
    """
    die_with_parent()
    flag = StopFlag()
    for s in STOP_SIGNALS:
        signal.signal(s, flag.set)
    try:
        result = ("ok", train_reporting(cfg, lambda: flag.is_set() or stop.is_set(), checkpoint, progress))
    except Exception as err:  # a broken env, say: one line back to the parent, not a worker's traceback
        result = ("failed", f"{type(err).__name__}: {err}")
    conn.send(result)
    conn.close()


def death(exitcode):
    """Why a worker that sent nothing ended: 'killed by SIGKILL' or 'exited with status 1'."""
    if exitcode is not None and exitcode < 0:
        return f"its worker was killed by {signal.Signals(-exitcode).name}"
    return f"its worker exited with status {exitcode} before sending its history"


def run_many(configs, jobs=1, on_done=None, should_stop=never, on_fail=None, executor=None, stop=None,
             checkpoints=lambda cfg: None, progress=None):
    """Train every config, in up to ``jobs`` worker processes (one process per run); histories in input order.

    Never more workers than runs or usable CPUs.  Each run seeds its own generators
    from its config, so the result does not depend on ``jobs`` or on the order in
    which workers finish.  ``on_done(n, hist)`` is called as each run ends.  Once
    ``should_stop()`` is true, no new run starts, the running ones stop at their
    last finished episode (marked "interrupted"), and what ran is returned.  A run
    whose worker dies or raises is a failed run: ``on_fail(config, why)`` is called,
    the others go on, and without ``on_fail`` RunFailed is raised once they have.

    With ``executor`` (any ``concurrent.futures.Executor``, such as a Dask client's
    ``get_executor()``; tooling/cluster.py) the runs are submitted to it instead,
    ``jobs`` is unused, and the same holds, with ``stop`` (an object with ``set()``
    and ``is_set()`` that the executor's workers can see) telling running runs to stop.
    ``checkpoints(cfg)``: the run's tooling.checkpoint.Checkpoint, or None: a run stopped and trained again goes on from it.
    ``progress(cfg, episode, row)``, if given, is called after every episode in the process that trains the run (a
    worker's output is this one's stderr; an executor's workers are not called).
    """
    outcomes = Outcomes(configs, on_done, on_fail)
    if executor is not None:
        return _run_on(executor, configs, should_stop, stop, outcomes, checkpoints)
    workers = workers_for(jobs, len(configs))
    ctx = multiprocessing.get_context()
    if ctx.get_start_method() != "fork" and any(AS_IMPORTED.get(c.strategy) is not STRATEGIES[c.strategy]
                                                for c in configs):
        workers = 1  # a strategy registered here (a notebook's) would not exist in a fresh worker: run here
    if workers == 1:
        for i, cfg in enumerate(configs):
            if should_stop():
                break
            outcomes.finished(i, train_reporting(cfg, should_stop, checkpoints(cfg), progress))
        return outcomes.histories()
    stop = ctx.Event()  # set once: every running worker stops at its last finished episode
    queue, running = list(enumerate(configs)), {}  # running: i -> (process, the end its history arrives on)
    try:
        while queue or running:
            if should_stop() and not stop.is_set():  # nothing starts after a stop
                stop.set()
                queue.clear()
            while queue and len(running) < workers:
                i, cfg = queue.pop(0)
                receive, send = ctx.Pipe(duplex=False)
                process = ctx.Process(target=_run_in_worker, args=(cfg, send, stop, checkpoints(cfg), progress),
                                      daemon=True)
                process.start()
                send.close()  # the worker holds the only write end: its death is an EOF here
                running[i] = (process, receive)
            ends = [end for pair in running.values() for end in (pair[0].sentinel, pair[1])]
            ready = set(multiprocessing.connection.wait(ends, timeout=0.1))
            for i, (process, receive) in list(running.items()):
                if process.sentinel not in ready and receive not in ready:
                    continue
                try:
                    status, result = receive.recv()  # blocks only while the history is still arriving
                except (EOFError, OSError):  # it died before sending anything
                    status, result = "failed", None
                process.join()
                receive.close()
                del running[i]
                if status == "ok":
                    outcomes.finished(i, result)
                else:
                    outcomes.lost(configs[i], result or death(process.exitcode))
    finally:
        for process, receive in running.values():  # the parent is going (an exception): take the workers along
            process.kill()
            process.join()
            receive.close()
    return outcomes.histories()


class Outcomes:
    """What run_many collects as runs end, whichever way they run: histories by input position, and failures."""

    def __init__(self, configs, on_done, on_fail):
        self.configs, self.on_done, self.on_fail = configs, on_done, on_fail
        self.out, self.failed = {}, []

    def finished(self, i, hist):
        self.out[i] = hist
        if self.on_done:
            self.on_done(len(self.out), hist)

    def lost(self, cfg, why):
        self.failed.append(f"{cfg.strategy} seed {cfg.seed}: {why}")
        if self.on_fail:
            self.on_fail(cfg, why)

    def histories(self):
        """The histories in input order; RunFailed, once every run has ended, if one failed and no on_fail took it."""
        if self.failed and self.on_fail is None:
            raise RunFailed(f"{len(self.failed)} of {len(self.configs)} runs failed: " + "; ".join(self.failed))
        return [self.out[i] for i in sorted(self.out)]


CODE = ("maxher.py", "nets.py", "envs.py", *(os.path.join("tooling", name) for name in  # what code_digest reads
                                               ("config.py", "variants.py", "recipe.py", "record.py", "gymgoal.py")))


def code_digest(folder=None):
    """A digest of the algorithm's code (maxher.py, nets.py, envs.py, and what in tooling/ trains or records a run:
    the config's defaults, the variants, the recipe, the recorder and the Gymnasium adapter): a worker elsewhere must
    train with the same code, and a kept run (a study's progress file, a checkpoint) is trained again once the code
    changes.

    It is the code as Python parses it, without comments and docstrings (ast.unparse of the tree with every
    docstring removed): an edit to the prose, or to the layout of a line, keeps the runs; any change a run could
    see, down to one constant, does not.  ``folder``: where the files of CODE are (default: this repository).
    The files are read at every call; they are parsed again only when their text changed (parsing takes ~0.2 s).
    """
    here = folder or os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sources = []
    for name in CODE:
        with open(os.path.join(here, name), encoding="utf-8") as f:
            sources.append(f.read())
    return _code_digest(tuple(sources))


@functools.lru_cache(maxsize=4)
def _code_digest(sources):
    """code_digest of the texts of CODE's files."""
    import ast
    import hashlib

    digest = hashlib.sha256()
    for source in sources:
        tree = ast.parse(source)
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                    and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
        digest.update(ast.unparse(tree).encode())
    return digest.hexdigest()


class Polled:
    """``stop.is_set`` asked at most once a second (a cluster's event is a round trip; train() polls every step)."""

    def __init__(self, stop, every=1.0):
        self.stop, self.every, self.next, self.value = stop, every, 0.0, False

    def __call__(self):
        import time

        if not self.value and time.monotonic() >= self.next:
            self.value, self.next = bool(self.stop.is_set()), time.monotonic() + self.every
        return self.value


def train_submitted(cfg, digest, stop, checkpoint=None):
    """What an executor's worker runs for one config: ("ok", history), ("failed", why) or ("not started", None)."""
    if stop is not None and stop.is_set():
        return "not started", None  # queued when the sweep was stopped
    if digest != code_digest():
        return "failed", f"maxher.py, nets.py or envs.py on the worker's machine ({platform.node()}) differ from these"
    try:
        return "ok", train_reporting(cfg, Polled(stop) if stop is not None else never, checkpoint)
    except Exception as err:  # noqa: BLE001  (a broken env, say: the run fails, the sweep goes on)
        return "failed", f"{type(err).__name__}: {err}"


STOP_GRACE = 10.0  # seconds after a stop by which a cluster with no live worker gives up its unfinished runs
STOP_LIMIT = 120.0  # ... and one with live workers (they bring their runs back at their last finished episode)
WORKERLESS = 30.0  # seconds a cluster may have no worker at all before its unfinished runs are given up


def _run_on(executor, configs, should_stop, stop, outcomes, checkpoints=lambda cfg: None):
    """run_many's work with an executor: submit every run, hand each over as it arrives, and on a stop set
    ``stop`` (or, without one, stop waiting and cancel what has not started).  A run whose task is cancelled (a
    lost scheduler), or still out after a stop (STOP_GRACE seconds if the cluster has no live worker,
    ``stop.workers()``, else STOP_LIMIT), or WORKERLESS seconds into a cluster without workers, is a failed run:
    it is never silently dropped, and the wait always ends."""
    import concurrent.futures as cf
    import time

    digest = code_digest()
    futures = {executor.submit(train_submitted, cfg, digest, stop, checkpoints(cfg)): i for i, cfg in enumerate(configs)}
    pending, stopping, deadline, alone_since, asked, workers = set(futures), False, None, None, 0.0, -1
    try:
        while pending:
            now = time.monotonic()
            if not stopping and should_stop():
                stopping = True
                if stop is None:  # what has not started never will; what runs is left to the executor's owner
                    break
                stop.set()  # the queued runs return unstarted, the running ones at their last finished episode
                deadline = now + STOP_GRACE
            if hasattr(stop, "workers") and now >= asked + (1 if stopping else 5):  # no worker: no run ever ends
                asked, workers = now, _workers(stop)
                alone_since = (alone_since or now) if workers <= 0 else None  # none, or a scheduler that is silent
            why = _given_up(now, deadline, workers, alone_since, silent=workers < 0 and hasattr(stop, "workers"))
            if why:
                for future in sorted(pending, key=futures.get):
                    outcomes.lost(configs[futures[future]], why)
                break
            done, pending = cf.wait(pending, timeout=0.1, return_when=cf.FIRST_COMPLETED)
            for future in sorted(done, key=futures.get):
                i = futures[future]
                try:
                    status, result = future.result()
                except cf.CancelledError:  # not by us: the scheduler was lost, or the client closed
                    status, result = "failed", "its Dask task was cancelled (the scheduler was lost or restarted)"
                except Exception as err:  # noqa: BLE001  (a worker that died too often: KilledWorker)
                    status, result = "failed", f"{type(err).__name__}: {err}"
                if status == "not started":
                    continue
                if status == "ok":
                    outcomes.finished(i, result)
                else:
                    outcomes.lost(configs[i], " ".join(str(result).split())[:300])
    finally:  # the caller is going (an exception, a stop without ``stop``): nothing left queued
        bounded(lambda: [future.cancel() for future in pending])  # a Dask future's cancel asks its scheduler
    return outcomes.histories()


def _given_up(now, deadline, workers, alone_since, silent):
    """Why _run_on gives up its unfinished runs now, or None; ``silent``: the scheduler did not answer its last
    question (frozen, or its host gone without closing the connection)."""
    if deadline and now >= deadline + (0 if workers <= 0 else STOP_LIMIT - STOP_GRACE):
        return (f"no Dask worker brought it back within {now - deadline + STOP_GRACE:.0f} s of the stop"
                + (" (its scheduler does not answer)" if silent else ""))
    if alone_since and now - alone_since >= WORKERLESS:
        return (f"the Dask scheduler has not answered for {WORKERLESS:g} s" if silent else
                f"the Dask cluster has had no worker for {WORKERLESS:g} s")
    return None


def _workers(stop):
    """``stop.workers()``, the cluster's workers now; -1 (unknown) if the scheduler cannot be asked."""
    try:
        return stop.workers()
    except Exception:  # noqa: BLE001  (a lost scheduler: the cancelled tasks say so)
        return -1


def recorded_config(cfg):
    """The config as a dict of the fields that apply to its task: a maze run records no dim, dt or tolerance."""
    skip = GYM_ONLY if cfg["env"] == "point" else POINT_ONLY
    return {k: v for k, v in cfg.items() if k not in skip}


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
        "failed": hist.get("failed"),
        "collapsed": hist.get("collapsed"),
        "interrupted": hist["interrupted"],
    }


def run_folder(root, strategy, seed):
    """Where one run of a sweep is saved: ROOT/<strategy>/seed<seed>."""
    return os.path.join(root, strategy, f"seed{seed}")


def save_run(hist, folder):
    """Write one run's config, metrics, snapshots, networks and summary into ``folder``.

    summary.json is written last: a folder that has it holds a whole run.
    """
    os.makedirs(folder, exist_ok=True)
    atomic_write_text(os.path.join(folder, "config.json"), json_text(recorded_config(hist["config"])))
    columns = ["episode", *METRICS, "train_success_last10", "train_return_last10"]
    atomic_write_text(os.path.join(folder, "metrics.csv"), metrics_csv(hist, columns))
    snaps = hist["q_snapshots"]
    arrays = {c: hist[c] for c in columns}
    arrays.update(q_episode=snaps["episode"], q_grid=snaps["q"])
    for key in TRUTH:  # the ground truth's measures (tooling/record.py), NaN for a history that has none
        arrays["q_" + key] = snaps.get(key, np.full(len(snaps["episode"]), np.nan))
    if snaps["axes"] is not None:
        arrays.update(q_x=snaps["axes"][0], q_y=snaps["axes"][1])
    atomic_write(os.path.join(folder, "history.npz"), lambda f: np.savez(f, **arrays))
    hist["agent"].actor.save(os.path.join(folder, "actor.npz"))
    hist["agent"].critic.save(os.path.join(folder, "critic.npz"))
    atomic_write_text(os.path.join(folder, "summary.json"), json_text(summarize(hist)))
    if not hist["interrupted"] and os.path.exists(os.path.join(folder, CHECKPOINT)):  # whole: not needed any more
        os.remove(os.path.join(folder, CHECKPOINT))


CHECKPOINT = "checkpoint.pkl"  # a run folder's episode-level checkpoint (tooling.checkpoint.Checkpoint), while it is unfinished


def checkpoint_in(folder, every):
    """The tooling.checkpoint.Checkpoint of the run in ``folder`` (keyed to the code), or None if ``every`` is 0."""
    from tooling.checkpoint import Checkpoint

    return Checkpoint(os.path.join(folder, CHECKPOINT), every, key=code_digest()) if every else None


RUN_FILES = ("config.json", "metrics.csv", "history.npz", "actor.npz", "critic.npz", "summary.json")


def mismatch(folder, cfg, dims):
    """'' if ``folder`` holds a whole, readable, finished run of ``cfg``; else why not, in a few words.

    Checked: every file of a run is there; the metrics and both networks load (the networks with
    the shapes of an agent of ``cfg`` on an env of ``dims`` = (obs_dim, act_dim, goal_dim)); the
    run was not interrupted; its config.json is the plan's config; it has the plan's episodes
    (fewer only if it diverged).
    """
    missing = [name for name in RUN_FILES if not os.path.isfile(os.path.join(folder, name))]
    if missing:
        return f"{missing[0]} is missing"
    hist = load_saved(folder)
    if hist is None:
        return "its history.npz, config.json or summary.json cannot be read"
    if hist["interrupted"]:
        return "it was interrupted"
    cfg = cfg.resolved()
    planned = recorded_config(dataclasses.asdict(cfg))
    for key in sorted(set(planned) | set(hist["config"])):
        if planned.get(key, "(absent)") != hist["config"].get(key, "(absent)"):
            return f"its config.json has {key} = {hist['config'].get(key, '(absent)')!r}, the plan " \
                   f"{planned.get(key, '(absent)')!r}"
    episodes = len(hist["episode"])
    if episodes != cfg.episodes and not (hist["diverged"] and episodes < cfg.episodes):
        return f"it has {episodes} episodes, the plan {cfg.episodes}"
    agent = agent_of(cfg, dims, np.random.default_rng(0))
    try:
        agent.actor.load(os.path.join(folder, "actor.npz"))
        agent.critic.load(os.path.join(folder, "critic.npz"))
    except ValueError as err:
        return str(err)
    return ""


def load_history(folder):
    """Read back what :func:`save_run` wrote (without the networks)."""
    with open(os.path.join(folder, "config.json")) as f:
        config = json.load(f)
    with np.load(os.path.join(folder, "history.npz")) as data:
        hist = {name: data[name] for name in data.files}
    hist["config"] = config
    hist["q_snapshots"] = {"episode": hist.pop("q_episode"), "q": hist.pop("q_grid"),
                           "axes": (hist.pop("q_x"), hist.pop("q_y")) if "q_x" in hist else None}
    for key in TRUTH:
        hist["q_snapshots"][key] = hist.pop("q_" + key, np.zeros(0))
    with open(os.path.join(folder, "summary.json")) as f:
        summary = json.load(f)
    hist.update({k: v for k, v in summary.items() if k.startswith("episodes_to")})
    hist["episodes_to_sustained_90_eval"] = sustained_from(hist["eval_success"])  # also for older folders
    hist["diverged"], hist["interrupted"] = summary.get("diverged"), summary.get("interrupted", False)
    hist["collapsed"], hist["failed"] = summary.get("collapsed"), summary.get("failed")
    return hist


def load_saved(folder):
    """The history saved in ``folder`` (whole or interrupted), or None if nothing readable was saved there."""
    try:
        return load_history(folder)
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile):  # missing, truncated, corrupt
        return None
