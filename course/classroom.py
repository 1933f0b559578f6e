"""The classroom: graded exercises in nbgrader's format, a student version, and a grader.

    python course/classroom.py release           # the student version of the exercises
    python course/classroom.py grade SUBMITTED   # every submission in SUBMITTED -> grades.csv

The exercises (course/source/exercises/exercises.ipynb, the teacher's version)
follow nbgrader's conventions, so a teacher who has nbgrader runs its usual
``nbgrader generate_assignment`` and ``nbgrader autograde``.  This file does the
same two steps for a teacher who has not, with nothing beyond what the tests
already need (nbformat, nbclient, ipykernel):

* ``release`` does what nbgrader's ClearSolutions, ClearHiddenTests and
  ClearOutput preprocessors do: code between ``### BEGIN SOLUTION`` and
  ``### END SOLUTION`` becomes ``# YOUR CODE HERE`` / ``raise NotImplementedError()``,
  a written answer becomes ``YOUR ANSWER HERE``, the lines between
  ``### BEGIN HIDDEN TESTS`` and ``### END HIDDEN TESTS`` go, and so do outputs.
* ``grade`` restores the teacher's test cells in each submission (as nbgrader
  does, so that a student cannot edit a check), executes it headless with
  nbclient in a folder of its own, in a process of its own, under a time limit,
  and writes one CSV row per graded cell: student, exercise, points, total, message.

It also holds what the exercises' test cells call: ``checking`` turns any
failure into "not yet: <what is wrong>", and ``unchanged`` catches code that
changes what it should only read.  No answer is in this file.
"""

import argparse
import contextlib
import copy
import csv
import io
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))  # course/
ROOT = os.path.dirname(HERE)  # the repository
SOURCE = os.path.join(HERE, "source", "exercises", "exercises.ipynb")
RELEASE = os.path.join(HERE, "release", "exercises", "exercises.ipynb")
# What a submission's sandbox holds, as (path in the repository, path in the sandbox): the project's
# code the exercises import, laid out as in the repository, and this file beside the notebook.
PROJECT_FILES = (*((f, f) for f in ("maxher.py", "envs.py", "nets.py", "studies/__init__.py", "studies/optimal.py",
                                     "studies/sweep.py")),
                 *((f"tooling/{m}.py",) * 2 for m in ("__init__", "checks", "cli", "gymgoal", "plots", "record", "runs")),
                 ("course/classroom.py", "classroom.py"))
CODE_STUB = "# YOUR CODE HERE\nraise NotImplementedError()"
TEXT_STUB = "YOUR ANSWER HERE"


# ----------------------------------------------------------------------------
# What the exercises' test cells call
# ----------------------------------------------------------------------------
class NotYet(AssertionError):
    """A check that does not pass yet; the message says what is wrong (never the answer)."""


@contextlib.contextmanager
def checking(name):
    """Run a block of checks: any failure, or any error in the student's code, becomes NotYet.

    nbgrader gives a test cell its points when it raises nothing, so a failure
    must still raise -- but as one line that says what is wrong, not a traceback
    from deep inside NumPy.
    """
    try:
        yield
    except NotYet:
        raise
    except NotImplementedError:
        raise NotYet("not yet: there is no answer yet (the cell still raises NotImplementedError)") from None
    except NameError as err:  # most often an answer cell that was not run, or still raises
        raise NotYet(f"not yet: {err} (write your answer in the cell above and run it)") from None
    except AssertionError as err:
        raise NotYet(f"not yet: {err}") from None
    except Exception as err:  # the student's code crashed: say how, and move on
        raise NotYet(f"not yet: your code raised {type(err).__name__}: {err}") from None
    print(f"{name}: these checks pass")


def _arrays(obj, prefix, depth=0):
    """{name: copy} of every NumPy array reachable from obj through attributes, dicts, lists and tuples."""
    import numpy as np

    out = {}
    if isinstance(obj, np.ndarray):
        out[prefix] = obj.copy()
    elif depth < 4 and isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_arrays(v, f"{prefix}[{k!r}]", depth + 1))
    elif depth < 4 and isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.update(_arrays(v, f"{prefix}[{i}]", depth + 1))
    elif depth < 4 and hasattr(obj, "__dict__") and not isinstance(obj, type):
        for k, v in vars(obj).items():
            out.update(_arrays(v, f"{prefix}.{k}", depth + 1))
    return out


def _identities(obj, prefix):
    """{attribute: id} of obj's attributes (to see a network rebound to another)."""
    return {f"{prefix}.{k}": id(v) for k, v in vars(obj).items()} if hasattr(obj, "__dict__") else {}


@contextlib.contextmanager
def unchanged(**objects):
    """Fail (AssertionError) if the block changes any array inside, or rebinds any attribute of, the objects.

    ``with unchanged(agent=agent, episode=ep): student_fn(ep, agent)`` -- for code
    that should only read the agent, the buffer or the episode.
    """
    import numpy as np

    before = {name: (_arrays(obj, name), _identities(obj, name)) for name, obj in objects.items()}
    yield
    for name, obj in objects.items():
        arrays, ids = before[name]
        now_ids = _identities(obj, name)
        for attr, i in ids.items():
            assert now_ids.get(attr) == i, f"your code rebound {attr}; it should only read {name}"
        now = _arrays(obj, name)
        for key, value in arrays.items():
            assert key in now and np.array_equal(now[key], value, equal_nan=True), \
                f"your code changed {key}; it should only read {name}"


def constant_critic_agent(c, gamma=0.5):
    """A 1D agent whose critic and target critic output the constant c everywhere (for by-hand values)."""
    import numpy as np

    from maxher import Agent, Config

    agent = Agent(1, 1, 1, Config(hidden=3, gamma=gamma).resolved(), np.random.default_rng(0))
    for net in (agent.critic, agent.critic_targ):
        net.params.flat[:] = 0.0
        net.params["b2"] = [c]
    return agent


# ----------------------------------------------------------------------------
# release: the student version
# ----------------------------------------------------------------------------
def _nbgrader(cell):
    return cell.get("metadata", {}).get("nbgrader", {})


def _strip_region(source, begin, end, replacement):
    """Replace every region between a ``begin`` line and an ``end`` line (inclusive) by ``replacement``
    (None: by nothing), indented as the begin line.  Returns (new source, number of regions)."""
    out, inside, found = [], False, 0
    for line in source.splitlines():
        if line.strip() == begin:
            inside, found = True, found + 1
            if replacement is not None:
                indent = line[:len(line) - len(line.lstrip())]
                out += [indent + r for r in replacement.splitlines()]
        elif line.strip() == end and inside:
            inside = False
        elif not inside:
            out.append(line)
    if inside:
        raise ValueError(f"a cell opens {begin!r} without closing it with {end!r}")
    return "\n".join(out), found


def student_version(nb):
    """The student version of a teacher's notebook (nbformat NotebookNode), as nbgrader writes it."""
    nb = copy.deepcopy(nb)
    for cell in nb.cells:
        meta = _nbgrader(cell)
        if meta.get("solution"):
            stub = CODE_STUB if cell.cell_type == "code" else TEXT_STUB
            source, found = _strip_region(cell.source, "### BEGIN SOLUTION", "### END SOLUTION", stub)
            cell.source = source if found else stub
        if meta.get("grade") and not meta.get("solution"):
            cell.source, _ = _strip_region(cell.source, "### BEGIN HIDDEN TESTS", "### END HIDDEN TESTS", None)
        for marker in ("### BEGIN SOLUTION", "### BEGIN HIDDEN TESTS"):
            if marker in cell.source:
                raise ValueError(f"{marker} outside a solution or graded test cell: {cell.source[:60]!r}")
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    return nb


def release(source, out):
    import nbformat

    from tooling import atomic_write_text

    nb = student_version(nbformat.read(source, as_version=4))
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    atomic_write_text(out, nbformat.writes(nb))
    return out


# ----------------------------------------------------------------------------
# grade: execute every submission in a sandbox folder, one CSV row per graded cell
# ----------------------------------------------------------------------------
def graded_cells(nb):
    """[(grade_id, points, kind)] of a notebook, kind "auto" (a test cell) or "manual" (a written answer)."""
    out = []
    for cell in nb.cells:
        meta = _nbgrader(cell)
        if meta.get("grade"):
            out.append((meta["grade_id"], float(meta.get("points", 0)), "manual" if meta.get("solution") else "auto"))
    return out


def with_teacher_tests(submission, teacher):
    """The submission with every graded test cell (and every locked cell) put back as the teacher wrote it."""
    theirs = {_nbgrader(c).get("grade_id"): c for c in teacher.cells if _nbgrader(c).get("grade_id")}
    nb = copy.deepcopy(submission)
    for i, cell in enumerate(nb.cells):
        grade_id = _nbgrader(cell).get("grade_id")
        source = theirs.get(grade_id)
        if source is not None and not _nbgrader(source).get("solution"):
            nb.cells[i] = copy.deepcopy(source)
    present = {_nbgrader(c).get("grade_id") for c in nb.cells}
    missing = [g for g in theirs if g not in present]
    if missing:
        raise ValueError(f"the submission lacks the cells {', '.join(missing)}: was it made from the student version?")
    return nb


def _execute(path_in, path_out, timeout):
    """Run a notebook headless (each cell at most ``timeout`` seconds); write what ran, even if it died."""
    import nbclient
    import nbformat

    nb = nbformat.read(path_in, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3", allow_errors=True,
                                     interrupt_on_timeout=True, resources={"metadata": {"path": os.getcwd()}})
    try:
        client.execute()
    finally:
        nbformat.write(nb, path_out)


def outcome(cell):
    """(passed, message) of an executed test cell: its NotYet line, another error, or nothing."""
    errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
    if not errors:
        return (True, "") if cell.get("execution_count") else (False, "this check did not run")
    err = errors[0]
    if err.get("ename") == "NotYet":
        return False, err.get("evalue", "")
    if err.get("ename") in ("KeyboardInterrupt", "CellTimeoutError"):
        return False, "not yet: the check did not finish in time"
    return False, f"not yet: {err.get('ename')}: {err.get('evalue', '')}"


def copy_project(box):
    """The project's files a submission needs (PROJECT_FILES), copied into the folder ``box``."""
    for source, dest in PROJECT_FILES:
        os.makedirs(os.path.dirname(os.path.join(box, dest)), exist_ok=True)
        shutil.copy(os.path.join(ROOT, source), os.path.join(box, dest))


def grade_one(student, path, teacher, timeout, limit):
    """Rows (student, exercise, points, total, message) for one submission, graded in a sandbox."""
    import nbformat

    cells = graded_cells(teacher)
    try:
        nb = with_teacher_tests(nbformat.read(path, as_version=4), teacher)
    except Exception as err:  # not a notebook, or not one of ours
        return [(student, g, 0, pts, f"not gradable: {err}") for g, pts, _ in cells]
    with tempfile.TemporaryDirectory(prefix="grade-") as box:
        copy_project(box)
        nbformat.write(nb, os.path.join(box, "submission.ipynb"))
        env = {**os.environ, "HOME": box, "MPLBACKEND": "Agg", "PYTHONPATH": box}
        proc = subprocess.Popen([sys.executable, os.path.join(box, "classroom.py"), "_execute", "submission.ipynb",
                                 "executed.ipynb", "--timeout", str(timeout)], cwd=box, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        try:
            _, err = proc.communicate(timeout=limit)
            stopped = None if proc.returncode == 0 else f"the notebook stopped: {err.decode()[-300:].strip()}"
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the runner and its kernel
            proc.communicate()
            stopped = f"the notebook did not finish within {limit} s"
        executed = os.path.join(box, "executed.ipynb")
        done = nbformat.read(executed, as_version=4) if os.path.exists(executed) else nb
    by_id = {_nbgrader(c).get("grade_id"): c for c in done.cells}
    rows = []
    for grade_id, points, kind in cells:
        if kind == "manual":
            rows.append((student, grade_id, "", points, "graded by hand"))
            continue
        passed, message = outcome(by_id[grade_id])
        if not passed and message == "this check did not run" and stopped:
            message = f"not yet: {stopped}"
        rows.append((student, grade_id, points if passed else 0, points, message))
    return rows


def submissions(folder):
    """{student: notebook path}: nbgrader's submitted/<student>/<assignment>/<name>.ipynb, or any
    <student>/.../*.ipynb (the first in sorted order)."""
    out = {}
    for student in sorted(os.listdir(folder)):
        root = os.path.join(folder, student)
        if not os.path.isdir(root):
            continue
        found = sorted(os.path.join(d, f) for d, _, files in os.walk(root) for f in files
                       if f.endswith(".ipynb") and ".ipynb_checkpoints" not in d)
        if found:
            out[student] = found[0]
    return out


def grade(folder, source, out, timeout=60, limit=300):
    """Grade every submission in ``folder`` into the CSV ``out``; returns the rows."""
    import nbformat

    from tooling import atomic_write_text

    teacher = nbformat.read(source, as_version=4)
    rows = []
    for student, path in submissions(folder).items():
        rows += grade_one(student, path, teacher, timeout, limit)
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(("student", "exercise", "points", "total", "message"))
    writer.writerows(rows)
    atomic_write_text(out, text.getvalue())
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(prog="classroom.py", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("release", help="write the student version of the exercises")
    r.add_argument("--source", default=SOURCE, help="the teacher's notebook")
    r.add_argument("--out", default=RELEASE, help="where to write the student version")
    g = sub.add_parser("grade", help="grade a folder of submissions into a CSV")
    g.add_argument("submitted", help="a folder with one sub-folder per student, each holding their notebook")
    g.add_argument("--source", default=SOURCE, help="the teacher's notebook (its test cells are the ones run)")
    g.add_argument("--out", default="grades.csv", help="the CSV to write")
    g.add_argument("--timeout", type=int, default=60, help="seconds a cell may run")
    g.add_argument("--limit", type=int, default=300, help="seconds a whole submission may run")
    e = sub.add_parser("_execute", help=argparse.SUPPRESS)
    e.add_argument("notebook")
    e.add_argument("executed")
    e.add_argument("--timeout", type=int, default=60)
    args = p.parse_args(argv)
    if args.command == "_execute":
        _execute(args.notebook, args.executed, args.timeout)
        return 0
    if not os.path.isfile(args.source):
        p.error(f"no teacher's notebook at {args.source}")
    if args.command == "release":
        print(f"student version: {release(args.source, args.out)}")
        return 0
    if not os.path.isdir(args.submitted):
        p.error(f"{args.submitted} is not a folder of submissions")
    start = time.perf_counter()
    rows = grade(args.submitted, args.source, args.out, args.timeout, args.limit)
    students = sorted({r[0] for r in rows})
    print(f"graded {len(students)} submissions in {time.perf_counter() - start:.0f} s: {args.out}")
    return 0


if __name__ == "__main__":
    if os.path.isfile(os.path.join(ROOT, "maxher.py")):  # python course/classroom.py: the project's code, for tooling
        sys.path.insert(1, ROOT)
    sys.exit(main())
