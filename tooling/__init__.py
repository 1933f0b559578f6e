"""The support code of maxher: everything that runs, records, saves, plots or checks, none of it the algorithm.

    cli.py       the command line of maxher.py (flags from Config, run folders, --eval, --resume)
    runs.py      many runs in worker processes, stopping on a signal, run folders saved and loaded
    cluster.py   the same runs on a Dask cluster (--dask; the optional extra distributed)
    record.py    train()'s recording hook: metrics by name, the paper's evaluation, Q snapshots
    checks.py    pre-flight checks before train() allocates: the env's contract, the memory estimate
    plots.py     the paper's Fig. 1-4 over seeds, trajectories
    gymgoal.py   Gymnasium goal envs such as PointMaze (the optional extra)
    walkthrough.py   what experiments.ipynb calls to watch the code at work (Alg. 1's listing, spies, a probe)

and here, imported by all of them:

    one_blas_thread()            call before NumPy is imported, in a script's __main__
    quiet_interrupts(prog)       and this: Ctrl-C while the imports run ends with one line, not a traceback
    atomic_write(path, write)    write a file so that no reader ever sees it half-written
    atomic_write_text(path, s)
    json_text(obj, indent=2)     strict JSON: a NaN or infinity is written as null, never as NaN

This file imports no NumPy, so that a script can call ``one_blas_thread`` first.
"""

import json
import math
import os
import tempfile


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
    """Until the program installs its own handlers, SIGINT ends it with one line and status 130, not with a
    KeyboardInterrupt traceback from inside an import (nothing has been written yet)."""
    import signal
    import sys

    def leave(signum, frame):
        sys.stderr.write(f"{prog}: interrupted before any run started\n")
        os._exit(128 + signum)

    signal.signal(signal.SIGINT, leave)


def atomic_write(path, write):
    """Call ``write(file)`` on a temporary file beside ``path``, then rename it over ``path``.

    A reader, a crash or an interrupt never leaves a half-written ``path``: it
    holds the old contents or the new ones.  The temporary file is removed if
    ``write`` fails.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    except OSError as err:  # an unwritable folder: name the file being written, not the temporary one
        raise OSError(err.errno, err.strerror, path) from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual mode of a new file
        os.replace(tmp, path)
    except OSError as err:  # a full disk, say: name the file being written, not the temporary one
        os.unlink(tmp)
        raise OSError(err.errno, err.strerror, path) from None
    except BaseException:
        os.unlink(tmp)
        raise


def atomic_write_text(path, text):
    """Write ``text`` (UTF-8) to ``path`` atomically, as :func:`atomic_write`."""
    atomic_write(path, lambda f: f.write(text.encode()))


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
