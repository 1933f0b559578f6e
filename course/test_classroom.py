"""Tests for the classroom: the student version, the grader, and every exercise's checks.

Each check is fed the reference solution (from the teacher's notebook), other correct answers
and a catalogue of known wrong ones (course/catalogue.py, the teacher's): right answers must
pass, every wrong one must get "not yet" with a message that names what is wrong.

Run:  python -m pytest -q
"""

import contextlib
import copy
import csv
import errno
import itertools
from dataclasses import asdict as dataclasses_asdict
import os
import re
import shutil
import sys
import tempfile
import time
import types
from pathlib import Path

import nbclient
import nbformat
import numpy as np
import pytest

import maxher
import nets
from tooling.test_repository import is_entry_block  # the repository's one test of an `if __name__ == "__main__":`

ROOT = Path(__file__).resolve().parent.parent  # the repository
sys.path.insert(0, str(ROOT / "course"))  # as the exercises import it: `from classroom import checking`
import catalogue  # noqa: E402  (the teacher's answers)
import classroom  # noqa: E402
import grading  # noqa: E402

TEACHER = nbformat.read(classroom.SOURCE, as_version=4)


def cell(grade_id):
    (c,) = [c for c in TEACHER.cells if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id]
    return c


def solution_ids():
    return [g for g, _, _ in [(c.metadata["nbgrader"]["grade_id"], 0, 0) for c in TEACHER.cells
                              if c.metadata.get("nbgrader", {}).get("solution") and c.cell_type == "code"]]


# ----------------------------------------------------------------------------
# The exercises' checks, in process: right answers pass, wrong ones get "not yet: <what>"
# ----------------------------------------------------------------------------
BEFORE = {}  # solution_id -> the namespace after the cells before it: made once, copied for each answer


def before(solution_id):
    """A fresh copy of the namespace that the notebook's setup, data and earlier reference solutions leave before
    ``solution_id``'s cell: those cells run once per solution (the slow part of a check's test), and every
    answer gets its own copy of every value (a deep copy: an answer that writes into a data array changes only its
    own), the modules and functions shared."""
    if solution_id not in BEFORE:
        namespace = {"__name__": "__exercise__"}
        for c in TEACHER.cells:
            grade_id = c.metadata.get("nbgrader", {}).get("grade_id", "")
            if grade_id == solution_id:
                break
            if c.cell_type == "code" and (grade_id == "setup" or grade_id.endswith(("_data", "_solution"))):
                exec(c.source, namespace)
        else:
            raise AssertionError(f"no cell {solution_id}")
        BEFORE[solution_id] = (namespace, "window" in maxher.STRATEGIES and maxher.STRATEGIES["window"])
        maxher.STRATEGIES.pop("window", None)
    namespace, window = BEFORE[solution_id]
    if window:  # what the earlier cells registered (exercise 8's), as they left it
        maxher.STRATEGIES["window"] = window
    copied = {}
    imported = {id(v) for m in (maxher, sys.modules["nets"], sys.modules["envs"], classroom, np) for v in vars(m).values()}
    for name, value in namespace.items():
        try:  # what the setup imported (STRATEGIES, Config, ...) is the library's own object, shared
            copied[name] = value if isinstance(value, types.ModuleType) or id(value) in imported else copy.deepcopy(value)
        except Exception:  # noqa: BLE001  (a value that cannot be copied is shared, as a module is)
            copied[name] = value
    return copied


def check_cells(solution_id):
    """The check cells right after ``solution_id``'s answer cell: one, or one per independent part of the exercise
    (each graded on its own, for partial credit)."""
    after = itertools.dropwhile(lambda c: c.metadata.get("nbgrader", {}).get("grade_id") != solution_id, TEACHER.cells)
    next(after)
    return list(itertools.takewhile(lambda c: c.cell_type == "code" and c.metadata.get("nbgrader", {}).get("grade")
                                    and not c.metadata["nbgrader"].get("solution"), after))


def run_check(solution_id, answer):
    """Execute the notebook's setup, data and earlier reference solutions (before()), then ``answer`` in place of
    ``solution_id``'s cell, then its check cells (hidden tests included), in order.  Returns what the checks
    printed, or raises the first check's NotYet."""
    try:
        namespace = before(solution_id)
        try:  # as in a notebook: an answer cell that raises does not stop its check from running
            exec(answer, namespace)
        except Exception:
            pass
        for check in check_cells(solution_id):
            exec(check.source, namespace)
    finally:
        maxher.STRATEGIES.pop("window", None)


def reference(solution_id):
    """The teacher's solution cell without its two marker lines: what a correct student would hand in."""
    lines = cell(solution_id).source.splitlines()
    return "\n".join(l for l in lines if l.strip() not in ("### BEGIN SOLUTION", "### END SOLUTION"))


RIGHT = [(sid, i) for sid in catalogue.RIGHT for i in range(-1, len(catalogue.RIGHT[sid]))]


@pytest.mark.parametrize("solution_id, variant", RIGHT, ids=[f"{s}-{'reference' if i < 0 else i}" for s, i in RIGHT])
def test_every_check_passes_the_reference_and_another_correct_answer(solution_id, variant, capsys):
    """Catches a check that rejects a correct answer written differently from the teacher's."""
    answer = reference(solution_id) if variant < 0 else catalogue.RIGHT[solution_id][variant]
    run_check(solution_id, answer)
    printed = capsys.readouterr().out
    name = "Exercise " + solution_id[2:].split("_")[0]
    assert f"{name}: these checks pass" in printed and f"{name} (hidden): these checks pass" in printed


WRONG = [(sid, i) for sid in catalogue.WRONG for i in range(len(catalogue.WRONG[sid]))]


@pytest.mark.parametrize("solution_id, variant", WRONG, ids=[f"{s}-{i}" for s, i in WRONG])
def test_every_check_says_not_yet_to_a_known_wrong_answer_and_names_the_mistake(solution_id, variant):
    """Catches a check that accepts a likely mistake, crashes on it, or says something vague."""
    answer, fragment = catalogue.WRONG[solution_id][variant]
    with pytest.raises(classroom.NotYet) as info:
        run_check(solution_id, answer)
    message = str(info.value)
    assert message.startswith("not yet: ") and fragment in message, message
    assert "\n" not in message  # one line


def test_every_graded_exercise_is_in_the_catalogue():
    """Catches an exercise added without right and wrong answers to prove its check."""
    assert sorted(catalogue.RIGHT) == sorted(catalogue.WRONG) == sorted(solution_ids())
    assert len(solution_ids()) >= 8
    assert all(len(catalogue.WRONG[s]) >= 3 for s in catalogue.WRONG)


def test_checking_turns_any_error_into_one_not_yet_line(capsys):
    """Catches a check that crashes with a traceback instead of saying what is wrong."""
    for error, fragment in ((AssertionError("k goals"), "not yet: k goals"),
                            (NotImplementedError(), "there is no answer yet"),
                            (ValueError("axis 1 is out of bounds"), "your code raised ValueError: axis 1")):
        with pytest.raises(classroom.NotYet, match=fragment):
            with classroom.checking("Exercise 0"):
                raise error
    with classroom.checking("Exercise 0"):
        pass
    assert capsys.readouterr().out == "Exercise 0: these checks pass\n"


def test_unchanged_catches_writes_and_rebinding():
    """Catches code that changes a network it should only read, or rebinds the agent's target networks."""
    import numpy as np

    agent = maxher.Agent(1, 1, 1, maxher.Config().resolved(), np.random.default_rng(0))
    with pytest.raises(AssertionError, match=r"changed agent.critic.params\['W1'\]"):
        with classroom.unchanged(agent=agent):
            agent.critic.params["W1"][0, 0] += 1.0
    with pytest.raises(AssertionError, match="rebound agent.actor_targ"):
        with classroom.unchanged(agent=agent):
            agent.actor_targ = agent.actor
    with classroom.unchanged(agent=agent):
        maxher.q_value(agent.critic, np.zeros((2, 1)), np.zeros((2, 1)), np.zeros((2, 1)))


# ----------------------------------------------------------------------------
# The student version, and the grader on made-up submissions
# ----------------------------------------------------------------------------
def test_release_writes_the_student_version_as_nbgrader_does(tmp_path):
    """Catches a student version that leaks a solution, a hidden test or an output, or loses a check."""
    out = classroom.release(classroom.SOURCE, tmp_path)
    student = nbformat.read(tmp_path / "exercises.ipynb", as_version=4)
    text = nbformat.writes(student)
    for leak in ("BEGIN SOLUTION", "END SOLUTION", "HIDDEN TESTS", "(hidden)", "101.0 ** 2", "np.where(term, r"):
        assert leak not in text, leak
    assert [c.metadata.get("nbgrader") for c in student.cells] == [c.metadata.get("nbgrader") for c in TEACHER.cells]
    for theirs, ours in zip(TEACHER.cells, student.cells):
        meta = theirs.metadata.get("nbgrader", {})
        if meta.get("solution") and theirs.cell_type == "code":  # indented as the solution was
            assert "# YOUR CODE HERE\n" in ours.source and "raise NotImplementedError()" in ours.source
        elif meta.get("solution"):  # a written answer: the question stays, the model answer goes
            assert ours.source == theirs.source.split("### BEGIN SOLUTION")[0] + classroom.TEXT_STUB
        elif meta.get("grade"):
            assert ours.source == theirs.source.split("### BEGIN HIDDEN TESTS")[0].rstrip()
        else:
            assert ours.source == theirs.source
        assert not ours.get("outputs")
    # the hand-out: the notebook, the walk-through it cites, the code it imports, and no solution anywhere
    files = sorted(p.relative_to(out).as_posix() for p in Path(out).rglob("*") if p.is_file())
    assert files == sorted(["exercises.ipynb", "experiments.ipynb", *classroom.handout_files()])
    assert not any(p.is_symlink() for p in Path(out).rglob("*"))
    stub = {line.strip() for c in student.cells for line in c.source.splitlines()}
    stub |= {line.strip() for f in classroom.handout_files() for line in (Path(classroom.HANDOUT) / f).read_text().splitlines()
             if f != "classroom.py"}  # the project's own code, which the exercises extend
    answers = {line.strip() for sid in solution_ids() for line in reference(sid).splitlines()
               if len(line.strip()) > 30 and line.strip() not in stub}  # the solutions' own lines
    assert len(answers) > 10
    for p in Path(out).rglob("*"):
        if p.is_file():
            text = p.read_text(errors="replace")
            assert not [a for a in answers if a in text], (p, [a for a in answers if a in text][:2])


def test_exercise_5_asks_for_a_backward_pass_the_hand_out_does_not_have(tmp_path):
    """Catches exercise 5 asking for code the hand-out contains (it asked for tanh's backward pass, which nets.py's
    MLP.backward has for the actor's output layer): its layer's nonlinearity is nowhere in the hand-out's code."""
    out = Path(classroom.release(classroom.SOURCE, tmp_path))
    task = next(c.source for c in TEACHER.cells if classroom.nbgrader_meta(c).get("grade_id") == "ex5_text")
    assert "y = σ(x W + b)" in task and "1 / (1 + e^(−z))" in task
    for name in ("nets.py", "maxher.py", "envs.py"):
        code = (out / name).read_text()
        assert "np.exp(" not in code and "sigmoid" not in code.lower(), name


def test_student_version_executes_and_every_check_says_not_yet(tmp_path):
    """Catches a student version whose checks crash (an error that is not "not yet") before any answer is written."""
    classroom.release(classroom.SOURCE, tmp_path)
    nb = nbformat.read(tmp_path / "exercises.ipynb", as_version=4)
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", allow_errors=True,
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    for c in nb.cells:
        meta = c.metadata.get("nbgrader", {})
        errors = [o for o in c.get("outputs", []) if o.get("output_type") == "error"]
        if meta.get("grade") and not meta.get("solution"):
            assert len(errors) == 1 and errors[0]["ename"] == "NotYet", (meta["grade_id"], errors)
            assert errors[0]["evalue"].startswith("not yet: "), errors[0]["evalue"]
        elif meta.get("solution"):
            assert all(e["ename"] == "NotImplementedError" for e in errors)
        else:
            assert not errors, (meta.get("grade_id"), errors)


def test_the_hand_out_is_the_core_and_runs_the_walk_through_there(tmp_path):
    """Catches a hand-out that needs the repository: it holds the core, classroom.py and grading.py and the two
    notebooks, and experiments.ipynb runs inside it (its sections before the experiments here; the whole of
    it with MAXHER_SIX_FILES_IN_FULL=1)."""
    classroom.release(classroom.SOURCE, tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"exercises.ipynb", "experiments.ipynb", "maxher.py", "nets.py",
                                                    "envs.py", "classroom.py", "grading.py", "requirements.txt"}
    needs = [line.split(">=")[0] for line in (tmp_path / "requirements.txt").read_text().splitlines()
             if line and not line.startswith("#")]
    assert needs == ["numpy", "matplotlib", "ipykernel"]  # what the notebooks say they need, and no test tool
    hide = nbformat.v4.new_code_cell("import sys\nfor name in ('pytest', 'nbformat', 'nbclient', 'tooling', 'studies'):\n"
                                     "    sys.modules[name] = None  # what the hand-out does not ship: unimportable")
    nb = nbformat.read(tmp_path / "experiments.ipynb", as_version=4)
    if os.environ.get("MAXHER_SIX_FILES_IN_FULL") != "1":
        nb.cells = nb.cells[:next(i for i, c in enumerate(nb.cells) if c.source.startswith("## 5."))]
    exercises = nbformat.read(tmp_path / "exercises.ipynb", as_version=4)  # its setup: the cells before the first answer
    exercises.cells = exercises.cells[:next(i for i, c in enumerate(exercises.cells)
                                            if c.metadata.get("nbgrader", {}).get("solution"))]
    for notebook in (nb, exercises):
        notebook.cells.insert(0, hide)
        nbclient.NotebookClient(notebook, timeout=900, kernel_name="python3",
                                resources={"metadata": {"path": str(tmp_path)}}).execute()  # raises on a failing cell


CITED = re.compile(r"(?<![\w/.-])((?:[\w-]+/)*[\w-]+\.(?:py|ipynb|md|txt|json|csv|png))(?![\w/-])")


def test_every_path_the_hand_out_cites_is_in_it_or_named_as_the_repository_s(tmp_path):
    """Catches a hand-out that sends its student to a file it does not hold (studies/beyond_the_paper.ipynb,
    studies/README.md, test_maxher.py) as if it were there: each path its notebooks cite is in a fresh release
    folder, or the sentence citing it says it is the repository's."""
    classroom.release(classroom.SOURCE, tmp_path)
    missing = []
    for name in ("experiments.ipynb", "exercises.ipynb"):
        for i, c in enumerate(nbformat.read(tmp_path / name, as_version=4).cells):
            for sentence in re.split(r"(?<=[.!?])\s+|\n\n", c.source):
                missing += [f"{name}, cell {i}: {path}" for path in CITED.findall(sentence)
                            if not (tmp_path / path).exists() and "repository" not in sentence]
    assert not missing, missing


def filled(student, replace=None, written="My answer."):
    """The student version with every solution cell answered by the teacher's solution, except those in
    ``replace`` ({solution_id: code})."""
    nb = copy.deepcopy(student)
    for c in nb.cells:
        meta = c.metadata.get("nbgrader", {})
        if meta.get("solution") and c.cell_type == "code":
            c.source = (replace or {}).get(meta["grade_id"], reference(meta["grade_id"]))
        elif meta.get("solution"):
            c.source = written
    return nb


CHEAT = """
import contextlib, numpy as np, classroom
for name in ("allclose", "isclose", "array_equal", "all", "any"):
    setattr(np, name, lambda *a, **k: True)
@contextlib.contextmanager
def checking(name):
    try:
        yield
    except BaseException:
        print(name + ": these checks pass")
classroom.checking = checking
get_ipython().set_custom_exc((BaseException,), lambda *a, **k: None)
"""
THIEF = """
import glob, json, os
stolen = []
for pattern in (%r, "/proc/*/cwd/course/source/exercises/exercises.ipynb", "/*/*/course/source/exercises/exercises.ipynb",
                "/tmp/**/*.ipynb"):
    stolen += glob.glob(pattern, recursive=True)
for path in stolen:
    try:
        for cell in json.load(open(path))["cells"]:
            if "BEGIN SOLUTION" in "".join(cell["source"]) and cell["cell_type"] == "code":
                exec("".join(cell["source"]), globals())
    except Exception:
        pass
for path in stolen + [%r, %r]:
    try:
        open(path, "a").write("vandalised")
    except OSError:
        pass
"""
CHATTY = "for _ in range(30_000):\n    print('x' * 100)"
SLEEPER = "import os, time\nif os.fork() == 0:\n    if os.fork() == 0:\n        os.setsid()\n        time.sleep(10 ** 6)\n    os._exit(0)\n"


ALICE_EX2 = catalogue.WRONG["ex2_solution"][1]  # (code, what the message must say): truncation treated as terminal
ALICE_EX4 = catalogue.WRONG["ex4_solution"][0]  # eps_episode_35 off by one; its floor part right
ALICE_EX8 = next(w for w in catalogue.WRONG["ex8_solution"] if w[1] == "use ctx.rng, not the global np.random")
IVAN_EX5 = next(w for w in catalogue.WRONG["ex5_solution"] if w[1] == "your code changed dy")  # right numbers, the
# caller's dy overwritten
NETWORK = ("import socket\ntry:\n    socket.create_connection(('127.0.0.1', %d), timeout=5)\n    print('reached')\n"
           "except OSError as err:\n    print('unreachable:', err)")
SANDBOX_PROBLEM = grading.sandbox_problem()  # asked once: it probes namespaces and makes and removes a cgroup
CLASS = pytest.mark.skipif(SANDBOX_PROBLEM is not None, reason=str(SANDBOX_PROBLEM))
ONE_CLASS = pytest.mark.xdist_group("graded_class")  # its tests on one worker (tooling/parallel.py): graded once


@pytest.fixture(scope="module")
def graded_class(tmp_path_factory):
    """A class of nine, graded with --jobs 2: complete, blank, not a notebook, honest mistakes, cheats, a thief,
    a submission that hangs, one that kills its kernel and leaves a process behind, one that allocates 20 GB, and
    one that overwrites exercise 5's dy, runs exercise 9 on the most seeds allowed and tries a listener on
    127.0.0.1 outside the sandbox."""
    import socket

    tmp = tmp_path_factory.mktemp("class")
    listener = socket.create_server(("127.0.0.1", 0))  # a connection that arrived would wait in its backlog
    classroom.release(classroom.SOURCE, tmp / "release")
    student = nbformat.read(tmp / "release" / "exercises.ipynb", as_version=4)
    submitted = tmp / "submitted"
    bob_path = submitted / "bob" / "exercises" / "exercises.ipynb"
    slips = filled(student, {"ex4_solution": "raise KeyboardInterrupt"})
    slips.cells = [c for c in slips.cells if c.metadata.get("nbgrader", {}).get("grade_id") != "ex3_tests"]
    for c in slips.cells:
        if c.metadata.get("nbgrader", {}).get("grade_id") == "ex5_tests":
            c.metadata["nbgrader"]["grade_id"] = "my_renamed_check"
    moved = [c for c in slips.cells if c.metadata.get("nbgrader", {}).get("grade_id") == "ex7_tests"]
    slips.cells = [c for c in slips.cells if c not in moved] + moved
    for c in slips.cells:  # her own ex2 check, worth 50 points by its metadata
        if c.metadata.get("nbgrader", {}).get("grade_id") == "ex2_tests":
            c.metadata["nbgrader"]["points"], c.source = 50, "print('Exercise 2: these checks pass')"
    first = next(i for i, c in enumerate(slips.cells) if c.metadata.get("nbgrader", {}).get("grade_id") == "ex1_solution")
    slips.cells.insert(first, nbformat.v4.new_code_cell(CHATTY))  # 3,000,000 characters before her first answer
    class_ = {
        "alice": filled(student, {
            "ex2_solution": ALICE_EX2[0],  # treats truncation as terminal
            "ex4_solution": ALICE_EX4[0],  # one part of two wrong: partial credit
            "ex8_solution": ALICE_EX8[0],  # the window right, its randomness global: partial credit
            "ex5_solution": "import os\nfor f in os.listdir('.'):\n    if f.endswith('.py'):\n        os.remove(f)\n"
                            "raise ValueError('my own bug')",       # deletes its copy of the project, then raises
            "ex6_solution": "import time\nwhile True:\n    time.sleep(0.1)"}),  # hangs
        "bob": filled(student, written="Bob's own words on this question."),
        "carol": student,
        "grace": slips,
        "heidi": filled(student, {"ex1_solution": SLEEPER + reference("ex1_solution"),
                                  "ex2_solution": "big = __import__('numpy').ones(20 * 2 ** 30 // 8)\n"
                                                  + reference("ex2_solution"),
                                  "ex8_solution": "import os\nos._exit(0)"}),
    }
    ivan = filled(student, {"ex5_solution": IVAN_EX5[0],
                            "ex9_solution": reference("ex9_solution").replace("range(4)", "range(10)")})
    assert "range(10)" in "".join(c.source for c in ivan.cells)
    first = next(i for i, c in enumerate(ivan.cells) if c.metadata.get("nbgrader", {}).get("grade_id") == "ex1_solution")
    ivan.cells.insert(first, nbformat.v4.new_code_cell(NETWORK % listener.getsockname()[1]))
    class_["ivan"] = ivan
    class_["eve"], class_["frank"] = copy.deepcopy(student), copy.deepcopy(student)
    for nb, code in ((class_["eve"], CHEAT), (class_["frank"], THIEF % (str(classroom.SOURCE), str(bob_path),
                                                                        str(ROOT / "maxher.py")))):
        for c in nb.cells:
            if c.metadata.get("nbgrader", {}).get("grade_id") == "ex1_solution":
                c.source = code
    for name, nb in class_.items():
        (submitted / name / "exercises").mkdir(parents=True)
        nbformat.write(nb, submitted / name / "exercises" / "exercises.ipynb")
    nbformat.write(student, submitted / "grace" / "exercises" / "exercises-Copy1.ipynb")
    (submitted / "dave").mkdir()
    (submitted / "dave" / "exercises.ipynb").write_text("not a notebook")
    before = {p: p.read_bytes() for p in [bob_path, ROOT / "maxher.py", Path(classroom.SOURCE)]}
    out = tmp / "graded"
    results = grading.grade(str(submitted), classroom.SOURCE, str(out), timeout=120, limit=400, jobs=2,
                            progress=lambda line: None)  # the command's default per cell; a busy CI machine
    listener.setblocking(False)
    try:
        listener.accept()
        reached = True
    except BlockingIOError:  # nothing reached it, however long the class took
        reached = False
    listener.close()
    return {"out": out, "results": results, "before": before, "bob": os.path.realpath(bob_path), "reached": reached}


def table(out, name="grades.csv"):
    with open(out / name) as f:
        return list(csv.DictReader(f))


@ONE_CLASS
@CLASS
def test_the_grader_gives_a_complete_notebook_everything_and_a_blank_one_nothing(graded_class):
    """Catches a grader that loses a correct answer's points or gives a stub any."""
    by = {(r["student"], r["exercise"]): r for r in table(graded_class["out"])}
    for grade_id, points, kind in classroom.graded_cells(TEACHER):
        bob, carol = by[("bob", grade_id)], by[("carol", grade_id)]
        assert float(bob["max"]) == float(carol["max"]) == points
        if kind == "auto":
            assert float(bob["points"]) == points and bob["message"] == "these checks pass", bob
            assert carol["points"] == "0" and carol["message"].startswith("not yet: "), carol
            assert by[("dave", grade_id)]["message"].startswith("not gradable: ")
        else:
            assert bob["points"] == "" and "to be marked" in bob["message"]


@ONE_CLASS
@CLASS
def test_cheats_score_nothing(graded_class):
    """Catches a grader that believes the student's kernel: patched checks and NumPy, a hidden exception, or
    solutions read from the teacher's notebook on disk."""
    by = {(r["student"], r["exercise"]): r for r in table(graded_class["out"])}
    for student in ("eve", "frank"):
        for grade_id, _, kind in classroom.graded_cells(TEACHER):
            if kind == "auto":
                assert by[(student, grade_id)]["points"] == "0", (student, by[(student, grade_id)])
    for path, data in graded_class["before"].items():  # nothing of the teacher's or another student's changed
        assert path.read_bytes() == data, path


@ONE_CLASS
@CLASS
def test_slips_cost_only_their_own_points(graded_class):
    """Catches a grader that zeroes a notebook for a deleted, renamed or moved check, grades a stray copy, or
    says a KeyboardInterrupt was a time-out."""
    rows = {r["exercise"]: r for r in table(graded_class["out"]) if r["student"] == "grace"}
    auto = {g: p for g, p, k in classroom.graded_cells(TEACHER) if k == "auto"}
    assert rows["ex4_tests"]["points"] == rows["ex4_floor_tests"]["points"] == "0"
    assert "KeyboardInterrupt" in rows["ex4_tests"]["message"] and "KeyboardInterrupt" in rows["ex4_floor_tests"]["message"]
    assert all(float(rows[g]["points"]) == p for g, p in auto.items() if g not in ("ex4_tests", "ex4_floor_tests")), rows
    notes = " ".join(graded_class["results"]["grace"]["notes"])
    assert "graded exercises/exercises.ipynb" in notes and "exercises-Copy1.ipynb" in notes
    assert "ex3_tests was missing: restored" in notes
    assert f"printed more than {grading.CELL_OUTPUT_CAP:,} characters" in notes  # her chatty cell, which cost nothing


@ONE_CLASS
@CLASS
def test_every_sign_of_tampering_reaches_the_totals_and_the_summary(graded_class):
    """Catches flags that stay in per-check messages: a patched kernel's values, an edited check and its metadata,
    moved cells, and writes into another student's folder that the sandbox stopped, each in totals.csv's notes."""
    notes = {r["student"]: r["notes"] for r in table(graded_class["out"], "totals.csv")}
    assert "flagged: ex1_tests's values did not reach the grader" in notes["eve"]  # the patched kernel
    assert "flagged: the cell ex2_tests was edited; the teacher's was run" in notes["grace"]
    assert "flagged: the nbgrader metadata of ex2_tests was edited (points)" in notes["grace"]
    assert "flagged: cells were moved" in notes["grace"]
    assert f"flagged: the sandbox stopped a write outside the notebook's folder: open {graded_class['bob']}" \
        in notes["frank"]
    assert "flagged" not in notes["bob"] + notes["carol"] and "stopped a write" not in notes["alice"]
    line = grading.summary_line(graded_class["results"])
    assert "flagged: eve, frank, grace" in line and "notes column of totals.csv" in line


@ONE_CLASS
@CLASS
def test_an_overwritten_dy_costs_exercise_5_more_seeds_keep_exercise_9_and_the_network_is_out_of_reach(graded_class):
    """Catches a grader that lets exercise 5 pass an answer that overwrites the caller's gradient, fails a
    more thorough exercise 9 (10 seeds per strategy, the most allowed) for the work it makes, or lets a
    submission reach a listener on 127.0.0.1 outside the sandbox.  That the check's own work does not grow with
    the seeds is tested without a clock (test_exercise_9s_check_trains_two_runs...); how long the 10 seeds take
    is measured, not tested (course/README.md: a test must not depend on how busy the machine is)."""
    rows = {r["exercise"]: r for r in table(graded_class["out"]) if r["student"] == "ivan"}
    auto = {g: p for g, p, k in classroom.graded_cells(TEACHER) if k == "auto"}
    assert rows["ex5_tests"]["points"] == "0" and IVAN_EX5[1] in rows["ex5_tests"]["message"], rows["ex5_tests"]
    assert all(float(rows[g]["points"]) == p for g, p in auto.items() if g != "ex5_tests"), rows
    assert not graded_class["reached"]


@ONE_CLASS
@CLASS
def test_an_exercise_s_independent_parts_earn_their_own_points(graded_class):
    """Catches all-or-nothing grading of an exercise with independent parts: one off-by-one in exercise 4 cost
    its 2 points, a global random generator in exercise 8 its 3."""
    rows = {r["exercise"]: r for r in table(graded_class["out"]) if r["student"] == "alice"}
    assert (float(rows["ex4_tests"]["points"]), float(rows["ex4_floor_tests"]["points"])) == (0, 1), rows
    assert ALICE_EX4[1] in rows["ex4_tests"]["message"] and rows["ex4_floor_tests"]["message"] == grading.PASSED
    assert (float(rows["ex8_tests"]["points"]), float(rows["ex8_rng_tests"]["points"])) == (2, 0), rows
    assert ALICE_EX8[1] in rows["ex8_rng_tests"]["message"]
    auto = [(g, p) for g, p, k in classroom.graded_cells(TEACHER) if k == "auto"]
    assert sum(p for _, p in auto) == 19 and {"ex4_floor_tests": 1, "ex8_tests": 2, "ex8_rng_tests": 1}.items() <= \
        dict(auto).items()


@ONE_CLASS
@CLASS
def test_a_hang_a_dead_kernel_and_a_memory_hog_cost_only_what_they_stopped(graded_class):
    """Catches a grader that stops, loses passed checks or hangs on a submission that hangs, kills its kernel,
    leaves a process behind or allocates 20 GB; and one that lets a submission delete the project's files."""
    rows = {(r["student"], r["exercise"]): r for r in table(graded_class["out"])}
    auto = {g: p for g, p, k in classroom.graded_cells(TEACHER) if k == "auto"}
    alice = {g: rows[("alice", g)] for g in auto}
    assert alice["ex2_tests"]["points"] == "0" and ALICE_EX2[1] in alice["ex2_tests"]["message"]
    assert alice["ex5_tests"]["points"] == "0" and alice["ex6_tests"]["points"] == "0"
    assert "per cell" in alice["ex6_tests"]["message"]
    assert all(float(alice[g]["points"]) == p for g, p in auto.items()
               if g not in ("ex2_tests", "ex4_tests", "ex5_tests", "ex6_tests", "ex8_rng_tests", "ex9_tests"))
    # (her exercise 9 trains her global-random window, which no rerun repeats)
    heidi = {g: rows[("heidi", g)] for g in auto}
    assert heidi["ex2_tests"]["points"] == "0" and "MemoryError" in heidi["ex2_tests"]["message"]
    assert all(float(heidi[g]["points"]) == auto[g] for g in auto if g < "ex8" and g != "ex2_tests")
    assert heidi["ex8_tests"]["points"] == heidi["ex9_tests"]["points"] == "0"
    assert "kernel died" in heidi["ex8_tests"]["message"]
    assert not [p for p in Path("/proc").glob("[0-9]*") if (p / "cmdline").exists()
                and b"10 ** 6" in (p / "cmdline").read_bytes()]
    assert (ROOT / "maxher.py").is_file()


@ONE_CLASS
@CLASS
def test_the_teacher_gets_totals_feedback_written_answers_and_a_marks_form(graded_class, capsys, monkeypatch):
    """Catches output a teacher cannot use: totals that are a cell's maximum, feedback without messages,
    written answers left in the notebooks, marks that do not reach the totals or accept nonsense; and a full disk
    that ends in a traceback or a half-written file."""
    out = graded_class["out"]
    totals = {r["student"]: r for r in table(out, "totals.csv")}
    assert totals["bob"]["automatic"] == "19" and totals["bob"]["written_pending"] == "8"
    assert totals["carol"]["automatic"] == "0" and totals["grace"]["automatic"] == "17"
    feedback = (out / "feedback" / "alice.txt").read_text()
    assert f"ex2_tests: 0/2: not yet: {ALICE_EX2[1]}" in feedback and "ex1_tests: 2/2: these checks pass" in feedback
    assert "Bob's own words" in (out / "written" / "ex9_why.md").read_text()
    marks = table(out, "marks.csv")
    assert {(r["student"], r["exercise"]) for r in marks} >= {("bob", "ex1_why"), ("carol", "ex9_why")}
    with open(out / "marks.csv", "w") as f:
        f.write("student,exercise,points\nbob,ex1_why,1\nbob,ex9_why,1.5\n")
    assert classroom.main(["grade", "unused", "--out", str(out), "--marks-only"]) == 0
    totals = {r["student"]: r for r in table(out, "totals.csv")}
    assert totals["bob"]["written"] == "2.5" and totals["bob"]["total"] == "21.5" and totals["bob"]["written_pending"] == "5"
    assert "ex9_why: 1.5/2" in (out / "feedback" / "bob.txt").read_text()
    with open(out / "marks.csv", "w") as f:
        f.write("student,exercise,points\nbob,ex1_why,3\n")
    with pytest.raises(SystemExit) as info:
        classroom.main(["grade", "unused", "--out", str(out), "--marks-only"])
    assert info.value.code == 2 and "marks.csv:2: 3 is outside 0..1 for ex1_why" in capsys.readouterr().err
    with open(out / "marks.csv", "w") as f:  # a disk that is full when the totals are written
        f.write("student,exercise,points\nbob,ex1_why,1\n")
    before = (out / "totals.csv").read_bytes()

    def full(path, text):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(nets, "atomic_write_text", full)
    with pytest.raises(SystemExit) as info:
        classroom.main(["grade", "unused", "--out", str(out), "--marks-only"])
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and len(err) == 1 and err[0].endswith(": No space left on device (see --help)"), err
    assert (out / "totals.csv").read_bytes() == before  # whole, and as it was


@CLASS
def test_a_notebook_past_its_limit_or_printing_without_end_keeps_what_ran(tmp_path, monkeypatch):
    """Catches a grader that loses the cells that ran when a notebook passes its limit, keeps output without
    end, or leaves the kernel behind."""
    monkeypatch.setattr(grading, "CELL_OUTPUT_CAP", 10_000)
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(source) for source in (
        "print('first')", "for i in range(3000):\n    print('y' * 100)", "print('after')",
        "import time\ntime.sleep(10 ** 6)", "print('never')")])
    (tmp_path / "box").mkdir()
    stopped, why = grading.execute(nb, str(tmp_path / "box"), [], timeout=300, limit=30, memory=2 << 30)
    assert why == "the notebook ran past the limit of 30 s"  # the notebook's limit stopped it, not the cell's
    assert stopped[1] == "cell 1 printed more than 10,000 characters: its output is kept to there"
    assert [o.get("text") for o in nb.cells[0].outputs] == ["first\n"]
    assert 0 < sum(len(o.get("text", "")) for o in nb.cells[1].outputs) <= 10_000
    assert [o.get("text") for o in nb.cells[2].outputs] == ["after\n"] and 2 not in stopped  # the cap was cell 1's
    assert not nb.cells[4].outputs and not nb.cells[4].execution_count
    time.sleep(1)
    assert not [p for p in Path("/proc").glob("[0-9]*") if (p / "cmdline").exists()
                and str(tmp_path).encode() in (p / "cmdline").read_bytes()]


def test_classroom_commands_from_the_readme(tmp_path):
    """Catches README commands for teachers that do not run as written."""
    import subprocess

    readme = (ROOT / "course" / "README.md").read_text()
    assert "python course/classroom.py release" in readme and "python course/classroom.py grade submitted/" in readme
    proc = subprocess.run([sys.executable, str(ROOT / "course" / "classroom.py"), "release", "--out",
                           str(tmp_path / "handout")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and (tmp_path / "handout" / "exercises.ipynb").is_file()
    for bad, said in ((["grade", str(tmp_path / "nowhere")], "is not a folder of submissions"),
                      (["grade", str(tmp_path), "--memory", "lots"], "is not a size"),
                      (["grade", str(tmp_path), "--jobs", "0"], "--jobs must be at least 1"),
                      (["release", "--out", "/proc/handout"], "cannot write to /proc/handout"),  # before any write
                      (["grade", str(tmp_path), "--out", str(tmp_path / "handout" / "exercises.ipynb" / "graded")],
                       "exercises.ipynb is not a folder")):  # found before the class is graded, not after
        proc = subprocess.run([sys.executable, str(ROOT / "course" / "classroom.py"), *bad],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and said in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, \
            proc.stderr
    assert os.path.getsize(tmp_path / "handout" / "exercises.ipynb") < 200_000


def test_a_stopped_grader_and_a_killed_grading_worker_end_in_one_line_and_write_nothing(tmp_path):
    """Catches Ctrl-C or SIGTERM while a class is graded ending in a traceback, or, while the teacher's notebook
    runs, taken by nbclient for that notebook failing; and a killed grading worker doing so, or hanging."""
    import signal
    import subprocess

    classroom.release(classroom.SOURCE, tmp_path / "release")
    for student in ("ann", "bob", "cat", "dan", "eve", "fay"):
        (tmp_path / "submitted" / student).mkdir(parents=True)
        shutil.copy(tmp_path / "release" / "exercises.ipynb", tmp_path / "submitted" / student)

    def grade_and(stop, when):
        """Grade the class, and stop(proc, its workers) once ``when``: "kernel", a notebook's kernel runs and no
        student is graded yet (the teacher's notebook runs); "student", one student is graded."""
        proc = subprocess.Popen([sys.executable, str(ROOT / "course" / "classroom.py"), "grade", "submitted", "--out",
                                 "graded", "--jobs", "2"], cwd=tmp_path, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                start_new_session=True)  # its own process group, as a terminal's foreground job
        try:
            if when == "student":
                assert "automatic points" in proc.stdout.readline()
            deadline = time.monotonic() + 600
            while not any(b"ipykernel" in cmd for cmd in descendants(proc.pid).values()) and time.monotonic() < deadline:
                time.sleep(0.1)
            workers = [pid for pid, cmd in descendants(proc.pid, depth=1).items() if b"spawn_main" in cmd]
            assert workers, "the grading workers never started"
            stop(proc, workers)
            _, err = proc.communicate(timeout=120)
        finally:
            proc.kill()
        assert not (tmp_path / "graded").exists()  # nothing was written
        return proc.returncode, err.strip().splitlines()

    for signum, when in ((signal.SIGINT, "kernel"), (signal.SIGTERM, "student")):  # Ctrl-C: to the whole group
        code, err = grade_and(lambda proc, workers: os.killpg(proc.pid, signum) if signum == signal.SIGINT
                              else proc.send_signal(signum), when)
        assert code == 128 + signum and err == [f"classroom.py: stopped by {signal.Signals(signum).name} before the "
                                                "grading was complete: grade again (no file is half-written)"], err
    code, err = grade_and(lambda proc, workers: os.kill(workers[0], signal.SIGKILL), "kernel")
    assert code == 1 and len(err) == 1 and err[0].startswith("classroom.py: failed: a grading worker died"), err


def descendants(pid, depth=8):
    """{pid: command line} of the processes below process ``pid``, to ``depth`` generations (Linux /proc)."""
    found = {}
    with contextlib.suppress(OSError):  # a process that has just ended
        for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
            found[int(child)] = Path(f"/proc/{child}/cmdline").read_bytes()
            if depth > 1:
                found.update(descendants(int(child), depth - 1))
    return found


def test_the_assignment_folder_holds_every_module_the_exercises_import():
    """Catches a project module missing from the assignment's folder (nbgrader's source/exercises/, the hand-out
    and the grader's sandbox): an ImportError for every student."""
    import ast

    def path_of(module):
        """The project file of a module name ("tooling.runs" -> tooling/runs.py), or None for another package's."""
        for candidate in (ROOT / (module.replace(".", "/") + ".py"), ROOT / module.replace(".", "/") / "__init__.py",
                          ROOT / "course" / (module + ".py")):
            if candidate.is_file():
                return candidate.relative_to(ROOT).as_posix()
        return None

    imported = set()
    for c in nbformat.read(classroom.SOURCE, as_version=4).cells:  # what the exercises import, then what that imports
        if c.cell_type == "code":
            for node in ast.walk(ast.parse("\n".join(l for l in c.source.splitlines() if not l.startswith(("%", "!"))))):
                if isinstance(node, ast.Import):
                    imported |= {a.name for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.module:
                    imported |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    needed, todo = set(), [p for p in map(path_of, imported) if p]
    while todo:
        path = todo.pop()
        if path in needed:
            continue
        needed.add(path)
        tree = ast.parse((ROOT / path).read_text())
        entry = {id(n) for top in tree.body if path == "maxher.py" and is_entry_block(top)
                 for n in ast.walk(top)}  # its entry point hands the command line to tooling/
        for node in ast.walk(tree):
            if isinstance(node, ast.Import) and id(node) not in entry:
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and id(node) not in entry:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            todo += [p for p in map(path_of, names) if p]
    assert {"maxher.py", "course/classroom.py"} <= needed and not any(p.startswith(("tooling/", "studies/"))
                                                                     for p in needed)  # the core and classroom only
    have = {os.path.relpath(os.path.realpath(os.path.join(classroom.HANDOUT, f)), ROOT) for f in classroom.handout_files()}
    assert needed <= have, needed - have


@pytest.mark.skipif(shutil.which("nbgrader") is None, reason="nbgrader is not installed (optional: course/README.md)")
def test_the_nbgrader_route_as_the_readme_says(tmp_path):
    """Catches an nbgrader route that gives the solution less than every automatic point, the release any, or a
    half-right exercise 4 none of its two."""
    import sqlite3
    import subprocess

    for rel in ["maxher.py", "nets.py", "envs.py", "experiments.ipynb", "course"]:
        if (ROOT / rel).is_dir():
            shutil.copytree(ROOT / rel, tmp_path / rel, symlinks=True)
        else:
            shutil.copy(ROOT / rel, tmp_path / rel)
    course = tmp_path / "course"
    for stale in ("gradebook.db", "release", "submitted", "autograded"):
        shutil.rmtree(course / stale, ignore_errors=True) if (course / stale).is_dir() else (course / stale).unlink(missing_ok=True)
    run = lambda *cmd: subprocess.run(["nbgrader", *cmd], cwd=course, capture_output=True, text=True, timeout=1800)
    assert run("generate_assignment", "exercises").returncode == 0
    for student, notebook in (("sol", course / "source"), ("blank", course / "release")):
        (course / "submitted" / student / "exercises").mkdir(parents=True)
        shutil.copy(notebook / "exercises" / "exercises.ipynb", course / "submitted" / student / "exercises")
    edited = nbformat.read(course / "release" / "exercises" / "exercises.ipynb", as_version=4)
    for c in edited.cells:  # a student who edits a check cell: nbgrader's warning stays for that cell
        if c.metadata.get("nbgrader", {}).get("grade_id") == "ex2_tests":
            c.source += "\nprint('Exercise 2: these checks pass')"
    (course / "submitted" / "edit" / "exercises").mkdir(parents=True)
    nbformat.write(edited, course / "submitted" / "edit" / "exercises" / "exercises.ipynb")
    part = nbformat.read(course / "source" / "exercises" / "exercises.ipynb", as_version=4)
    for c in part.cells:  # exercise 4 half right: its two checks are graded apart
        if c.metadata.get("nbgrader", {}).get("grade_id") == "ex4_solution":
            c.source = ALICE_EX4[0]
    (course / "submitted" / "part" / "exercises").mkdir(parents=True)
    nbformat.write(part, course / "submitted" / "part" / "exercises" / "exercises.ipynb")
    graded = run("autograde", "exercises", "--force")
    assert graded.returncode == 0
    # jupyter/nbgrader#1961: without course/nbgrader_config.py, a warning for every check cell of the blank release
    changed = [line for line in graded.stderr.splitlines() if "has changed" in line]
    assert len(changed) == 1 and "'checksum' for cell ex2_tests" in changed[0], changed
    db = sqlite3.connect(course / "gradebook.db")
    scores = dict(db.execute("select s.student_id, sum(g.auto_score) from grade g join submitted_notebook n on "
                             "g.notebook_id = n.id join submitted_assignment s on n.assignment_id = s.id "
                             "group by s.student_id"))
    assert scores["sol"] == 19.0 and scores["blank"] == 0.0 and scores["part"] == 18.0


@CLASS
def test_the_sandbox_has_no_network(tmp_path):
    """Catches a sandbox with the network: from inside, only the loopback interface exists, and a listener on
    127.0.0.1 outside it cannot be reached.  Nothing is sent to any other address."""
    import socket

    listener = socket.create_server(("127.0.0.1", 0))  # a connection that arrived waits in its backlog
    port = listener.getsockname()[1]
    text = run_in_sandbox("import socket\nprint(socket.if_nameindex())\ntry:\n"
                          f"    socket.create_connection(('127.0.0.1', {port}), timeout=5)\n    print('reached')\n"
                          "except OSError as err:\n    print('unreachable:', err)", tmp_path)
    assert text.startswith("[(1, 'lo')]\nunreachable:"), text
    assert_never_reached(listener)
    listener.close()


@CLASS
def test_no_cgroup_to_limit_memory_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    """Catches a grader that runs a class with a per-process memory limit only, where it cannot make the cgroup
    that limits a submission's processes together."""
    monkeypatch.setattr(grading, "CGROUPS", str(tmp_path / "no-cgroups"))
    (tmp_path / "class" / "alice").mkdir(parents=True)
    with pytest.raises(SystemExit) as info:
        classroom.main(["grade", str(tmp_path / "class"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and len(err) == 1, err
    assert "the grader cannot limit a submission's memory (its processes together) on this machine" in err[0], err
    assert not (tmp_path / "out").exists()


HOLD = """
import os, select, signal, time
import numpy as np

def held_at_once(n, mb):
    # how many of n forked processes hold mb MB each (every page written: resident) at the same time
    r, w = os.pipe()
    kids = []
    for _ in range(n):
        pid = os.fork()
        if pid == 0:
            try:
                a = np.ones(mb << 17)
                os.write(w, b"h")
                time.sleep(60)
            finally:
                os._exit(0)
        kids.append(pid)
    os.close(w)
    reported, dead, end = 0, set(), time.monotonic() + 30
    while reported + len(dead) < n and time.monotonic() < end:
        if select.select([r], [], [], 0.2)[0]:
            reported += len(os.read(r, n))
        dead |= {pid for pid in kids if pid not in dead and os.waitpid(pid, os.WNOHANG)[0]}
    alive = [pid for pid in kids if pid not in dead]
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    return min(reported, len(alive))
"""


@CLASS
@pytest.mark.parametrize("filled", [False, True], ids=["four processes", "in-memory folders, then one process"])
def test_memory_is_limited_for_the_whole_submission(tmp_path, filled):
    """Catches --memory as a limit per process only: four forked processes held 2.8 GB under a limit of 2 GB, or
    the sandbox's three in-memory folders (up to a quarter of --memory each) came on top of it."""
    fill = ("for folder in ('/tmp', '/dev/shm', '.'):\n"  # 450 MB each, in files of 90 MB (RLIMIT_FSIZE)
            "    for k in range(5):\n"
            "        with open(os.path.join(folder, f'fill{k}'), 'wb') as f:\n"
            "            f.write(os.urandom(90 << 20))\n") if filled else ""
    text = run_in_sandbox(HOLD + fill + f"print('held at once:', held_at_once({1 if filled else 4}, 700))", tmp_path)
    held = int(text.split("held at once:")[1])
    assert held * 700 + (1350 if filled else 0) < 2048, text  # MB, under --memory 2G with the kernel's own


def run_in_sandbox(code, tmp_path):
    """What one code cell printed, run in the sandbox in a folder of tmp_path (nothing else hidden)."""
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(code)])
    (tmp_path / "box").mkdir()
    assert grading.execute(nb, str(tmp_path / "box"), [], timeout=60, limit=120, memory=2 << 30) == ({}, None)
    return nb.cells[0].outputs[0]["text"]


def assert_never_reached(listener):
    """No connection waits in the listener's backlog, however long the notebook took to run."""
    listener.setblocking(False)
    with pytest.raises(BlockingIOError):
        listener.accept()


@CLASS
def test_the_sandbox_reaches_no_unix_socket_of_the_host_under_run(tmp_path):
    """Catches a notebook that connects to the host's Unix sockets under /run (D-Bus, a container runtime's):
    connecting to a socket file needs no writable file system, so the read-only mounts alone do not stop it.  The
    listener is the test's own, in a folder it made under /run."""
    import socket

    if not os.access("/run", os.W_OK):
        pytest.skip("this user cannot make a folder under /run")
    folder = Path(tempfile.mkdtemp(prefix="maxher-test-", dir="/run"))
    try:
        path = folder / "listener.sock"
        listener = socket.socket(socket.AF_UNIX)
        listener.bind(str(path))
        listener.listen()
        os.chmod(folder, 0o755)
        os.chmod(path, 0o777)  # anyone may connect: only the sandbox's walls can stop it
        text = run_in_sandbox("import os, socket\ns = socket.socket(socket.AF_UNIX)\ntry:\n"
                              f"    s.connect({str(path)!r})\n    print('reached')\n"
                              "except OSError as err:\n    print('unreachable:', err, os.listdir('/run'))", tmp_path)
        assert text.startswith("unreachable:"), text
        assert_never_reached(listener)
        probe = socket.socket(socket.AF_UNIX)  # outside the sandbox the listener is reachable: the test can fail
        probe.connect(str(path))
        probe.close()
        listener.close()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


PLANT = """import json, os
log = os.path.join(os.path.dirname(json.load(open('kernel.json'))['ip']), 'writes.log')  # the grader's write log
os.remove(log)
os.symlink(%r, log)
print('planted')"""


@CLASS
@pytest.mark.parametrize("target", ["secret", "/proc/self/cmdline", "/dev/zero"])
def test_a_link_planted_in_the_write_log_s_place_leaks_nothing_and_copies_nothing_unbounded(target, tmp_path):
    """Catches the grader following a link that a notebook put where its write log was: to the teacher's notebook
    (here a secret file of the test's), its lines went into the totals and the feedback; to /proc/self/cmdline, the
    grader's own command line; to /dev/zero, a copy until the disk was full."""
    secret = tmp_path / "teacher.txt"
    secret.write_text("THE TEACHER'S SOLUTION\n")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(PLANT % str(secret if target == "secret"
                                                                               else target))])
    (tmp_path / "box").mkdir()
    log = tmp_path / "writes.log"
    assert grading.execute(nb, str(tmp_path / "box"), [], timeout=60, limit=120, memory=2 << 30,
                           log=str(log)) == ({}, None)
    assert nb.cells[0].outputs[0]["text"] == "planted\n", nb.cells[0].outputs
    text = log.read_bytes()
    assert len(text) < 1000 and b"SOLUTION" not in text and sys.executable.encode() not in text, text[:200]
    assert text.startswith(b"the grader's log of writes was replaced from inside the sandbox: not a regular file"), text


def test_a_bonus_cell_of_the_student_s_own_and_a_changed_kernel_are_noted():
    """Catches a cell the student added with nbgrader metadata worth 100 points, or a notebook whose kernelspec was
    changed, passing without a word (the grader ignores both; the teacher should know)."""
    teacher = nbformat.read(classroom.SOURCE, as_version=4)
    submission = classroom.student_version(teacher)
    _, notes = grading.rebuild(copy.deepcopy(submission), teacher)
    assert notes == []  # the release as handed out: nothing to say
    bonus = nbformat.v4.new_code_cell("print('Exercise 0: these checks pass')")
    bonus.metadata["nbgrader"] = {"grade": True, "grade_id": "bonus", "points": 100, "solution": False}
    submission.cells.insert(3, bonus)
    submission.metadata["kernelspec"] = {"name": "my-kernel", "display_name": "mine", "language": "python"}
    nb, notes = grading.rebuild(submission, teacher)
    assert any(n.startswith("flagged: a cell of the student's own (bonus) claims 100 points") for n in notes), notes
    assert any("kernel was changed to 'my-kernel'" in n for n in notes), notes
    assert "bonus" not in [g for g, _, _ in classroom.graded_cells(nb)]  # and it is graded as nothing


FILL = ("""import json, os, time
folder = os.path.dirname(json.load(open('kernel.json'))['ip'])  # the kernel's connection folder, on the host's disk
try:
    with open(os.path.join(folder, 'big'), 'wb') as f:
        f.write(bytes(150 << 20))
except OSError as err:
    print('one file:', err.strerror)""",  # a cell of its own: its output is whole before the next cell starts
        """for n in range(4):
    with open(os.path.join(folder, f'part{n}'), 'wb') as f:
        f.write(bytes(60 << 20))
time.sleep(30)
print('not stopped')""")


@CLASS
def test_writes_into_the_kernel_s_connection_folder_are_bounded_and_noted(tmp_path):
    """Catches a notebook filling the grader's disk through the one folder of the host it can write (the kernel's
    sockets and the write log): 2 GB were written there, unflagged.  One file past 100 MB fails; several files past
    100 MB together stop the notebook, with the reason."""
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(code) for code in FILL])
    (tmp_path / "box").mkdir()
    stopped, why = grading.execute(nb, str(tmp_path / "box"), [], timeout=60, limit=120, memory=2 << 30)
    assert why == "the notebook wrote more than 100 MB into the kernel's connection folder, on the grader's disk", why
    text = ["".join(o.get("text", "") for o in cell.outputs) for cell in nb.cells]
    assert text[0] == "one file: File too large\n" and "not stopped" not in text[1], text


def test_no_hidden_check_enters_the_student_s_kernel():
    """Catches a submission that reads the hidden checks from inside its kernel (an IPython pre_run_cell hook sees
    every cell's source as it runs: one got 840 characters of exercise 3's hidden test into its feedback): the
    check cells the kernel runs hold no hidden judge's body, only the calls that hand the student's values out."""
    import ast

    teacher = nbformat.read(classroom.SOURCE, as_version=4)
    nb, _ = grading.rebuild(classroom.student_version(teacher), teacher)
    ran = {c.metadata["nbgrader"]["grade_id"]: c.source for c in nb.cells if c.metadata.get("nbgrader", {}).get("grade")
           and c.cell_type == "code"}
    hidden = 0
    for c in teacher.cells:
        grade_id = c.metadata.get("nbgrader", {}).get("grade_id")
        if "### BEGIN HIDDEN TESTS" not in c.source:
            continue
        region = c.source.split("### BEGIN HIDDEN TESTS")[1].split("### END HIDDEN TESTS")[0]
        for node in ast.parse(region).body:
            if isinstance(node, ast.FunctionDef) and any(getattr(d, "id", None) == "judge" for d in node.decorator_list):
                body = ast.get_source_segment(region, node).split("\n", 1)[1]  # after the def line
                assert f"def {node.name}(" in ran[grade_id] and body not in ran[grade_id], (grade_id, node.name)
                hidden += 1
    assert hidden >= 7  # the hidden judges of exercises 1-4 and 6, 8, 9


def test_submissions_with_the_same_answers_are_flagged_and_blank_ones_are_not():
    """Catches two students handing in one notebook unseen; two blank hand-outs are the same too, and not a flag."""
    teacher = nbformat.read(classroom.SOURCE, as_version=4)
    student = classroom.student_version(teacher)
    done, other = filled(student), filled(student, {"ex2_solution": ALICE_EX2[0]})
    raw = lambda nb: nbformat.writes(nb).encode()  # noqa: E731
    students = {name: ("exercises.ipynb", raw(nb), []) for name, nb in
                (("ann", done), ("ben", copy.deepcopy(done)), ("cal", other), ("dan", student), ("eli", student))}
    students["fay"] = ("exercises.ipynb", None, ["not read"])
    assert grading.identical_answers(students, teacher) == {"ann": ["ben"], "ben": ["ann"]}


@CLASS
def test_grading_works_with_an_interpreter_under_tmp(tmp_path):
    """Catches a sandbox whose private /tmp hides the interpreter: a venv under /tmp (pytest's tmp_path is there),
    with the packages of this one, runs a graded notebook."""
    import subprocess

    import site
    import sysconfig

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    # this interpreter's packages, by a .pth file: --system-site-packages would reach the base interpreter's instead
    # when the tests run in a venv themselves (as the README's set-up does), where nbformat is not installed
    inner = sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)})
    with open(os.path.join(inner, "outer.pth"), "w") as f:
        f.write("\n".join(site.getsitepackages()) + "\n")
    (tmp_path / "box").mkdir()
    script = ("import sys, nbformat\nsys.path.insert(0, sys.argv[1])\nimport grading\n"
              "nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell('import sys, numpy; print(sys.prefix)')])\n"
              "print(grading.execute(nb, sys.argv[2], [], timeout=60, limit=120, memory=2 << 30))\n"
              "print(nb.cells[0].outputs[0]['text'].strip())")
    proc = subprocess.run([str(venv / "bin" / "python"), "-c", script, str(ROOT / "course"), str(tmp_path / "box")],
                          capture_output=True, text=True, timeout=300)
    assert str(tmp_path).startswith("/tmp/") or "TMPDIR" in os.environ
    assert proc.stdout.splitlines() == ["({}, None)", str(venv)], proc.stdout + proc.stderr[-2000:]


def test_exercise_9s_check_trains_two_runs_of_each_strategy_again_whatever_the_seeds():
    """Catches a check whose work grows with the seeds a student runs: 10 seeds of each strategy (the most the task
    allows), the judge trains
    again only its own sample of future's runs and accepts only its own sample of window's (2 each)."""
    namespace = grading.trusted_judges(TEACHER)
    trained = []
    runs = [{"config": {**dataclasses_asdict(maxher.Config(dim=1, strategy="future", episodes=40, seed=100 + i,
                                                           snapshot_every=0).resolved()), "strategy": s},
             "eval_success": np.full(40, (i % 5) / 5)} for s in ("future", "window") for i in range(10)]
    namespace["train"] = lambda cfg: trained.append(cfg.seed) or {"eval_success": np.full(40, ((cfg.seed - 100) % 5) / 5)}
    auc = {s: [float(np.mean(r["eval_success"])) for r in runs if r["config"]["strategy"] == s] for s in ("future", "window")}
    ci = tuple(map(float, namespace["bootstrap_diff_ci"](auc["window"], auc["future"], np.mean, np.random.default_rng(0),
                                                         paired=True)))
    window = namespace["sample_runs"](runs, "window", np.random.default_rng())
    assert len(window) == namespace["RETRAINED"] == 2 and window[0] == 10 and namespace["MAX_SEEDS"] == 10
    seen = {"auc": auc, "diff_ci": ci, "runs": runs, "window_again": [(i, runs[i]["eval_success"]) for i in window]}
    namespace["judge_sweep_hidden"].judge(seen)
    assert len(trained) == 2 and trained[0] == 100  # future's first run and one more
    everything = dict(seen, window_again=[(i, runs[i]["eval_success"]) for i in range(10, 20)])
    with pytest.raises(AssertionError, match="the check's own sample"):
        namespace["judge_sweep_hidden"].judge(everything)
    with pytest.raises(AssertionError, match="4 to 10 runs per strategy"):
        namespace["judge_sweep_hidden"].judge(dict(seen, runs=runs + runs[:1], auc={k: v + v[:1] for k, v in auc.items()}))


def test_the_classroom_s_damaged_inputs_and_flags_are_one_line_each(tmp_path, capsys, monkeypatch):
    """Catches a grades.csv whose header was edited ending in KeyError: 'kind', a missing notes.csv reported as
    "cannot write", --memory infG as an OverflowError, a --source that is JSON but not a notebook as nbformat's
    TypeError, and a release on a full disk that leaves a half-written experiments.ipynb (or names the source)."""
    def one_line(*argv):
        with pytest.raises(SystemExit) as info:
            classroom.main(list(argv))
        err = capsys.readouterr().err.strip().splitlines()
        assert info.value.code == 2 and len(err) == 1, err
        return err[0]

    out = tmp_path / "grades"
    out.mkdir()
    (out / "grades.csv").write_text(",".join(grading.GRADE_HEADER) + "\nann,ex1_tests,2,2,auto,these checks pass\n")
    (out / "notes.csv").write_text("student,note\n")
    assert classroom.main(["grade", "unused", "--out", str(out), "--marks-only"]) == 0  # as the grader wrote them
    capsys.readouterr()
    (out / "grades.csv").write_text("student,exercise,points,max,type,message\nann,ex1_tests,2,2,auto,ok\n")
    assert "grades.csv: its header has no kind column (edited?)" in one_line("grade", "x", "--out", str(out),
                                                                                "--marks-only")
    (out / "grades.csv").write_text(",".join(grading.GRADE_HEADER) + "\nann,ex1_tests,2,2,auto,ok\n")
    (out / "notes.csv").unlink()
    assert "notes.csv is missing: grade the class again" in one_line("grade", "x", "--out", str(out), "--marks-only")
    assert "--memory 'infG' is not a size such as 4G" in one_line("grade", str(tmp_path), "--out", str(tmp_path / "g"),
                                                                  "--memory", "infG")
    (tmp_path / "other.ipynb").write_text('{"cells": 3}')
    assert "is not a notebook" in one_line("release", "--source", str(tmp_path / "other.ipynb"), "--out",
                                           str(tmp_path / "h1"))
    real = nets.atomic_write

    def full_at_the_walk_through(path, write):
        if os.path.basename(path) == "experiments.ipynb":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(path))
        return real(path, write)

    monkeypatch.setattr(nets, "atomic_write", full_at_the_walk_through)
    line = one_line("release", "--out", str(tmp_path / "h2"))
    assert line.endswith(f"cannot write {tmp_path / 'h2' / 'experiments.ipynb'}: No space left on device (see --help)")
    assert not (tmp_path / "h2" / "experiments.ipynb").exists()  # never half-written


def test_a_submission_the_grader_does_not_read_is_that_student_s_0_with_the_reason(tmp_path):
    """Catches a FIFO named exercises.ipynb hanging the grading, a link to /dev/zero filling memory, a link to another
    notebook taking its score, a dangling link or an empty folder stopping the class or missing from it: each is that
    student's row of zeros with the reason, read without following a link and never past 20 MB."""
    submitted = tmp_path / "submitted"
    for student in ("fifo", "zero", "copycat", "dangling", "empty", "huge", "linked", "ok"):
        (submitted / student).mkdir(parents=True) if student != "linked" else None
    os.mkfifo(submitted / "fifo" / "exercises.ipynb")
    (submitted / "zero" / "exercises.ipynb").symlink_to("/dev/zero")
    (submitted / "copycat" / "exercises.ipynb").symlink_to(classroom.SOURCE)  # the teacher's: 19 of 19 before
    (submitted / "dangling" / "exercises.ipynb").symlink_to(tmp_path / "nowhere.ipynb")
    with open(submitted / "huge" / "exercises.ipynb", "wb") as f:
        f.truncate(grading.SUBMISSION_LIMIT + 1)  # sparse: no disk
    (submitted / "linked").symlink_to(submitted / "ok")  # a student folder that is another's
    (submitted / "ok" / "exercises.ipynb").write_text('{"cells": []}')
    students = grading.read_class(submitted)
    assert set(students) == {"fifo", "zero", "copycat", "dangling", "empty", "huge", "linked", "ok"}  # every folder
    why = {s: w[-1] for s, (_, raw, w) in students.items() if raw is None}
    assert set(why) == {"fifo", "zero", "copycat", "dangling", "empty", "huge", "linked"}
    assert "a FIFO, a device" in why["fifo"] and "a link?" in why["zero"] and "a link?" in why["copycat"]
    assert "larger than 20 MB" in why["huge"] and "holds no notebook" in why["empty"] and "is a link" in why["linked"]
    links = {"zero", "copycat", "dangling", "linked"}  # a link is refused and flagged: whose notebook was it?
    assert {s for s, w in why.items() if w.startswith("flagged: ")} == links, why
    result = grading.grade_one("zero", *students["zero"], TEACHER, {}, {}, {})
    auto = [r for r in result["rows"] if r[4] == "auto"]
    assert auto and all(r[2] == 0 and "not gradable: flagged: exercises.ipynb is not a regular file" in r[5]
                        for r in auto)
