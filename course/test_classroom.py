"""Tests for the classroom: the student version, the grader, and every exercise's checks.

Each check is fed the reference solution (from the teacher's notebook), other correct answers
and a catalogue of known wrong ones (course/catalogue.py, the teacher's): right answers must
pass, every wrong one must get "not yet" with a message that names what is wrong.

Run:  python -m pytest -q
"""

import copy
import csv
import os
import sys
from pathlib import Path

import nbclient
import nbformat
import pytest

import maxher

ROOT = Path(__file__).resolve().parent.parent  # the repository
sys.path.insert(0, str(ROOT / "course"))  # as the exercises import it: `from classroom import checking`
import catalogue  # noqa: E402  (the teacher's answers)
import classroom  # noqa: E402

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
def run_check(solution_id, answer):
    """Execute the notebook's setup, data and earlier reference solutions, then ``answer`` in place of
    ``solution_id``'s cell, then its test cell (hidden tests included).  Returns what the check printed,
    or raises the check's NotYet."""
    test_id = solution_id.replace("_solution", "_tests")
    namespace = {"__name__": "__exercise__"}
    try:
        for c in TEACHER.cells:
            grade_id = c.metadata.get("nbgrader", {}).get("grade_id", "")
            if c.cell_type != "code":
                continue
            if grade_id == solution_id:
                try:  # as in a notebook: an answer cell that raises does not stop its check from running
                    exec(answer, namespace)
                except Exception:
                    pass
                exec(cell(test_id).source, namespace)
                return
            if grade_id == "setup" or grade_id.endswith("_data") or grade_id.endswith("_solution"):
                exec(c.source, namespace)
    finally:
        maxher.STRATEGIES.pop("window", None)
    raise AssertionError(f"no cell {solution_id}")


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
    out = classroom.release(classroom.SOURCE, tmp_path / "exercises.ipynb")
    student = nbformat.read(out, as_version=4)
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


def test_student_version_executes_and_every_check_says_not_yet(tmp_path):
    """Catches a student version whose checks crash (an error that is not "not yet") before any answer is written."""
    out = classroom.release(classroom.SOURCE, tmp_path / "exercises.ipynb")
    nb = nbformat.read(out, as_version=4)
    classroom.copy_project(tmp_path)
    nbclient.NotebookClient(nb, timeout=120, kernel_name="python3", allow_errors=True,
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


def filled(student, replace=None):
    """The student version with every solution cell answered by the teacher's solution, except those in
    ``replace`` ({solution_id: code})."""
    nb = copy.deepcopy(student)
    for c in nb.cells:
        meta = c.metadata.get("nbgrader", {})
        if meta.get("solution") and c.cell_type == "code":
            c.source = (replace or {}).get(meta["grade_id"], reference(meta["grade_id"]))
        elif meta.get("solution"):
            c.source = "My answer."
    return nb


def test_grader_writes_the_expected_csv_for_a_class(tmp_path):
    """Catches a grader that stops on a crashing or hanging submission, lets one submission touch another's
    files, gives points to a wrong answer, or takes none from a stub."""
    student = nbformat.read(classroom.release(classroom.SOURCE, tmp_path / "release.ipynb"), as_version=4)
    submitted = tmp_path / "submitted"
    mixed = filled(student, {
        "ex2_solution": catalogue.WRONG["ex2_solution"][0][0],  # treats truncation as terminal
        "ex5_solution": "import os\nfor f in os.listdir('.'):\n    if f.endswith('.py'):\n        os.remove(f)\n"
                        "raise ValueError('my own bug')",       # deletes the project files, then raises
        "ex6_solution": "import time\nwhile True:\n    time.sleep(0.1)",  # hangs
    })
    for student_name, nb in (("alice", mixed), ("bob", filled(student)), ("carol", student)):
        (submitted / student_name / "exercises").mkdir(parents=True)
        nbformat.write(nb, submitted / student_name / "exercises" / "exercises.ipynb")
    (submitted / "dave").mkdir()
    (submitted / "dave" / "exercises.ipynb").write_text("not a notebook")
    out = tmp_path / "grades.csv"
    rows = classroom.grade(submitted, classroom.SOURCE, out, timeout=60, limit=400)  # generous: a busy CI
    with open(out) as f:
        table = list(csv.DictReader(f))
    assert [list(r.values()) for r in table] == [[str(v) for v in r] for r in rows]
    graded = classroom.graded_cells(TEACHER)
    by = {(r["student"], r["exercise"]): r for r in table}
    assert sorted({r["student"] for r in table}) == ["alice", "bob", "carol", "dave"]
    for grade_id, points, kind in graded:
        assert by[("bob", grade_id)]["points"] == ("" if kind == "manual" else str(points)), grade_id
        assert by[("bob", grade_id)]["total"] == str(points)
        if kind == "auto":
            assert by[("carol", grade_id)]["points"] == "0"
            message = by[("carol", grade_id)]["message"]
            assert message in ("not yet: there is no answer yet (the cell still raises NotImplementedError)",
                               ) or message.endswith("is not defined (write your answer in the cell above and run it)")
            assert by[("dave", grade_id)]["message"].startswith("not gradable: ")
    assert by[("alice", "ex2_tests")]["points"] == "0"
    assert "a time-limit cut-off (truncated) is not terminal" in by[("alice", "ex2_tests")]["message"]
    assert by[("alice", "ex5_tests")]["points"] == "0"
    assert "is not defined (write your answer" in by[("alice", "ex5_tests")]["message"]  # raised before defining it
    assert by[("alice", "ex6_tests")]["points"] == "0"
    assert all(by[("alice", g)]["points"] == str(p) for g, p, k in graded
               if k == "auto" and g not in ("ex2_tests", "ex5_tests", "ex6_tests")), "the others still count"
    assert (ROOT / "maxher.py").is_file()  # the submission deleted only its own sandbox's copy
    assert not list(submitted.rglob("executed.ipynb"))


def test_a_complete_submission_gets_every_automatic_point(tmp_path):
    """Catches a complete, correct submission losing points under the default limits (its speed is measured in
    the README, not asserted here: a test must pass on a busy machine)."""
    student = nbformat.read(classroom.release(classroom.SOURCE, tmp_path / "release.ipynb"), as_version=4)
    (tmp_path / "submitted" / "bob").mkdir(parents=True)
    nbformat.write(filled(student), tmp_path / "submitted" / "bob" / "exercises.ipynb")
    rows = classroom.grade(tmp_path / "submitted", classroom.SOURCE, tmp_path / "g.csv")
    assert sum(float(r[2] or 0) for r in rows) == sum(p for _, p, k in classroom.graded_cells(TEACHER) if k == "auto")


def test_classroom_commands_from_the_readme(tmp_path):
    """Catches README commands for teachers that do not run as written."""
    import subprocess

    readme = (ROOT / "course" / "README.md").read_text()
    assert "python course/classroom.py release" in readme and "python course/classroom.py grade submitted/" in readme
    proc = subprocess.run([sys.executable, str(ROOT / "course" / "classroom.py"), "release", "--out",
                           str(tmp_path / "s.ipynb")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and (tmp_path / "s.ipynb").is_file()
    proc = subprocess.run([sys.executable, str(ROOT / "course" / "classroom.py"), "grade", str(tmp_path / "nowhere")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "is not a folder of submissions" in proc.stderr
    assert os.path.getsize(tmp_path / "s.ipynb") < 200_000


def test_the_grading_sandbox_gets_every_module_the_exercises_import():
    """Catches a project module missing from the copy each submission is graded with (an ImportError for all)."""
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
        for node in ast.walk(ast.parse((ROOT / path).read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            todo += [p for p in map(path_of, names) if p]
    assert {"maxher.py", "course/classroom.py", "studies/sweep.py"} <= needed
    assert needed <= {source for source, _ in classroom.PROJECT_FILES}, needed - {s for s, _ in classroom.PROJECT_FILES}
