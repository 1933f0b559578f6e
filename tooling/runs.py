"""Many runs and their folders: sweeps over processes, stopping on a signal, saving and loading.

    run_many(configs, jobs)        train every config in up to ``jobs`` worker processes
    stop_on_signals()              SIGINT and SIGTERM set a flag that train() polls
    save_run / load_history        one run's folder: config.json, metrics.csv, history.npz, networks, summary.json
    recorded_config(cfg)           the fields of a config that apply to its task (what config.json holds)
    by_strategy, run_notes, summarize    grouping and describing runs
"""

import concurrent.futures
import contextlib
import csv
import io
import json
import os
import signal
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from maxher import STRATEGIES, never, train
from tooling import atomic_write, atomic_write_text
from tooling.record import METRICS, sustained_from

# Fields that only the paper's point tasks read, and only the maze envs (README, reference).
POINT_ONLY = ("dim", "dt", "tolerance", "ground_truth")
GYM_ONLY = ("continuing",)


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


def workers_for(jobs, n_runs):
    """Worker processes for n_runs runs: never more than asked, than runs, or than cores."""
    return max(1, min(jobs, n_runs, os.cpu_count() or 1))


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
        "interrupted": hist["interrupted"],
    }


def json_text(obj):
    return json.dumps(obj, indent=2) + "\n"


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
    atomic_write_text(os.path.join(folder, "summary.json"), json_text(summarize(hist)))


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



def load_saved(folder):
    """The history saved in ``folder`` (whole or interrupted), or None if nothing was saved there."""
    try:
        return load_history(folder)
    except (OSError, ValueError, KeyError):
        return None


def by_strategy(histories):
    """Group histories into {strategy: [history, ...]} in registry order."""
    groups = {}
    for h in histories:
        groups.setdefault(h["config"]["strategy"], []).append(h)
    return {s: groups[s] for s in STRATEGIES if s in groups}



def run_notes(hists):
    """'' or '1 diverged, 2 interrupted' for a group of runs."""
    counts = (("diverged", sum(bool(h["diverged"]) for h in hists)),
              ("interrupted", sum(bool(h["interrupted"]) for h in hists)))
    return ", ".join(f"{n} {what}" for what, n in counts if n)

