"""The project's grader: every submission run in a sandbox, every check judged outside it.

    python course/classroom.py grade SUBMITTED --out graded/ [--jobs N] [--memory 4G]
    python course/classroom.py grade SUBMITTED --out graded/ --marks-only   # after filling graded/marks.csv

How a grade is made, and why it means what it says:

1. Every submission is read into memory before anything runs, and rebuilt on the teacher's
   notebook as nbgrader does: the teacher's cells in the teacher's order, the student's answer in
   each answer cell (matched by ``grade_id``), the student's own extra cells where they were.  A
   deleted, moved or renamed check cell is therefore back; a check the student edited is the
   teacher's again.
2. The notebook runs in a Jupyter kernel inside a Linux sandbox (user, mount and PID namespaces,
   ``unshare``): the whole file system is read-only; the repository, the submissions, the output
   folder and the teacher's notebook are hidden under empty folders; the kernel works in a private
   folder in memory; it sees only its own processes, all of which die with it; and its processes and
   in-memory folders together have a memory limit (``--memory``, a cgroup: memory_cgroup).  nbclient drives the kernel from a grading worker, outside it, so
   what ran is read from the kernel's messages, cell by cell, and kept when a later cell hangs or
   the kernel dies.
3. A check cell's verdict is *not* taken from the kernel.  Each check hands the values the
   student's code produced to a *judge* (``classroom.judge``); the grader reruns the teacher's copy
   of every judge on those values in its own process.  A cell passes only when its judges were
   called with the same cases as the teacher's own notebook, all of them passed here, and the
   kernel reported no error in it.  Patching NumPy, ``checking`` or the kernel can make the student's
   kernel say anything, but it cannot make the grader's NumPy agree with a wrong value.
"""

import ast
import concurrent.futures
import contextlib
import copy
import csv
import ctypes
import io
import json
import multiprocessing
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time

import classroom
from classroom import GRADING, JUDGE_MIME, NotYet, graded_cells, nbgrader_meta

ASSIGNMENT = "exercises"
CELL_OUTPUT_CAP = 1_000_000  # characters of output kept per cell: a cell that prints more is cut there, alone
OUTPUT_CAP = 20_000_000  # characters kept over a notebook's other cells (a memory bound); check cells keep theirs
PASSED = "these checks pass"


# ----------------------------------------------------------------------------
# Reading a class: every submission in memory before anything runs
# ----------------------------------------------------------------------------
SUBMISSION_LIMIT = 20 << 20  # bytes of a submitted notebook the grader reads at most


LOG_LIMIT = 1 << 20  # bytes of the sandbox's write log the grader reads at most


def read_regular(path, limit):
    """(at most ``limit`` + 1 bytes of the regular file ``path``, None), or (None, why not): a link is never
    followed, a FIFO or a device never opened to block (what a submission made, or put in the place of a file)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as err:  # ELOOP: a link, whatever it points at
        return None, f"not a regular file (a link?) ({err.strerror})"
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            return None, "not a regular file (a FIFO, a device or a folder)"
        return f.read(limit + 1), None


def read_submission(path):
    """(the notebook's bytes, None), or (None, why not) for one the grader does not read: a link (never followed),
    a FIFO or a device (never opened to block), a file larger than SUBMISSION_LIMIT (never read past it)."""
    name = os.path.basename(path)
    data, why = read_regular(path, SUBMISSION_LIMIT)
    if data is None:
        return None, f"{name} is {why}, so it was not read"
    if len(data) > SUBMISSION_LIMIT:
        return None, f"{name} is larger than {SUBMISSION_LIMIT >> 20} MB, so it was not read"
    return data, None


def read_class(folder, assignment=ASSIGNMENT):
    """{student: (notebook path, its bytes or None, [warnings])} for every student folder: one whose notebook the
    grader does not read (none there, a link, a FIFO, too large; read_submission) has None and says why last.

    With several notebooks, the one named like the assignment is graded and the others are named in a
    warning; without one so named, the first in sorted order is, with a warning saying so."""
    out = {}
    for student in sorted(os.listdir(folder)):
        root = os.path.join(folder, student)
        if os.path.islink(root):  # a student folder that is a link: never followed (another's folder, the teacher's)
            out[student] = (None, None, [f"flagged: the folder {student} is a link, so it was not read"])
            continue
        if not os.path.isdir(root):
            continue
        found = sorted(os.path.relpath(os.path.join(d, f), root) for d, _, files in os.walk(root) for f in files
                       if f.endswith(".ipynb") and ".ipynb_checkpoints" not in d)
        if not found:
            out[student] = (None, None, ["the folder holds no notebook"])
            continue
        named = [f for f in found if os.path.basename(f) == f"{assignment}.ipynb"]
        chosen = min(named, key=lambda f: (f.count(os.sep), f)) if named else found[0]
        warnings = []
        if len(found) > 1:
            others = ", ".join(f for f in found if f != chosen)
            why = "" if named else f" (none is named {assignment}.ipynb)"
            warnings.append(f"graded {chosen}{why}; also in the folder: {others}")
        raw, why = read_submission(os.path.join(root, chosen))
        if why and os.path.islink(os.path.join(root, chosen)):  # another's notebook, the teacher's: a flag
            why = f"flagged: {why}"
        out[student] = (chosen, raw, warnings + ([why] if why else []))
    return out


HIDDEN = ("### BEGIN HIDDEN TESTS", "### END HIDDEN TESTS")  # nbgrader's markers of a check cell's hidden part


def without_hidden_judges(source):
    """A check cell as the student's kernel runs it: each judge defined between the hidden-test markers keeps its
    name, so that the cell's calls hand the student's values to the grader as before, but not its body (its
    asserts and the values they expect), which the grader runs from the teacher's notebook in its own process.
    A hook the student installs in the kernel (IPython's pre_run_cell) sees no hidden check."""
    lines = source.split("\n")
    marks = [i for i, line in enumerate(lines) if line.strip() in HIDDEN]
    if len(marks) != 2:
        return source
    begin, end = marks
    cut = []
    for node in ast.parse("\n".join(lines[begin + 1:end])).body:
        if isinstance(node, ast.FunctionDef) and any(getattr(d, "id", None) == "judge" for d in node.decorator_list):
            cut.append((begin + node.body[0].lineno, begin + node.end_lineno, node.body[0].col_offset))
    for first, last, indent in reversed(cut):  # 1-based lines of the region: its lines[begin + n]
        lines[first:last + 1] = [" " * indent + "return None  # the grader runs this judge itself, from the teacher's copy"]
    return "\n".join(lines)


def rebuild(submission, teacher):
    """The submission on the teacher's skeleton: (notebook, [notes]).

    Teacher's cells in the teacher's order; each answer cell's source from the submission's cell of
    the same ``grade_id`` (the release's stub when it is missing); every cell the student added,
    after the teacher's cell it followed."""
    import nbformat

    theirs, bonus = {}, []
    extras = {}  # the grade_id of the teacher's cell an extra cell followed ("" = the top) -> cells
    known = {nbgrader_meta(c).get("grade_id") for c in teacher.cells} - {None}
    anchor = ""
    for cell in submission.cells:
        grade_id = nbgrader_meta(cell).get("grade_id")
        if grade_id in known:
            theirs.setdefault(grade_id, cell)
            anchor = grade_id
        elif cell.cell_type in ("code", "markdown"):
            extra = copy.deepcopy(cell)
            claimed = extra.metadata.pop("nbgrader", None)  # a renamed cell is the student's own, never a check
            if isinstance(claimed, dict) and claimed.get("grade"):
                bonus.append(f"flagged: a cell of the student's own ({str(grade_id)[:40] or 'no grade_id'}) claims "
                             f"{str(claimed.get('points', 0))[:20]} points by its nbgrader metadata; it earns none")
            extras.setdefault(anchor, []).append(extra)
    stub = classroom.student_version(teacher)
    notes = bonus
    def kernel(nb):  # the kernelspec's name (a hand-edited one may be anything)
        spec = nb.metadata.get("kernelspec")
        return spec.get("name") if isinstance(spec, dict) else spec

    if kernel(submission) not in (None, kernel(teacher)):  # (another name for a Python kernel, often: not a flag)
        notes.append(f"note: the notebook's kernel was changed to {str(kernel(submission))[:40]!r}; it was run "
                     f"with the teacher's ({kernel(teacher)!r})")
    order = [g for g in (nbgrader_meta(c).get("grade_id") for c in submission.cells) if g in known]
    if order != [g for g in (nbgrader_meta(c).get("grade_id") for c in teacher.cells) if g in set(order)]:
        notes.append("flagged: cells were moved; graded in the teacher's order")
    nb = nbformat.v4.new_notebook(metadata=copy.deepcopy(teacher.metadata))
    nb.cells = list(map(copy.deepcopy, extras.get("", [])))
    for mine, blank in zip(teacher.cells, stub.cells):
        meta = nbgrader_meta(mine)
        grade_id = meta.get("grade_id")
        if meta.get("solution"):
            answer = theirs.get(grade_id)
            if answer is None:
                notes.append(f"the answer cell {grade_id} was missing: graded as blank")
            cell = copy.deepcopy(blank)
            cell.source = answer.source if answer is not None else blank.source
        else:
            if grade_id and meta.get("grade") and grade_id not in theirs:
                notes.append(f"the check cell {grade_id} was missing: restored from the teacher's notebook")
            elif grade_id in theirs and theirs[grade_id].source != blank.source:
                notes.append(f"flagged: the cell {grade_id} was edited; the teacher's was run")
            cell = copy.deepcopy(mine)
            if cell.cell_type == "code":
                cell.outputs, cell.execution_count = [], None
                if meta.get("grade"):
                    cell.source = without_hidden_judges(cell.source)
        given, released = nbgrader_meta(theirs[grade_id]) if grade_id in theirs else {}, nbgrader_meta(blank)
        if grade_id in theirs and given != released:
            edited = sorted(k for k in set(released) | set(given) if released.get(k) != given.get(k))
            notes.append(f"flagged: the nbgrader metadata of {grade_id} was edited ({', '.join(map(str, edited))}); "
                         "the teacher's was used")
        nb.cells.append(cell)
        nb.cells += list(map(copy.deepcopy, extras.get(grade_id, []) if grade_id else []))
    return nb, notes


# ----------------------------------------------------------------------------
# The sandbox
# ----------------------------------------------------------------------------
_MS_RDONLY, _MS_NOSUID, _MS_NODEV, _MS_NOEXEC, _MS_REMOUNT, _MS_BIND = 1, 2, 4, 8, 32, 4096
_MS_NOATIME, _MS_NODIRATIME, _MS_RELATIME = 1024, 2048, 1 << 21


def _mount(source, target, fstype=None, flags=0, data=None):
    libc = ctypes.CDLL(None, use_errno=True)
    enc = (lambda s: s.encode() if s is not None else None)
    if libc.mount(enc(source), enc(target), enc(fstype), flags, enc(data)) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"mount {target}: {os.strerror(err)}")


def folder_bytes(folder):
    """The disk space the files under ``folder`` take (links not followed; a sparse file counts what it holds)."""
    total = 0
    for where, _, files in os.walk(folder):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(where, name)).st_blocks * 512
    return total


def _kept_flags(path):
    """The per-mount flags a remount must repeat (a user namespace may not clear them)."""
    f = os.statvfs(path).f_flag
    flags = f & (_MS_NOSUID | _MS_NODEV | _MS_NOEXEC | _MS_NOATIME | _MS_NODIRATIME)
    return flags | (_MS_RELATIME if f & 4096 else 0)


PRIVATE = ("/tmp", "/dev/shm")  # the sandbox's own, in memory: writable scratch (multiprocessing needs /dev/shm)
SOCKETS_LIMIT = 100 << 20  # bytes the notebook may put in the kernel's connection folder, which is on the host's disk
SEALED = ("/run",)  # empty in the sandbox: the host's Unix sockets live there (D-Bus, a container runtime's), and
# connecting to a socket file needs no writable file system; nothing a notebook needs is there


def jail(box, hide, memory, argv, keep=(), sockets=None):
    """Inside ``unshare --user --map-root-user --mount --pid --net --fork --mount-proc``: make the file system
    read-only, empty SEALED's folders, hide ``hide`` under empty folders, give the kernel ``box`` in memory (a copy of the
    folder the grader prepared), drop the namespace's root, limit memory, and exec ``argv``.  The folders of
    ``keep`` (the interpreter's) stay visible, read-only, even under PRIVATE's folders; ``sockets``, the folder
    of the kernel's Unix sockets, stays writable: the network namespace has no interface but an unconfigured
    loopback, so the grader and the kernel talk over files."""
    import resource

    staged = os.open(box, os.O_RDONLY)
    under_private = lambda p: any(p == d or p.startswith(d + os.sep) for d in PRIVATE + SEALED)  # noqa: E731
    shown = [(p, os.open(p, os.O_PATH)) for p in sorted(set(keep)) if under_private(p) and os.path.isdir(p)]
    shown += [(sockets, os.open(sockets, os.O_PATH))] if sockets else []
    for line in open("/proc/self/mounts"):
        point = line.split()[1].replace("\\040", " ")
        if point == "/proc" or point.startswith("/proc/"):
            continue
        with contextlib.suppress(OSError):  # a mount we may not remount stays as it was (docs: the sandbox)
            _mount(None, point, None, _MS_REMOUNT | _MS_BIND | _MS_RDONLY | _kept_flags(point))
    for sealed in SEALED:  # first: /dev/shm may be a link into /run (made again in the empty one, below)
        if os.path.isdir(sealed):
            _mount("tmpfs", sealed, "tmpfs", _MS_NOSUID | _MS_NODEV | _MS_NOEXEC, "size=64k")
    size = f"size={max(64 << 20, memory // 4)}"
    for private in PRIVATE:
        if os.path.isdir(private) or os.path.islink(private):
            os.makedirs(os.path.realpath(private), exist_ok=True)
            _mount("tmpfs", private, "tmpfs", _MS_NOSUID | _MS_NODEV, size)
    for sealed in SEALED:  # and read-only
        if os.path.isdir(sealed):
            _mount(None, sealed, None, _MS_REMOUNT | _MS_RDONLY | _MS_NOSUID | _MS_NODEV | _MS_NOEXEC, "size=64k")
    for path, fd in shown:  # back in sight under the private folders: an interpreter in /tmp, the kernel's sockets
        os.makedirs(path, exist_ok=True)
        _mount(f"/proc/self/fd/{fd}", path, None, _MS_BIND)  # a bind keeps the source's read-only flag:
        writable = 0 if path == sockets else _MS_RDONLY  # set it as wanted
        _mount(None, path, None, _MS_REMOUNT | _MS_BIND | writable | _kept_flags(path))
        os.close(fd)
    for path in hide:
        if os.path.isdir(path):
            _mount("tmpfs", path, "tmpfs", _MS_NOSUID | _MS_NODEV, "size=64k")
        elif os.path.lexists(path):
            _mount("/dev/null", path, None, _MS_BIND)
    os.makedirs(box, exist_ok=True)
    _mount("tmpfs", box, "tmpfs", _MS_NOSUID | _MS_NODEV, size)
    shutil.copytree(f"/proc/self/fd/{staged}", box, dirs_exist_ok=True)
    os.close(staged)
    # A second user namespace, in which the kernel is an ordinary user: the mounts above are locked for
    # it, so it can neither undo them nor remount anything writable.
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.unshare(0x10000000) != 0:  # CLONE_NEWUSER
        raise OSError(ctypes.get_errno(), "unshare(CLONE_NEWUSER)")
    for name, text in (("setgroups", "deny"), ("uid_map", "1000 0 1"), ("gid_map", "1000 0 1")):
        with open(f"/proc/self/{name}", "w") as f:
            f.write(text)
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    resource.setrlimit(resource.RLIMIT_FSIZE, (SOCKETS_LIMIT, SOCKETS_LIMIT))  # no file past it: a write fails
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # with EFBIG, rather than killing the kernel
    os.chdir(box)
    if sockets:  # for the kernel's WATCH_WRITES only (the jail's own writes above are the grader's)
        os.environ["MAXHER_GRADING_LOG"] = os.path.join(sockets, "writes.log")
    os.execvp(argv[0], argv)


CGROUPS = "/sys/fs/cgroup"
# What runs first in a submission's sandbox: it moves itself into the submission's cgroup (the file argv[1]),
# so that every process started after it is there too, and becomes the rest of its command line.
ENTER_CGROUP = "import os, sys; open(sys.argv[1], 'w').write(str(os.getpid())); os.execvp(sys.argv[2], sys.argv[2:])"


def memory_controller():
    """(the folder of this process's memory cgroup, cgroup version 1 or 2), under which a submission gets one of its
    own; ValueError saying why there is none (a cgroup v2 parent must have delegated its memory controller)."""
    with open("/proc/self/cgroup") as f:
        lines = [line.rstrip("\n").split(":", 2) for line in f]
    for _, controllers, path in lines:
        if "memory" in controllers.split(","):
            return os.path.join(CGROUPS, "memory", path.lstrip("/")), 1
    for number, _, path in lines:
        own = os.path.join(CGROUPS, path.lstrip("/"))
        if number == "0" and os.path.exists(os.path.join(own, "cgroup.subtree_control")):
            with open(os.path.join(own, "cgroup.subtree_control")) as f:
                if "memory" in f.read().split():
                    return own, 2
            raise ValueError(f"the cgroup {own} has not delegated its memory controller (cgroup.subtree_control)")
    raise ValueError("this machine has no memory cgroup controller")


@contextlib.contextmanager
def memory_cgroup(memory):
    """A cgroup for one submission, limited to ``memory`` bytes: the memory of all its processes together and of
    its in-memory folders (tmpfs pages are charged to the process that writes them), no swap.  Yields (the file a
    process writes its pid into to join, oom_kills(): how many of its processes the limit has killed so far); at
    the end whatever is left in it is killed and it is removed."""
    parent, version = memory_controller()
    group = os.path.join(parent, f"maxher-grade-{os.getpid()}-{os.urandom(4).hex()}")
    os.mkdir(group)
    try:
        limit, swap, events = {1: ("memory.limit_in_bytes", "memory.memsw.limit_in_bytes", "memory.oom_control"),
                               2: ("memory.max", "memory.swap.max", "memory.events")}[version]
        with open(os.path.join(group, limit), "w") as f:
            f.write(str(memory))
        if os.path.exists(os.path.join(group, swap)):  # v1: memory and swap together; v2: swap alone
            with open(os.path.join(group, swap), "w") as f:
                f.write(str(memory) if version == 1 else "0")

        def oom_kills():
            with open(os.path.join(group, events)) as f:
                return sum(int(line.split()[1]) for line in f if line.startswith("oom_kill "))

        yield os.path.join(group, "cgroup.procs"), oom_kills
    finally:
        for _ in range(100):  # the sandbox's PID namespace dies with its first process: this is a second guard
            with contextlib.suppress(OSError), open(os.path.join(group, "cgroup.procs")) as f:
                for pid in f.read().split():
                    with contextlib.suppress(OSError):
                        os.kill(int(pid), signal.SIGKILL)
            try:
                os.rmdir(group)
                break
            except OSError:
                time.sleep(0.05)


def memory_problem():
    """None if a submission's memory can be limited here (memory_cgroup), else one line saying why not."""
    try:
        with memory_cgroup(256 << 20):
            return None
    except (OSError, ValueError) as err:
        return ("the grader cannot limit a submission's memory (its processes together) on this machine: "
                f"{getattr(err, 'strerror', None) or err}" + (f" ({err.filename})" if getattr(err, "filename", None) else ""))


def sandbox_problem():
    """None if this machine can run the sandbox, else one line saying why not."""
    if not sys.platform.startswith("linux"):
        return "the grading sandbox needs Linux (user namespaces)"
    if shutil.which("unshare") is None:
        return "the grading sandbox needs util-linux's unshare, which is not on PATH"
    probe = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "--pid", "--fork", "--mount-proc",
                            "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"this machine refuses user namespaces ({probe.stderr.strip()[:120] or probe.returncode})"
    probe = subprocess.run(["unshare", "--user", "--map-root-user", "--net", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        return ("this machine refuses network namespaces, which keep a graded notebook off the network "
                f"({probe.stderr.strip()[:120] or probe.returncode})")
    return memory_problem()


def interpreter_folders():
    """The folders the kernel's interpreter and its packages live in: they stay visible in the sandbox wherever
    they are (its prefixes, and every site-packages on its path: a venv's packages may live in another venv, named
    by a .pth file). Only folders named site-packages or dist-packages: never the project, which holds solutions."""
    packages = [p for p in sys.path if os.path.basename(os.path.normpath(p)) in ("site-packages", "dist-packages")
                and os.path.isdir(p)]
    folders = [sys.prefix, sys.base_prefix, os.path.dirname(os.path.realpath(sys.executable)), *packages]
    return sorted({f for p in folders for f in (os.path.abspath(p), os.path.realpath(p))})


def jail_command(box, hide, memory, sockets):
    """The command that runs a kernel in the sandbox: every process it starts dies with it (its PID namespace
    dies with its first process, which unshare kills when it is killed); it has no network (its own namespace)."""
    # setpriv: the sandbox is killed if the grader dies first (PR_SET_PDEATHSIG, kept across exec)
    cmd = ["setpriv", "--pdeathsig", "KILL"] if shutil.which("setpriv") else []
    cmd += ["unshare", "--user", "--map-root-user", "--mount", "--pid", "--net", "--fork",
            "--kill-child", "--mount-proc", sys.executable, os.path.abspath(__file__), "_jail", box,
            "--memory", str(memory), "--sockets", sockets]
    for path in hide:
        cmd += ["--hide", path]
    for path in interpreter_folders():
        cmd += ["--keep", path]
    return cmd + ["--"]


# ----------------------------------------------------------------------------
# Executing one notebook
# ----------------------------------------------------------------------------
def execute(nb, box, hide, timeout, limit, memory, log=None, timing=None):
    """Run ``nb`` in place in a sandboxed kernel working in ``box``, all its processes in a cgroup of ``memory``
    bytes.  Returns ({cell index: what stopped it}, what stopped the notebook or None).  Outputs of every cell that
    ran are in ``nb``.  ``timing``, a dict, gets "start" (seconds to the first cell: the sandbox and the kernel)
    and "cells" ({index: seconds})."""
    with memory_cgroup(memory) as (procs, oom_kills):
        stopped, why = _execute(nb, box, hide, timeout, limit, memory, log, timing, [sys.executable, "-I", "-c",
                                                                                     ENTER_CGROUP, procs])
        killed = oom_kills()
    if killed and why is not None and why.startswith("the kernel died"):
        why = "the kernel was killed at the --memory limit (its processes and in-memory folders together)"
    return stopped, why


def _execute(nb, box, hide, timeout, limit, memory, log, timing, enter):
    """execute's work; ``enter``: the command line that puts the sandbox into its cgroup."""
    import nbclient
    from jupyter_client.manager import AsyncKernelManager
    from jupyter_core.utils import run_sync

    sockets = tempfile.mkdtemp(prefix="mxk-")  # the kernel's Unix sockets (short: a socket path has at most 107 bytes)
    watched = os.path.join(sockets, "writes.log")  # WATCH_WRITES' log: in the one folder both sides can write
    open(watched, "w").close()
    prefix = enter + jail_command(box, hide, memory, sockets)
    checks = {i for i, c in enumerate(nb.cells) if nbgrader_meta(c).get("grade") and not nbgrader_meta(c).get("solution")}

    class JailedKernel(AsyncKernelManager):  # async, as nbclient's own: a blocking client stalls its timers
        def format_kernel_cmd(self, extra_arguments=None):
            return prefix + super().format_kernel_cmd(extra_arguments)

    class Client(nbclient.NotebookClient):
        chars, total = {}, 0  # characters kept per cell, and in all

        def output(self, outs, msg, display_id, cell_index):  # a cell that prints without end is cut, alone
            size = len(json.dumps(msg.get("content", {}))[:CELL_OUTPUT_CAP + 1])
            kept = self.chars.get(cell_index, 0)
            if kept + size > CELL_OUTPUT_CAP:
                first = cell_index not in cut
                cut.setdefault(cell_index, f"cell {cell_index} printed more than {CELL_OUTPUT_CAP:,} characters: "
                                           "its output is kept to there")
                room = CELL_OUTPUT_CAP - kept - 100  # the message's own keys and quotes: about 100 characters
                if not (first and msg.get("msg_type") == "stream" and room > 0):
                    return None
                msg = {**msg, "content": {**msg["content"], "text": str(msg["content"].get("text", ""))[:room]}}
                size = CELL_OUTPUT_CAP - kept
            if cell_index not in checks and self.total + size > OUTPUT_CAP:  # a memory bound; checks keep theirs
                cut.setdefault(cell_index, f"cell {cell_index}'s output was dropped: the notebook's cells had printed "
                                           f"{OUTPUT_CAP:,} characters")
                return None
            self.chars[cell_index], self.total = kept + size, self.total + size
            return super().output(outs, msg, display_id, cell_index)

    stopped, why, cut = {}, [], {}
    km = JailedKernel(kernel_name="python3", transport="ipc", ip=os.path.join(sockets, "kernel"))
    km.connection_file = os.path.join(box, "kernel.json")
    env = {k: v for k, v in os.environ.items() if k in ("PATH", "LANG", "LC_ALL")}
    env.update({GRADING: "1", "HOME": box, "TMPDIR": "/tmp", "MPLBACKEND": "Agg", "MPLCONFIGDIR": box + "/.mpl",
                "PYTHONPATH": box, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                "PYDEVD_DISABLE_FILE_VALIDATION": "1", "PYTHONDONTWRITEBYTECODE": "1"})

    clock = {"begun": time.perf_counter(), "started": {}, "cells": {}}

    def on_start(cell, cell_index):
        clock.setdefault("first", time.perf_counter())
        clock["started"][cell_index] = time.perf_counter()

    def on_reply(cell, cell_index, execute_reply):
        clock["cells"][cell_index] = time.perf_counter() - clock["started"].get(cell_index, time.perf_counter())
        if execute_reply.get("content", {}).get("ename") == "CellTimeout":
            stopped.setdefault(cell_index, f"it ran past the limit of {timeout} s per cell")

    client = Client(nb, km=km, timeout=timeout, allow_errors=True, interrupt_on_timeout=True,
                    error_on_timeout={"ename": "CellTimeout", "evalue": f"past {timeout} s"},
                    on_cell_start=on_start, on_cell_executed=on_reply, record_timing=False, startup_timeout=120)

    def past_limit():
        why.append(f"the notebook ran past the limit of {limit} s")
        with contextlib.suppress(Exception):
            os.kill(km.provisioner.process.pid, signal.SIGKILL)  # unshare: its namespace dies with it

    def watch_sockets(done):  # the one writable folder on the host's disk: at most SOCKETS_LIMIT in it, all files
        while not done.wait(0.2):  # together (RLIMIT_FSIZE bounds each file between two looks)
            if folder_bytes(sockets) > SOCKETS_LIMIT:
                why.append(f"the notebook wrote more than {SOCKETS_LIMIT >> 20} MB into the kernel's connection "
                           "folder, on the grader's disk")
                with contextlib.suppress(Exception):
                    os.kill(km.provisioner.process.pid, signal.SIGKILL)
                return

    timer, watched_done = threading.Timer(limit, past_limit), threading.Event()
    timer.start()
    threading.Thread(target=watch_sockets, args=(watched_done,), daemon=True).start()
    try:
        client.execute(cwd=box, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except nbclient.exceptions.DeadKernelError:
        why.append("the kernel died (os._exit, a crash, or the memory limit)")
    except Exception as err:  # noqa: BLE001  (a kernel that would not start, a broken notebook): said, not raised
        why.append(f"the notebook could not run: {type(err).__name__}: {str(err)[:160]}")
    finally:
        timer.cancel()
        watched_done.set()
        with contextlib.suppress(Exception):
            run_sync(km.shutdown_kernel)(now=True)
        if log is not None and os.path.lexists(watched):  # (deleted from inside: run_notebook says so)
            data, replaced = read_regular(watched, LOG_LIMIT)  # what the sandbox left there: never followed
            with open(log, "wb") as f:
                f.write(data[:LOG_LIMIT] if data is not None else
                        f"the grader's log of writes was replaced from inside the sandbox: {replaced}\n".encode())
        shutil.rmtree(sockets, ignore_errors=True)
    for index, message in cut.items():  # a cut check did not finish as the teacher's; a cut answer cell may have
        stopped.setdefault(index, message)
    if timing is not None:
        timing["start"] = clock.get("first", time.perf_counter()) - clock["begun"]
        timing["cells"] = clock["cells"]  # the cells that finished
    return stopped, (why[0] if why else None)


# ----------------------------------------------------------------------------
# Judging, in the grader's process
# ----------------------------------------------------------------------------
def trusted_judges(teacher):
    """A namespace holding the teacher's judges: the setup and data cells, and every function, class and constant
    (a name bound to a literal) the check cells define (their ``with checking`` blocks, which call the student's
    code, are left out)."""
    namespace = {"__name__": "__judges__"}
    for cell in teacher.cells:
        meta = nbgrader_meta(cell)
        grade_id = meta.get("grade_id", "")
        if cell.cell_type != "code":
            continue
        if grade_id == "setup" or grade_id.endswith("_data"):
            exec(compile(cell.source, grade_id, "exec"), namespace)
        elif meta.get("grade") and not meta.get("solution"):
            tree = ast.parse(cell.source)
            tree.body = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef, ast.Import,
                                                                ast.ImportFrom))
                         or isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant)]
            exec(compile(tree, grade_id, "exec"), namespace)
    return namespace


def judge_calls(cell):
    """[(judge name, decoded args)] a cell's outputs carry, in order (undecodable values: an Opaque marker)."""
    calls = []
    for out in cell.get("outputs", []):
        payload = out.get("data", {}).get(JUDGE_MIME) if out.get("output_type") == "display_data" else None
        if payload is None:
            continue
        try:
            calls.append((str(payload["judge"]), classroom.decode(payload["args"])))
        except Exception as err:  # noqa: BLE001  (whatever the kernel sent)
            calls.append((str(payload.get("judge", "?") if isinstance(payload, dict) else "?"),
                          [classroom.Opaque(f"undecodable: {err}")]))
    return calls


def case_key(calls):
    """What must match the teacher's run: each judge's name and its case (every argument after the values)."""
    return [(name, json.dumps(classroom.encode(list(args[1:])), sort_keys=True)) for name, args in calls]


def kernel_error(cell):
    """The one line of the first error a cell's outputs show ("not yet: ..."), or None."""
    for out in cell.get("outputs", []):
        if out.get("output_type") == "error":
            name, value = str(out.get("ename", "")), str(out.get("evalue", ""))
            if name == "NotYet":
                return one_line(value)
            if name == "KeyboardInterrupt":
                return "not yet: the cell was interrupted (KeyboardInterrupt) before it finished"
            return one_line(f"not yet: {name}: {value}")
    return None


def after_answer(message, answer_error):
    """A failed check's message, led by the error its answer cell stopped with (often the whole story)."""
    if not answer_error:
        return message
    return one_line(f"not yet: your answer cell stopped first ({answer_error[len('not yet: '):]}); "
                    f"then {message[len('not yet: '):] if message.startswith('not yet: ') else message}")


def one_line(text, width=240):
    text = " ".join(str(text).split())
    return text if len(text) <= width else text[:width - 1] + "…"


def run_judge(namespace, name, args):
    """(passed, message) of the teacher's judge ``name`` on ``args``, run here."""
    fn = namespace.get(name)
    fn = getattr(fn, "judge", None)
    if fn is None:
        return False, f"not yet: the check reported to a judge that does not exist ({one_line(name, 40)})"
    try:
        fn(*args)
    except NotYet as err:
        return False, one_line(err)
    except AssertionError as err:
        return False, one_line(f"not yet: {err}")
    except Exception as err:  # noqa: BLE001  (values of the wrong kind: the student's code produced them)
        return False, one_line(f"not yet: your code's values could not be checked ({type(err).__name__}: {err})")
    return True, PASSED


def verdict(cell, reference_keys, namespace, stopped_here, stopped_all):
    """(passed, message) of one executed check cell."""
    error = kernel_error(cell)
    calls = judge_calls(cell)
    keys = case_key(calls)
    for (name, args), key, want in zip(calls, keys, reference_keys):
        if key != want:
            break
        passed, message = run_judge(namespace, name, args)
        if not passed:
            return False, message
    if stopped_here:
        return False, f"not yet: the check did not finish: {stopped_here}"
    if error:
        return False, error
    if keys == reference_keys:
        return True, PASSED
    if not cell.get("execution_count") and not cell.get("outputs"):
        return False, f"not yet: the check did not run ({stopped_all or 'an earlier cell stopped the notebook'})"
    return False, ("not yet: the check's values did not reach the grader as the teacher's notebook sends "
                   "them (flagged: look at this notebook)")


# ----------------------------------------------------------------------------
# Grading one submission, and a class
# ----------------------------------------------------------------------------
def hidden_paths(paths, keep):
    """The folders and files to hide so that none of ``paths`` can be seen and all of ``keep`` (the
    interpreter's folders) still can: a path holding something to keep is hidden entry by entry."""
    keep = [os.path.realpath(k) for k in keep]
    todo = sorted({os.path.realpath(p) for p in paths if p and os.path.lexists(p)})
    todo = [p for p in todo if not any(p.startswith(q + os.sep) for q in todo if q != p)]
    out = []
    for path in todo:
        if path in keep:
            continue
        if not any(k.startswith(path + os.sep) for k in keep):
            out.append(path)
        elif os.path.isdir(path):
            out += hidden_paths([os.path.join(path, e) for e in os.listdir(path)], keep)
    return sorted(set(out))


SYSTEM = {"bin", "dev", "etc", "lib", "lib32", "lib64", "libx32", "proc", "run", "sbin", "sys", "tmp", "usr"}


def beyond_the_system():
    """Every top-level entry of / but the system's (SYSTEM): another checkout of the course, a home folder,
    /opt, /srv ... may hold solutions too.  (The interpreter's own folders stay visible: hidden_paths' keep.)"""
    out = []
    for entry in os.listdir("/"):
        path = os.path.join("/", entry)
        if entry not in SYSTEM and os.path.realpath(path).split(os.sep)[1] not in SYSTEM:
            out.append(path)
    return out


def make_box(base):
    """A folder holding what the notebook imports (the hand-out's code, classroom.handout_files())."""
    box = tempfile.mkdtemp(prefix="box-", dir=base)
    classroom.copy_handout(classroom.HANDOUT, box)
    with open(os.path.join(box, "sitecustomize.py"), "w") as f:  # imported by the kernel before any cell
        f.write(WATCH_WRITES)
    return box


# Run by the kernel's interpreter at its start (sitecustomize.py in its folder): an audit hook, which no later code
# can remove (sys.addaudithook), that reports each attempt to write, create or delete a file outside the writable
# folders to a log the grader reads.  Every such attempt fails, as the file system is read-only; the log is where
# the grader sees them.  What it cannot see: a notebook that finds the log and deletes it, or writes without
# Python's audited calls (a C extension of its own).
WATCH_WRITES = f"PRIVATE = {PRIVATE!r}\n" + """
import os, sys
def _watch(log=os.environ.pop("MAXHER_GRADING_LOG", None)):
    if not log:
        return
    fd, seen = os.open(log, os.O_WRONLY | os.O_APPEND), set()
    free = tuple(os.path.realpath(p) + os.sep for p in (os.getcwd(), os.path.dirname(log)))
    scratch = tuple(p + os.sep for p in PRIVATE)  # the sandbox's own: a write there fails only where its folder is
                                                   # missing (another student's, say)
    changes = ("os.remove", "os.rename", "os.mkdir", "os.rmdir", "shutil.rmtree", "os.chmod", "os.symlink",
               "os.link", "os.truncate", "shutil.copyfile")
    def hook(event, args):
        if event == "open":
            path, mode, flags = args
            writing = flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) if isinstance(flags, int) and flags >= 0 \
                else any(c in str(mode) for c in "wax+")
        elif event in changes:  # the file changed: shutil.copyfile's destination, every other's first argument
            path, writing = args[1] if event == "shutil.copyfile" else args[0], True
        else:
            return
        if not writing or not isinstance(path, (str, bytes, os.PathLike)):
            return
        where = os.path.realpath(os.fsdecode(path)) + os.sep
        line = f"{event} {where[:-1]}"
        if where.startswith(free) or where == "/dev/null/" or line in seen or len(seen) >= 10:
            return
        if not where.startswith(scratch) or not os.path.isdir(os.path.dirname(where[:-1])):
            seen.add(line)
            os.write(fd, (line + "\\n").encode())
    sys.addaudithook(hook)
_watch()
del _watch, PRIVATE
"""


def run_notebook(nb, opts):
    """Execute ``nb`` (in place) in a fresh sandbox; returns (per-cell stops, what stopped it, the writes outside
    its folder that the sandbox stopped)."""
    with tempfile.TemporaryDirectory(prefix="maxher-grade-") as base:
        box = make_box(base)
        hide = hidden_paths([classroom.ROOT, classroom.HERE, opts["submitted"], opts["out"],
                             os.path.dirname(os.path.abspath(opts["source"])), base, *beyond_the_system()],
                            keep=interpreter_folders())
        log = os.path.join(base, "writes.log")
        stopped, why = execute(nb, box, hide, opts["timeout"], opts["limit"], opts["memory"], log, opts.get("timing"))
        if not os.path.exists(log):
            return stopped, why, ["the grader's log of such writes was deleted from inside the sandbox"]
        with open(log, encoding="utf-8", errors="replace") as f:  # the sandbox's bytes: any, at most LOG_LIMIT
            return stopped, why, [one_line(line, 160) for line in f.read().splitlines()[:10]]


def reference_keys(teacher, opts):
    """{check grade_id: its judges' cases} from the teacher's own notebook, each of which must pass."""
    import nbformat

    nb = nbformat.from_dict(copy.deepcopy(teacher))
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    stopped, why, _ = run_notebook(nb, opts)
    namespace = trusted_judges(teacher)
    keys = {}
    for index, cell in enumerate(nb.cells):
        meta = nbgrader_meta(cell)
        if meta.get("grade") and not meta.get("solution"):
            calls = judge_calls(cell)
            keys[meta["grade_id"]] = case_key(calls)
            problems = [m for n, a in calls for ok, m in [run_judge(namespace, n, a)] if not ok]
            problems += [e for e in [kernel_error(cell), stopped.get(index), why] if e]
            if problems or not calls:
                raise ValueError(f"the teacher's notebook fails its own check {meta['grade_id']}: "
                                 f"{problems[0] if problems else 'it calls no judge'}")
    return keys


def grade_one(student, name, raw, warnings, teacher, keys, opts, namespace):
    """{rows, written, notes} of one submission."""
    import nbformat

    cells = graded_cells(teacher)
    if raw is None:  # not read (read_class says why, last): every check 0, the reason in each row and the notes
        message = one_line(f"not gradable: {warnings[-1]}")
        return {"rows": [(student, g, 0 if kind == "auto" else "", pts, kind, message) for g, pts, kind in cells],
                "written": {}, "notes": warnings}
    try:
        nb, notes = rebuild(nbformat.reads(raw.decode("utf-8"), as_version=4), teacher)
    except Exception as err:  # noqa: BLE001  (not a notebook)
        message = one_line(f"not gradable: {name} is not a notebook ({type(err).__name__}: {err})")
        return {"rows": [(student, g, 0 if kind == "auto" else "", pts, kind, message) for g, pts, kind in cells],
                "written": {}, "notes": warnings}
    begun, timing = time.perf_counter(), {}
    stopped, why, attempts = run_notebook(nb, dict(opts, timing=timing))
    judging = time.perf_counter()
    index = {nbgrader_meta(c).get("grade_id"): i for i, c in enumerate(nb.cells) if nbgrader_meta(c).get("grade_id")}
    # check grade_id -> the error of the answer cells it checks: those since the previous check, or, for the second
    # check of an exercise with independent parts, the same answer cells as the first's
    answer_error, answer_errors, checked = None, {}, False
    for i, c in enumerate(nb.cells):
        meta = nbgrader_meta(c)
        if meta.get("solution") and c.cell_type == "code":
            own = f"not yet: {stopped[i]}" if i in stopped else kernel_error(c)
            answer_error, checked = own or (None if checked else answer_error), False
        elif meta.get("grade"):
            answer_errors[meta["grade_id"]], checked = answer_error, True
    rows, written = [], {}
    for grade_id, points, kind in cells:
        cell = nb.cells[index[grade_id]]
        if kind == "manual":
            written[grade_id] = cell.source
            rows.append((student, grade_id, "", points, kind, "written: to be marked by the teacher"))
            continue
        passed, message = verdict(cell, keys[grade_id], namespace, stopped.get(index[grade_id]), why)
        if "(flagged" in message:
            notes.append(f"flagged: {grade_id}'s values did not reach the grader as the teacher's notebook sends them")
        message = message if passed else after_answer(message, answer_errors.get(grade_id))
        rows.append((student, grade_id, points if passed else 0, points, kind, message))
    notes += [message for i, message in sorted(stopped.items()) if "printed more than" in message
              or "output was dropped" in message]
    notes += [f"flagged: the sandbox stopped a write outside the notebook's folder: {attempt}" for attempt in attempts]
    spent = {"sandbox and kernel start": timing.get("start", 0.0), "judging (in the grader)": time.perf_counter() - judging}
    for i, seconds in timing.get("cells", {}).items():
        where = (nbgrader_meta(nb.cells[i]).get("grade_id") or "other cells").split("_")[0]
        spent[where] = spent.get(where, 0.0) + seconds
    spent["total"] = time.perf_counter() - begun
    return {"rows": rows, "written": written, "notes": warnings + notes + ([f"stopped: {why}"] if why else []),
            "seconds": spent}


def summary_line(results):
    """The end of a batch: how many were graded, and which submissions carry a flag (totals.csv's notes)."""
    flagged = sorted(s for s, r in results.items() if any(n.startswith("flagged") for n in r["notes"]))
    return (f"graded {len(results)} submissions; " + (f"flagged: {', '.join(flagged)} (look at them: the notes column "
            "of totals.csv says why)" if flagged else "none flagged"))


def _grade_in_worker(args):
    student, name, raw, warnings, teacher, keys, opts = args
    global _NAMESPACE
    if _NAMESPACE is None:
        _NAMESPACE = trusted_judges(teacher)
    return student, grade_one(student, name, raw, warnings, teacher, keys, opts, _NAMESPACE)


_NAMESPACE = None  # the teacher's judges, built once per grading worker


class WorkerDied(RuntimeError):
    """A grading worker died (killed, or out of memory) before the class was graded: nothing of it was written."""


def start_grader():
    """A grading worker: it dies with the grader, and leaves Ctrl-C to the grader (which then ends it)."""
    from maxher import STOP_SIGNALS, die_with_parent

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # first: a Ctrl-C held back while it started (stops_held) is dropped
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # and the kernels it starts get no blocked signal


@contextlib.contextmanager
def stops_held():
    """The stop signals held back until the block ends: a stop then never lands while the pool starts a worker,
    which would start with half its start-up data and die in a traceback."""
    from maxher import STOP_SIGNALS

    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def grade(submitted, source, out, timeout=60, limit=600, memory=4 << 30, jobs=1, progress=print):
    """Grade every submission in ``submitted`` into the folder ``out``; returns {student: result}."""
    from maxher import started_since, workers_for

    teacher = classroom.read_notebook(source)
    opts = dict(submitted=os.path.abspath(submitted), out=os.path.abspath(out), source=source, timeout=timeout,
                limit=limit, memory=memory)
    students = read_class(submitted)
    if not students:
        raise ValueError(f"{submitted} holds no student folder")
    results, workers = {}, workers_for(jobs, len(students))
    # Every notebook runs in a worker, the teacher's too: nbclient takes SIGINT and SIGTERM over while it runs, and
    # the grader's stop must stay the grader's.  spawn, not fork: a worker starts clean of the grader's threads.
    others = set(multiprocessing.active_children())  # child processes from before the pool: never signalled here
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=start_grader) as pool:
        try:
            with stops_held():  # the pool starts its workers as tasks are submitted
                keys = pool.submit(reference_keys, teacher, opts)
            work = [(s, name, raw, w, teacher, keys.result(), opts) for s, (name, raw, w) in students.items()]
            with stops_held():
                graded = pool.map(_grade_in_worker, work)
            for student, result in graded:
                results[student] = result
                auto = sum(r[2] for r in result["rows"] if r[4] == "auto")
                progress(f"  {student}: {auto:g} automatic points" + (f" ({'; '.join(result['notes'])})"
                                                                      if result["notes"] else ""))
        except BaseException as err:  # a stop, a dead worker: the pool's workers go now (its exit would wait for
            for process in started_since(others):  # them), and nothing is written
                process.kill()
            if isinstance(err, concurrent.futures.process.BrokenProcessPool):
                raise WorkerDied(f"a grading worker died (killed, or out of memory) with {len(results)} of "
                                 f"{len(students)} submissions graded; nothing was written: grade again") from None
            raise
    for student, others in identical_answers(students, teacher).items():
        results[student]["notes"].append(f"flagged: its answers are the same as {', '.join(others)}'s (every answer "
                                         "cell the student changed from the release)")
    write_results(out, teacher, results)
    return results


def identical_answers(students, teacher):
    """{student: [the others]} for the submissions whose answer cells are the same, cell for cell: the answers
    that differ from the release's stubs, by grade_id (a blank hand-out is the same as every other: not a flag)."""
    import nbformat

    stubs = {nbgrader_meta(c).get("grade_id"): c.source for c in classroom.student_version(teacher).cells
             if nbgrader_meta(c).get("solution")}
    prints = {}
    for student, (_, raw, _) in students.items():
        try:
            nb = nbformat.reads(raw.decode("utf-8"), as_version=4)
            answers = tuple(sorted((g, c.source) for c in nb.cells if (g := nbgrader_meta(c).get("grade_id")) in stubs
                                   and c.source.strip() != stubs[g].strip()))
        except Exception:  # noqa: BLE001  (not read, not a notebook: grade_one says so)
            continue
        if answers:
            prints.setdefault(answers, []).append(student)
    return {s: [o for o in same if o != s] for same in prints.values() if len(same) > 1 for s in same}


# ----------------------------------------------------------------------------
# What the teacher gets
# ----------------------------------------------------------------------------
def _csv(rows, header):
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return text.getvalue()


GRADE_HEADER = ("student", "exercise", "points", "max", "kind", "message")


def write_results(out, teacher, results):
    """grades.csv (a row per graded cell), written/<grade_id>.md (every student's answer), marks.csv
    (a form for the written marks, kept if it exists), notes.csv, then totals.csv and feedback/."""
    from nets import atomic_write_text

    os.makedirs(os.path.join(out, "written"), exist_ok=True)
    rows = [r for s in sorted(results) for r in results[s]["rows"]]
    atomic_write_text(os.path.join(out, "grades.csv"), _csv(rows, GRADE_HEADER))
    atomic_write_text(os.path.join(out, "notes.csv"),
                      _csv([(s, n) for s in sorted(results) for n in results[s]["notes"]], ("student", "note")))
    questions = {nbgrader_meta(c).get("grade_id"): c.source for c in classroom.student_version(teacher).cells}
    manual = [(g, p) for g, p, kind in graded_cells(teacher) if kind == "manual"]
    for grade_id, points in manual:
        question = questions[grade_id]
        parts = [f"# {grade_id} ({points:g} points)\n\n{question.replace(classroom.TEXT_STUB, '').strip()}\n"]
        for s in sorted(results):
            answer = results[s]["written"].get(grade_id, "").strip() or "(no answer)"
            parts.append(f"\n## {s}\n\n{answer}\n")
        atomic_write_text(os.path.join(out, "written", f"{grade_id}.md"), "".join(parts))
    marks = os.path.join(out, "marks.csv")
    if not os.path.exists(marks):
        atomic_write_text(marks, _csv([(s, g, "") for s in sorted(results) for g, _ in manual],
                                      ("student", "exercise", "points")))
    write_totals(out)


def read_marks(out, rows):
    """{(student, grade_id): points} from marks.csv; ValueError naming the line for a mark that is not a
    number between 0 and the question's points, or names no graded written answer."""
    maxima = {(r["student"], r["exercise"]): float(r["max"]) for r in rows if r["kind"] == "manual"}
    marks = {}
    path = os.path.join(out, "marks.csv")
    if not os.path.exists(path):
        return marks
    with open(path, newline="") as f:
        for line, row in enumerate(csv.DictReader(f), start=2):
            key = (row.get("student", ""), row.get("exercise", ""))
            text = (row.get("points") or "").strip()
            if not text:
                continue
            if key not in maxima:
                raise ValueError(f"{path}:{line}: no written answer {key[1]!r} of a student {key[0]!r} was graded")
            try:
                points = float(text)
            except ValueError:
                raise ValueError(f"{path}:{line}: {text!r} is not a number") from None
            if not 0 <= points <= maxima[key]:
                raise ValueError(f"{path}:{line}: {points:g} is outside 0..{maxima[key]:g} for {key[1]}")
            marks[key] = points
    return marks


def read_table(path, header):
    """The rows of a CSV file the grader wrote, as dicts; ValueError naming the file if it is missing or its header
    lacks a column of ``header`` (edited by hand?), never a KeyError later."""
    try:
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            reader = csv.DictReader(f)
            missing = [name for name in header if name not in (reader.fieldnames or ())]
            if missing:
                raise ValueError(f"{path}: its header has no {', '.join(missing)} column (edited?): grade the class "
                                 "again, or put back its first line, " + ",".join(header))
            return list(reader)
    except FileNotFoundError:
        raise ValueError(f"{path} is missing: grade the class again (the grader writes it)") from None


def write_totals(out):
    """totals.csv (automatic points, written points entered and pending, total) and feedback/<student>.txt,
    from grades.csv and marks.csv."""
    from nets import atomic_write_text

    rows = read_table(os.path.join(out, "grades.csv"), GRADE_HEADER)
    marks = read_marks(out, rows)
    notes = {}
    for r in read_table(os.path.join(out, "notes.csv"), ("student", "note")):
        notes.setdefault(r["student"], []).append(r["note"])
    os.makedirs(os.path.join(out, "feedback"), exist_ok=True)
    totals = []
    for student in sorted({r["student"] for r in rows}):
        mine = [r for r in rows if r["student"] == student]
        auto = [r for r in mine if r["kind"] == "auto"]
        manual = [r for r in mine if r["kind"] == "manual"]
        got_auto, max_auto = sum(float(r["points"]) for r in auto), sum(float(r["max"]) for r in auto)
        entered = [marks[(student, r["exercise"])] for r in manual if (student, r["exercise"]) in marks]
        written = sum(entered)
        pending = sum(float(r["max"]) for r in manual if (student, r["exercise"]) not in marks)
        totals.append((student, f"{got_auto:g}", f"{max_auto:g}", f"{written:g}",
                       f"{sum(float(r['max']) for r in manual):g}", f"{pending:g}",
                       f"{got_auto + written:g}", "; ".join(notes.get(student, []))))
        lines = [f"{student}: {got_auto:g} of {max_auto:g} automatic points"
                 + (f", {written:g} written" if entered else "")
                 + (f", {pending:g} written points still to be marked" if pending else "")]
        lines += [f"- {n}" for n in notes.get(student, [])]
        for r in mine:
            got = marks.get((student, r["exercise"]), "") if r["kind"] == "manual" else r["points"]
            shown = "to be marked" if got == "" else f"{float(got):g}/{float(r['max']):g}"
            lines.append(f"{r['exercise']}: {shown}: {r['message'] if r['kind'] == 'auto' else 'written answer'}")
        atomic_write_text(os.path.join(out, "feedback", f"{student}.txt"), "\n".join(lines) + "\n")
    atomic_write_text(os.path.join(out, "totals.csv"),
                      _csv(totals, ("student", "automatic", "automatic_max", "written", "written_max",
                                    "written_pending", "total", "notes")))
    return totals


if __name__ == "__main__" and len(sys.argv) > 2 and sys.argv[1] == "_jail":  # inside the sandbox (see jail)
    argv = sys.argv[2:]
    split = argv.index("--")
    head, kernel = argv[:split], argv[split + 1:]
    box, memory, sockets = head[0], int(head[head.index("--memory") + 1]), head[head.index("--sockets") + 1]
    hide, keep = ([head[i + 1] for i, a in enumerate(head) if a == flag] for flag in ("--hide", "--keep"))
    jail(box, hide, memory, kernel, keep, sockets)
