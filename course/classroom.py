"""The classroom: graded exercises in nbgrader's format, a student version, and a grader.

    python course/classroom.py release           # the hand-out: student version + the code it imports
    python course/classroom.py grade SUBMITTED --out graded/   # sandboxed, judged outside the kernel

The exercises (course/source/exercises/exercises.ipynb, the teacher's version)
follow nbgrader's conventions, so a teacher who has nbgrader runs its usual
``nbgrader generate_assignment`` and ``nbgrader autograde``.  This file does the
same two steps for a teacher who has not, with nothing beyond what the tests
already need (nbformat, nbclient, ipykernel) and, to grade, util-linux's unshare:

* ``release`` does what nbgrader's ClearSolutions, ClearHiddenTests and
  ClearOutput preprocessors do: code between ``### BEGIN SOLUTION`` and
  ``### END SOLUTION`` becomes ``# YOUR CODE HERE`` / ``raise NotImplementedError()``,
  a written answer becomes ``YOUR ANSWER HERE``, the lines between
  ``### BEGIN HIDDEN TESTS`` and ``### END HIDDEN TESTS`` go, and so do outputs.
* ``grade`` (course/grading.py) rebuilds each submission on the teacher's cells,
  runs it in a sandboxed kernel, and judges every check on the values the
  kernel hands out, in the grader's own process; it writes grades, totals,
  feedback and the written answers to a folder.

It also holds what the exercises' test cells call: ``checking`` turns any
failure into "not yet: <what is wrong>", and ``unchanged`` catches code that
changes what it should only read, and ``judge`` marks the checks the grader
reruns on values.  No answer is in this file.
"""

import contextlib
import copy
import functools
import os
import signal
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))  # course/
ROOT = os.path.dirname(HERE)  # the repository
SOURCE = os.path.join(HERE, "source", "exercises", "exercises.ipynb")
RELEASE = os.path.join(HERE, "release", "exercises")
# The assignment's folder, as nbgrader's source/<assignment>/: the teacher's notebook and, as symbolic links
# into the repository, the code it imports (laid out as in the repository, with this file beside the
# notebook).  nbgrader copies these files into the release and beside every autograded submission; the
# project's release and its grader copy the same list.
HANDOUT = os.path.dirname(SOURCE)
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


# ----------------------------------------------------------------------------
# Judges: checks that read only values, so that the grader can run them outside the student's kernel
# ----------------------------------------------------------------------------
GRADING = "MAXHER_GRADING"  # set in the grader's kernels: every judge call hands its values out
JUDGE_MIME = "application/vnd.maxher.judge+json"
_KINDS = "biufc"  # the array dtypes a judge may receive: booleans, integers and floats, never objects


def judge(fn):
    """Mark ``fn(seen, *case)`` as a judge: a check that reads only ``seen`` (the values the student's
    code produced) and the case's parameters, and recomputes everything else itself.

    In a notebook (a student's, or nbgrader's) a judge simply runs.  In the project's grader
    (``python course/classroom.py grade``) each call also hands ``(seen, *case)`` out of the kernel,
    and the grader runs the teacher's copy of the judge on them in its own process: nothing the
    student's code does to NumPy, to ``checking`` or to the kernel can change the verdict.
    """
    @functools.wraps(fn)
    def call(*args):
        if os.environ.get(GRADING):
            from IPython.display import display

            display({JUDGE_MIME: {"judge": fn.__name__, "args": encode(list(args))}}, raw=True)
        return fn(*args)

    call.judge = fn
    return call


def encode(value, depth=0):
    """JSON-able form of plain data: None, bools, numbers, strings, lists, tuples, dicts with string keys
    and NumPy arrays of booleans or numbers.  Anything else becomes an opaque marker (a judge fails it)."""
    import base64

    import numpy as np

    if depth > 8:
        return {"opaque": "nested too deep"}
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float, np.generic, np.ndarray)) and np.asarray(value).dtype.kind in _KINDS:
        a = np.asarray(value)  # tobytes() is C order whatever the layout (ascontiguousarray would make 0-d 1-d)
        return {"nd": [a.dtype.str, list(a.shape), base64.b64encode(a.tobytes()).decode()],
                "scalar": not isinstance(value, np.ndarray)}
    if isinstance(value, (list, tuple)):
        return {"list" if isinstance(value, list) else "tuple": [encode(v, depth + 1) for v in value]}
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {"dict": [[k, encode(v, depth + 1)] for k, v in value.items()]}
    return {"opaque": type(value).__name__}


class Opaque:
    """What a value that was not plain data decodes to: it equals nothing, and a judge fails on it."""

    def __init__(self, kind):
        self.kind = kind

    def __repr__(self):
        return f"<not plain data: {self.kind}>"


def decode(obj, depth=0):
    """The inverse of ``encode``, strict: it builds only plain data and arrays of the kinds in _KINDS."""
    import base64

    import numpy as np

    if depth > 8:
        raise ValueError("the values are nested too deep")
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if not isinstance(obj, dict) or not obj:
        raise ValueError(f"not an encoded value: {type(obj).__name__}")
    if "nd" in obj:
        dtype_str, shape, data = obj["nd"]
        dtype = np.dtype(str(dtype_str))
        if dtype.kind not in _KINDS or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise ValueError(f"an array of dtype {dtype_str} and shape {shape} is not allowed")
        raw = base64.b64decode(data, validate=True)
        a = np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
        return a[()].item() if obj.get("scalar") else a
    if "list" in obj:
        return [decode(v, depth + 1) for v in obj["list"]]
    if "tuple" in obj:
        return tuple(decode(v, depth + 1) for v in obj["tuple"])
    if "dict" in obj:
        return {str(k): decode(v, depth + 1) for k, v in obj["dict"]}
    if "opaque" in obj:
        return Opaque(str(obj["opaque"])[:40])
    raise ValueError(f"not an encoded value: keys {sorted(obj)[:3]}")


def first_difference(config, free):
    """The first setting of a run's config (a history's ``config``), other than those in ``free``, that
    is not Config's default for its task; None if there is none."""
    import dataclasses

    from maxher import Config

    default = dataclasses.asdict(Config(dim=config.get("dim", 1)).resolved())
    return next((k for k in default if k not in free and config.get(k) != default[k]), None)


def bootstrap_diff_ci(x, y, stat, rng, n_boot=10_000, level=0.95, paired=False):
    """maxher.bootstrap_diff_ci, exercise 9's interval (experiments.ipynb, section 5, shows it): the core is imported
    at the first call, as this module imports nothing of the project when it loads."""
    from maxher import bootstrap_diff_ci as interval

    return interval(x, y, stat, rng, n_boot, level, paired=paired)


def constant_critic_agent(c, gamma=0.5):
    """A 1D agent whose critic and target critic output the constant c everywhere (for by-hand values)."""
    import numpy as np

    from maxher import Agent, Config

    agent = Agent(1, 1, 1, Config(hidden=3, gamma=gamma).resolved(), np.random.default_rng(0))
    agent.critic.make_constant(c), agent.critic_targ.make_constant(c)  # Q = Q' = c everywhere
    return agent


# ----------------------------------------------------------------------------
# release: the student version
# ----------------------------------------------------------------------------
def nbgrader_meta(cell):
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
        meta = nbgrader_meta(cell)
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


def handout_files(folder=HANDOUT):
    """The code the exercises import: every file in the assignment's folder but its notebooks (relative paths)."""
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, dirs, files in os.walk(folder)
                  for f in files if not f.endswith((".ipynb", ".pyc")) and "__pycache__" not in d
                  and ".ipynb_checkpoints" not in d)


def copy_whole(source, target):
    """Copy the file ``source`` to ``target`` atomically: a full disk leaves no half-written ``target``, and the
    OSError names ``target``, the file being written."""
    from nets import atomic_write

    with open(source, "rb") as f:
        data = f.read()
    atomic_write(target, lambda f: f.write(data))


def copy_handout(folder, out):
    """Copy handout_files(folder) into ``out``, laid out the same way: the files the links point at."""
    for rel in handout_files(folder):
        os.makedirs(os.path.dirname(os.path.join(out, rel)), exist_ok=True)
        copy_whole(os.path.join(folder, rel), os.path.join(out, rel))


def read_notebook(source):
    """The teacher's notebook at ``source`` (--source); ValueError naming it if it cannot be read or is not one."""
    import nbformat

    try:
        with open(source, "rb") as f:
            return nbformat.reads(f.read().decode("utf-8"), as_version=4)
    except OSError as err:
        raise ValueError(f"--source {source}: {err.strerror}") from None
    except (ValueError, TypeError, KeyError, AttributeError) as err:  # not UTF-8, not JSON, JSON but not a notebook
        raise ValueError(f"--source {source} is not a notebook ({type(err).__name__}: {str(err)[:120]})") from None


def release(source, out):
    """Write the hand-out to the folder ``out``: the student version of ``source``, the code it imports
    (copies of handout_files()) and ``experiments.ipynb``, the walk-through the exercises cite (§N)."""
    import nbformat

    from nets import atomic_write_text

    nb = student_version(read_notebook(source))
    copy_handout(os.path.dirname(os.path.abspath(source)), out)
    copy_whole(os.path.join(ROOT, "experiments.ipynb"), os.path.join(out, "experiments.ipynb"))
    atomic_write_text(os.path.join(out, os.path.basename(source)), nbformat.writes(nb))
    return out


def graded_cells(nb):
    """[(grade_id, points, kind)] of a notebook, kind "auto" (a test cell) or "manual" (a written answer)."""
    out = []
    for cell in nb.cells:
        meta = nbgrader_meta(cell)
        if meta.get("grade"):
            out.append((meta["grade_id"], float(meta.get("points", 0)), "manual" if meta.get("solution") else "auto"))
    return out


def main(argv=None):
    from maxher import STOP_SIGNALS, Parser  # Parser: one line and status 2 for a mistake, as python maxher.py

    previous = {s: signal.signal(s, stop) for s in STOP_SIGNALS}  # a stop, from the first line to the last, ends
    # the command in one line (Stopped, below)
    p = Parser(prog="classroom.py", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("release", help="write the hand-out: the student version and the code it imports")
    r.add_argument("--source", default=SOURCE, help="the teacher's notebook")
    r.add_argument("--out", default=RELEASE, help="the folder to write the hand-out to")
    g = sub.add_parser("grade", help="grade a folder of submissions (one folder per student)")
    g.add_argument("submitted", help="a folder with one sub-folder per student, each holding their notebook")
    g.add_argument("--source", default=SOURCE, help="the teacher's notebook (its checks and judges are the ones run)")
    g.add_argument("--out", default="graded", help="the folder to write grades, totals, feedback and written answers to")
    g.add_argument("--timeout", type=int, default=120, help="seconds a cell may run (default 120)")
    g.add_argument("--limit", type=int, default=600, help="seconds a whole submission may run (default 600)")
    g.add_argument("--memory", default="4G", help="memory per submission, its processes and in-memory folders "
                   "together (a cgroup), e.g. 4G or 1500M (default 4G)")
    g.add_argument("--jobs", type=int, default=1, help="submissions graded at once (at most the usable CPUs)")
    g.add_argument("--marks-only", action="store_true",
                   help="do not run anything: merge OUT/marks.csv into OUT/totals.csv and the feedback")
    work = "the command"
    try:
        import grading  # first: the handlers below name its WorkerDied

        args = p.parse_args(argv)
        work = "the hand-out was written: release again" if args.command == "release" else \
            "the grading was complete: grade again"
        if not os.path.isfile(args.source):
            p.error(f"no teacher's notebook at {args.source}")
        if args.command == "release":
            writable(args.out)
            print(f"hand-out: {release(args.source, args.out)}")
            return 0
        if args.marks_only:
            if not os.path.isfile(os.path.join(args.out, "grades.csv")):
                p.error(f"{args.out} holds no grades.csv: grade the class first")
            totals = grading.write_totals(args.out)
            print(f"totals for {len(totals)} students: {os.path.join(args.out, 'totals.csv')}")
            return 0
        memory = parse_size(args.memory)
        for name in ("timeout", "limit", "jobs"):
            if getattr(args, name) < 1:
                p.error(f"--{name} must be at least 1, not {getattr(args, name)}")
        if not os.path.isdir(args.submitted):
            p.error(f"{args.submitted} is not a folder of submissions")
        problem = grading.sandbox_problem()
        if problem:
            p.error(f"{problem}; grade in a Linux container, or with nbgrader (course/README.md)")
        writable(args.out)  # before the class is graded, not after
        start = time.perf_counter()
        results = grading.grade(args.submitted, args.source, args.out, args.timeout, args.limit, memory, args.jobs)
    except Stopped as err:  # (nbclient, which takes SIGINT and SIGTERM over, runs only in the grading workers)
        print(f"classroom.py: stopped by {signal.Signals(err.signum).name} before {work} (no file is "
              "half-written)", file=sys.stderr)
        return 128 + err.signum
    except ValueError as err:
        p.error(str(err))
    except OSError as err:  # a disk that fills as the grades or the hand-out are written: each file is whole
        p.error(f"cannot write {err.filename}: {err.strerror}")
    except grading.WorkerDied as err:
        print(f"classroom.py: failed: {err}", file=sys.stderr)
        return 1
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"{grading.summary_line(results)}; in {time.perf_counter() - start:.0f} s: "
          f"{os.path.join(args.out, 'totals.csv')}, grades.csv, feedback/, written/ (enter marks in marks.csv, "
          f"then --marks-only)")
    return 0


def writable(folder):
    """ValueError unless ``folder`` is a folder this process can write in, or could make one (nothing is left)."""
    near = os.path.abspath(folder)
    while not os.path.exists(near):  # the nearest folder that exists, where the first write would go
        near = os.path.dirname(near)
    if not os.path.isdir(near):
        raise ValueError(f"cannot write to {folder}: {near} is not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(dir=near))
    except OSError as err:
        raise ValueError(f"cannot write to {folder}: {err.strerror} (in {near})") from None


class Stopped(BaseException):
    """A stop signal (Ctrl-C, SIGTERM, SIGHUP) reached the grader (a BaseException, as KeyboardInterrupt: no
    ``except Exception`` takes it for an error of the notebook's)."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def stop(signum, frame):
    """The grader's handler of the stop signals: Stopped, wherever the grading is."""
    raise Stopped(signum)


def parse_size(text):
    """Bytes of '4G', '1500M', '4096K' or a plain number of bytes; ValueError otherwise (at least 256M)."""
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    t = str(text).strip().upper().removesuffix("B")
    try:
        size = int(float(t[:-1]) * units[t[-1]]) if t and t[-1] in units else int(t)
    except (ValueError, KeyError, OverflowError):  # OverflowError: infG
        raise ValueError(f"--memory {text!r} is not a size such as 4G or 1500M") from None
    if size < 256 << 20:
        raise ValueError(f"--memory {text} is too small for a Python kernel with NumPy (at least 256M)")
    return size


if __name__ == "__main__":
    if os.path.isfile(os.path.join(ROOT, "maxher.py")):  # python course/classroom.py: the project's code, for tooling
        sys.path.insert(1, ROOT)
    code = main()
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # ended: a stop now would only interrupt the exit
        signal.signal(s, signal.SIG_IGN)
    sys.exit(code)
