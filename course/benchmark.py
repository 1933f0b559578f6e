"""How long grading a class takes, and where the time goes: an ordinary class, graded as course/README.md says.

    python course/benchmark.py --size 100 --jobs 2     # a class of 100; prints seconds per submission, by phase

The class is made from the class test's honest kinds (ordinary_class): complete notebooks, one catalogue mistake,
half done, blank.  This is the teacher's (it reads the catalogue of answers): never handed out.
"""

import copy
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]  # classroom, grading and catalogue; the project's code

import tooling  # noqa: E402

if __name__ == "__main__":
    tooling.front_door("course/benchmark.py")  # before NumPy is imported: one BLAS thread, a stop is one line

import catalogue  # noqa: E402  (the teacher's answers)
import classroom  # noqa: E402
import grading  # noqa: E402
from maxher import Parser, count_type  # noqa: E402
from nets import atomic_write_text  # noqa: E402
from studies.sweep import probe_writable  # noqa: E402


def ordinary_class(source, size, folder):
    """Write ``size`` honest submissions into ``folder``/<student>/exercises/exercises.ipynb: of every ten, six
    complete (the teacher's answers), two with one of the catalogue's wrong answers (in turn), one half done
    and one blank.  The class the benchmark grades, made from the class test's honest kinds."""
    import nbformat

    teacher = nbformat.read(source, as_version=4)
    student = classroom.student_version(teacher)
    answers = {classroom.nbgrader_meta(c)["grade_id"]: "\n".join(l for l in c.source.splitlines()
                                                        if l.strip() not in ("### BEGIN SOLUTION", "### END SOLUTION"))
               for c in teacher.cells if classroom.nbgrader_meta(c).get("solution") and c.cell_type == "code"}
    wrong = [(g, code) for g, cases in catalogue.WRONG.items() for code, _ in cases]
    ids = list(answers)
    for n in range(size):
        kind = n % 10
        mine = dict(answers) if kind < 8 else {g: answers[g] for g in ids[:len(ids) // 2]} if kind == 8 else {}
        if kind in (6, 7):
            g, code = wrong[(n // 10 * 2 + kind - 6) % len(wrong)]
            mine[g] = code
        nb = copy.deepcopy(student)
        for c in nb.cells:
            meta = classroom.nbgrader_meta(c)
            if meta.get("solution"):
                c.source = mine.get(meta["grade_id"], c.source) if c.cell_type == "code" else \
                    ("An answer in my own words." if kind < 9 else c.source)
        path = os.path.join(folder, f"student{n:03d}", "exercises")
        os.makedirs(path, exist_ok=True)
        nbformat.write(nb, os.path.join(path, "exercises.ipynb"))


def benchmark(source, size, jobs, out, progress=print):
    """Grade an ordinary class of ``size`` (ordinary_class) and print the time per submission and where it goes
    (means over the submissions: the sandbox and kernel start, each exercise's cells, the judging).  Returns
    the numbers as a dict."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="maxher-class-") as tmp:
        ordinary_class(source, size, tmp)
        results = grading.grade(tmp, source, out, jobs=jobs, progress=lambda line: None)
    wall = time.perf_counter() - start
    spent = {}
    for r in results.values():
        for k, v in r["seconds"].items():
            spent[k] = spent.get(k, 0.0) + v / len(results)
    report = {"submissions": size, "jobs": jobs, "wall_s": wall, "per_submission_wall_s": wall / size,
              "mean_s_per_submission": spent}
    progress(f"graded an ordinary class of {size} with --jobs {jobs} in {wall:.0f} s: {wall / size:.1f} s a submission "
             f"(the teacher's notebook once, first, included); for 100 at this rate {100 * wall / size / 60:.0f} min")
    progress("where one submission's time goes (mean seconds, each in its own worker): " + ", ".join(
        f"{k} {v:.1f}" for k, v in sorted(spent.items(), key=lambda kv: -kv[1])))
    return report


def main(argv=None):
    p = Parser(prog="course/benchmark.py", description=__doc__.splitlines()[0])
    p.add_argument("--size", type=count_type(1), default=100, help="submissions (default 100)")
    p.add_argument("--jobs", type=count_type(1), default=2, help="submissions graded at once (default 2)")
    p.add_argument("--source", default=classroom.SOURCE, help="the teacher's notebook")
    p.add_argument("--json", help="also write the numbers to this file")
    args = p.parse_args(argv)
    if args.json:
        probe_writable(p, "--json", args.json)  # before the class is graded, not after
    try:
        classroom.read_notebook(args.source)
    except ValueError as err:
        p.error(str(err))
    problem = grading.sandbox_problem()
    if problem:
        p.error(problem)
    with tempfile.TemporaryDirectory(prefix="maxher-graded-") as out:
        report = benchmark(args.source, args.size, args.jobs, out)
    if args.json:
        atomic_write_text(args.json, tooling.json_text(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(tooling.run_command("course/benchmark.py", main))
