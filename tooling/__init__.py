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

    front_door(prog)             first in a command's __main__, before NumPy is imported: one BLAS thread, and a
                                 stop while the imports run ends with one line, not a traceback
    run_command(prog, main)      last, in sys.exit(): main() behind the stop and error path of python maxher.py
    json_text(obj, indent=2)     strict JSON: a NaN or infinity is written as null, never as NaN

This file imports no NumPy, so that a script can call ``front_door`` first.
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


STOP_SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP")  # maxher.STOP_SIGNALS by name: this file imports no NumPy


def front_door(prog):
    """The first call of every command of the studies and the course, in its ``__main__`` before NumPy is imported:
    one BLAS thread per process, and until run_command takes over, SIGINT, SIGTERM and SIGHUP end it with one line
    and status 128 + the signal, not with a KeyboardInterrupt traceback from inside an import (nothing is written)."""
    import signal
    import sys

    one_blas_thread()

    def leave(signum, frame):
        sys.stderr.write(f"{prog}: stopped by {signal.Signals(signum).name} before anything was written\n")
        os._exit(128 + signum)

    for name in STOP_SIGNALS:
        signal.signal(getattr(signal, name), leave)


class Stopped(BaseException):
    """A stop signal reached a command outside its runs (a BaseException, as KeyboardInterrupt is)."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def run_command(prog, main):
    """``main()``'s exit status (for sys.exit), behind the front door that every study and course command shares with
    python maxher.py: a bad flag or input is main's one line and status 2 (maxher.Parser); a file that cannot be
    written or read after all (a full disk: the probes before the work find the rest) is one line naming it and
    status 2; a stop (Ctrl-C,
    SIGTERM, SIGHUP) is one line and 128 + the signal, every file whole.  Within a study's runs, train_groups stops
    them and says what is kept; a second stop while the first one ends the command is absorbed.
    """
    import signal
    import sys

    stops = []

    def stop(signum, frame):
        if not stops:  # the first: unwind main; later ones (a flood of Ctrl-C) must not interrupt the unwinding
            stops.append(signum)
            raise Stopped(signum)

    for name in STOP_SIGNALS:
        signal.signal(getattr(signal, name), stop)
    try:
        code = main()
    except (Stopped, KeyboardInterrupt) as err:  # KeyboardInterrupt: a library put Python's own handler back
        signum = getattr(err, "signum", signal.SIGINT)
        sys.stderr.write(f"{prog}: stopped by {signal.Signals(signum).name}: every file it wrote is whole, and a "
                         "file it had not finished was not written\n")
        code = 128 + signum
    except OSError as err:  # found after the work: a full disk, or a file taken away meanwhile
        sys.stderr.write(f"{prog}: error: {err.filename or 'a file'}: {err.strerror or err}\n")
        code = 2
    except SystemExit as err:  # main's own one line (Parser.error, a study stopped in its runs)
        code = err.code
    for name in STOP_SIGNALS:  # the command has ended: a stop now would only interrupt the interpreter's exit
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    return code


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
