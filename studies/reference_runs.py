"""Are the default runs still the same numbers?  Digests of four default runs, against the saved ones.

    python -m studies.reference_runs           # train them, compare with studies/results/reference_runs.json
    python -m studies.reference_runs --write   # train them and save their digests (after a change that is
                                               # meant to move numbers; then regenerate every study too)

The runs are ``train(Config(dim=d, strategy=s))`` for d = 1, 2 and s = max, future: every default.
A digest is the SHA-256 of each metric's float64 bytes (wall time aside: it is the clock), of the
Q snapshots and of the final actor's parameters, so a change of one bit in any of them shows.  The
ground-truth columns are not included: they are opt-in (``RunConfig.ground_truth``, tooling/config.py).

Floating-point results depend on the NumPy and BLAS build and on the processor (a BLAS kernel may
sum in another order), so the file keeps one entry per platform, each saying where and from which code its
digests were made; ``--write`` replaces this machine's entry, or adds one.
"""

import hashlib
import json
import os
import platform
import signal
import sys

import tooling

if __name__ == "__main__":
    tooling.front_door("python -m studies.reference_runs")  # before NumPy: one BLAS thread, a stop is one line

import numpy as np

import nets
from maxher import Config, Parser, never, train
from studies.sweep import probe_writable
from tooling.runs import stop_on_signals

RUNS = [(1, "max"), (1, "future"), (2, "max"), (2, "future")]
SKIP = ("wall_time", "agent", "config", "q_snapshots")
PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "reference_runs.json")


def sha(array):
    return hashlib.sha256(np.ascontiguousarray(array, dtype=np.float64).tobytes()).hexdigest()[:16]


def digest(hist):
    """{name: digest or value} for one history."""
    out = {k: sha(v) if isinstance(v, np.ndarray) else v for k, v in hist.items() if k not in SKIP}
    out["q_snapshots.episode"] = sha(hist["q_snapshots"]["episode"])
    out["q_snapshots.q"] = sha(hist["q_snapshots"]["q"])
    out["actor"] = sha(hist["agent"].actor.params.flat)
    out["critic"] = sha(hist["agent"].critic.params.flat)
    return out


def platform_id():
    """Where a digest was made: what decides the floating-point results besides the code."""
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"].get("openblas configuration", "")
    except (AttributeError, KeyError, TypeError):  # an older NumPy's show_config
        blas = ""
    with open("/proc/cpuinfo") if os.path.exists("/proc/cpuinfo") else open(os.devnull) as f:
        info = dict(line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines() if ":" in line)
    info = {k.strip(): v.strip() for k, v in info.items()}
    # the family and model too: OpenBLAS picks its kernels by them, and "AMD EPYC" names several generations
    return {"numpy": np.__version__, "blas": blas, "processor": info.get("model name") or platform.processor(),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"), "cpu family": info.get("cpu family"),
            "model": info.get("model")}


def current(should_stop=never):
    """{run: digest} of the four runs; None if ``should_stop()`` cut one short."""
    out = {}
    for dim, strategy in RUNS:
        hist = train(Config(dim=dim, strategy=strategy), should_stop=should_stop)
        if hist["interrupted"]:
            return None
        out[f"{dim}D {strategy}"] = digest(hist)
    return out


def differences(saved, now):
    """Lines naming every run and quantity whose digest differs."""
    return [f"{run}: {key} differs" for run in saved for key in saved[run] if saved[run][key] != now[run].get(key)]


def saved_here(path=PATH):
    """The saved entry made on this platform, or None; and every saved entry.  ValueError naming ``path`` and what
    is wrong if it is not a file of digests."""
    try:
        with open(path, "rb") as f:
            entries = json.loads(f.read().decode("utf-8"))["platforms"]
        if not all(isinstance(e["platform"], dict) and isinstance(e["runs"], dict) for e in entries):
            raise TypeError("an entry without its platform and runs")
    except OSError as err:
        raise ValueError(f"{path}: {err.strerror}") from None
    except (ValueError, KeyError, TypeError) as err:  # not UTF-8, not JSON, or not each platform's digests
        raise ValueError(f"{path}: not a file of digests ({type(err).__name__}: {str(err)[:80]})") from None
    now = platform_id()  # an entry saved before the family and model were recorded matches on what it has
    return next((e for e in entries if all(now.get(k) == v for k, v in e["platform"].items())), None), entries


def main(argv=None):
    p = Parser(prog="python -m studies.reference_runs", description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="save the digests instead of comparing with them")
    p.add_argument("--digests", default=os.path.relpath(PATH), help="the file of saved digests")
    args = p.parse_args(argv)
    try:  # before 40 s of training, not after: the saved digests, and with --write whether they can be written
        here, entries = saved_here(args.digests) if os.path.exists(args.digests) or not args.write else (None, [])
    except ValueError as err:
        p.error(str(err))
    if args.write:
        probe_writable(p, "--digests", args.digests)
    with stop_on_signals() as stop:  # Ctrl-C, SIGTERM, SIGHUP: the run in progress stops, one line, nothing written
        now = current(stop.is_set)
    if now is None:
        print(f"{p.prog}: stopped by {signal.Signals(stop.signum).name} before the {len(RUNS)} runs were "
              "done: nothing was compared or written", file=sys.stderr)
        return 128 + stop.signum
    if args.write:
        commit = os.popen("git rev-parse --short HEAD 2>/dev/null").read().strip() or "unknown"
        entry = {"platform": platform_id(), "made with": f"commit {commit}", "runs": now}
        entries = [e for e in entries if e is not here] + [entry]  # this platform's entry replaced, or added
        nets.atomic_write_text(args.digests, tooling.json_text({"platforms": entries}, indent=1))
        print(f"written: {args.digests}")
        return 0
    if here is None:
        print(f"no digests were made on this platform ({platform_id()}); saved: "
              + "; ".join(e["platform"]["processor"] for e in entries))
        return 1
    diff = differences(here["runs"], now)
    for line in diff:
        print(line)
    print(f"{len(RUNS)} default runs: " + ("bit for bit the saved numbers" if not diff else f"{len(diff)} differences")
          + f" ({here['made with']})")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(tooling.run_command("python -m studies.reference_runs", main))
