"""A pytest plugin (pytest.ini: ``-p tooling.parallel``): where pytest-xdist is installed (requirements-test.txt,
as CI installs it), the suite runs on one worker process per usable CPU, at most MAX_WORKERS; without it, in one
process, as before.  ``-n N`` on the command line (``-n 0``: one process) overrides it.  Tests marked
``xdist_group`` with one name (the graded class of course/test_classroom.py) run on one worker, so that their
module fixture is made once.

This is the hook pytest documents for adding options before they are parsed (``pytest_load_initial_conftests``);
a conftest.py cannot do it, as the hook runs before conftests load.
"""

import os

MAX_WORKERS = 4  # each worker may run a notebook's kernel or a sweep of 2 processes: a bound on processes and memory


def workers():
    """Worker processes for this machine: its usable CPUs (the affinity mask, as a CI container sets it), capped."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return min(usable, MAX_WORKERS)


def pytest_load_initial_conftests(early_config, parser, args):
    asked = any(a == "-n" or a.startswith(("-n", "--numprocesses", "--dist")) for a in args)
    if early_config.pluginmanager.hasplugin("xdist") and not asked and "PYTEST_XDIST_WORKER" not in os.environ \
            and workers() > 1:
        args[:] = ["-n", str(workers()), "--dist", "loadgroup", *args]  # a marked group stays on one worker
