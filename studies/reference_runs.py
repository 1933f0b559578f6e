"""Are the default runs still the same numbers?  Digests of four default runs, against the saved ones.

    python -m studies.reference_runs           # train them, compare with studies/results/reference_runs.json
    python -m studies.reference_runs --write   # train them and save their digests (after a change that is
                                               # meant to move numbers; then regenerate every study too)

The runs are ``train(Config(dim=d, strategy=s))`` for d = 1, 2 and s = max, future: every default.
A digest is the SHA-256 of each metric's float64 bytes (wall time aside: it is the clock), of the
Q snapshots and of the final actor's parameters, so a change of one bit in any of them shows.  The
ground-truth columns are not included: they are opt-in (``Config.ground_truth``).

Floating-point results depend on the NumPy and BLAS build and on the processor (a BLAS kernel may
sum in another order), so the file records where its digests were made; ``--write`` on another
machine records that machine's.
"""

import argparse
import hashlib
import json
import os
import platform
import sys

import tooling

if __name__ == "__main__":
    tooling.one_blas_thread()  # before NumPy is imported

import numpy as np

import nets
from maxher import Config, train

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
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    return {"numpy": np.__version__, "blas": blas, "processor": cpu or platform.processor(),
            "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE")}


def current():
    return {f"{dim}D {strategy}": digest(train(Config(dim=dim, strategy=strategy))) for dim, strategy in RUNS}


def differences(saved, now):
    """Lines naming every run and quantity whose digest differs."""
    return [f"{run}: {key} differs" for run in saved for key in saved[run] if saved[run][key] != now[run].get(key)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="save the digests instead of comparing with them")
    args = p.parse_args(argv)
    now = current()
    if args.write:
        nets.atomic_write_text(PATH, tooling.json_text({"platform": platform_id(), "runs": now}, indent=1))
        print(f"written: {PATH}")
        return 0
    with open(PATH) as f:
        saved = json.load(f)
    diff = differences(saved["runs"], now)
    for line in diff:
        print(line)
    print(f"{len(RUNS)} default runs: " + ("bit for bit the saved numbers" if not diff else f"{len(diff)} differences")
          + ("" if saved["platform"] == platform_id() else " (the digests were made on another platform: "
             f"{saved['platform']})"))
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
