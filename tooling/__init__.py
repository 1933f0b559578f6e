"""The support code of maxher: everything that runs, records, saves, plots or checks, none of it the algorithm.

    config.py      RunConfig: maxher.Config plus the fields of other tasks, the recipe, the variants, the ground truth
    variants.py    the strategies beyond the paper (max-soft, max-future, future+max), registered into STRATEGIES
    cli.py         the command line of maxher.py (flags from RunConfig, run folders, --eval, --resume)
    runs.py        many runs in worker processes, stopping on a signal, run folders saved and loaded
    cluster.py     the same runs on a Dask cluster (--dask; the optional extra distributed)
    record.py      RunRecorder: maxher.Recorder on any goal env, plus the critic against Q* (ground_truth)
    checks.py      checked_train, the guarded entry point: envs by name, the Guard, the env's contract, the memory
    recipe.py      OpenAI baselines' recipe, which train() calls at Alg. 1's points (train(cfg, recipe=...))
    checkpoint.py  episode-level checkpoints of one run, which --resume goes on from (train(cfg, checkpoint=...))
    plots.py       the paper's Fig. 1-4 over seeds, trajectories
    gymgoal.py     Gymnasium goal envs such as PointMaze (the optional extra), and rollouts() on any goal env
    optimal.py     the closed-form Q* and fewest steps of the paper's tasks (the ground truth)

and here, imported by all of them:

    one_blas_thread()            call before NumPy is imported, in a script's __main__
    quiet_interrupts(prog)       and this: a stop while the imports run ends with one line, not a traceback
    json_text(obj, indent=2)     strict JSON: a NaN or infinity is written as null, never as NaN

This file imports no NumPy, so that a script can call ``one_blas_thread`` first.
"""

import json
import math
import os


def one_blas_thread():
    """One BLAS thread per process, unless the user chose otherwise.

    The matrices here are tiny (threads only add overhead) and seed sweeps run
    one process per core; with two workers on two cores, OpenBLAS's spinning
    threads made runs several times slower.  Takes effect only if called before
    NumPy is first imported.
    """
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def quiet_interrupts(prog):
    """Until the program installs its own handlers, SIGINT, SIGTERM and SIGHUP end it with one line and status 128 +
    the signal, not with a KeyboardInterrupt traceback from inside an import (nothing has been written yet)."""
    import signal
    import sys

    def leave(signum, frame):
        sys.stderr.write(f"{prog}: stopped by {signal.Signals(signum).name} before any run started\n")
        os._exit(128 + signum)

    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, leave)


def finite_or_none(obj):
    """``obj`` with every float that is NaN or infinite replaced by None, through dicts, lists and tuples."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def json_text(obj, indent=2):
    """``obj`` as strict JSON text (NaN and infinities as null, which every JSON reader accepts), with a newline."""
    return json.dumps(finite_or_none(obj), indent=indent, allow_nan=False) + "\n"
