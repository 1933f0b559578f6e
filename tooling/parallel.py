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
    n = workers()
    if early_config.pluginmanager.hasplugin("xdist") and not asked and "PYTEST_XDIST_WORKER" not in os.environ and n > 1:
        args[:] = ["-n", str(n), "--dist", "loadgroup", *args]  # a marked group stays on one worker


# The longest tests, longest first (seconds on 2 idle cores): started first, they end before the short ones run out,
# instead of one of them starting last on a worker while the other sits idle.  A graded-class test is one of the
# group whose module fixture grades the class (course/test_classroom.py, about 220 s).
LONGEST_FIRST = ("test_notebook_executes_cleanly",  # the walk-through, about 160 s
                 "test_the_nbgrader_route", "test_the_beyond_the_paper_notebook", "test_ctrl_c_keeps_what_ran",
                 "test_interrupted_sweep_saves_what_ran", "test_a_stopped_fetch_push_run_resumes",
                 "test_ctrl_c_stops_a_study", "test_a_notebook_past_its_limit", "ex9_solution",
                 "test_the_hand_out_is_the_core", "test_the_six_files_alone_pass")


def rank(item):
    """Where ``item`` runs in the order: the graded class first, then LONGEST_FIRST's, then the rest as collected."""
    if "graded_class" in getattr(item, "fixturenames", ()):
        return 0
    return next((1 + i for i, name in enumerate(LONGEST_FIRST) if name in item.nodeid), 1 + len(LONGEST_FIRST))


def pytest_collection_modifyitems(session, config, items):
    if "PYTEST_XDIST_WORKER" in os.environ:  # only on xdist's workers, whose collection order the scheduler follows
        items.sort(key=rank)  # stable: each kind keeps its collection order
