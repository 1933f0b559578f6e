"""Tests of the repository as a whole: its layout (the six design files at the top, standing alone), the
direction of its imports, CI, the READMEs and the numbers they and the notebook quote.

Run:  python -m pytest -q      (from the repository's top folder, as CI does)
      MAXHER_SIX_FILES_IN_FULL=1 python -m pytest -q tooling/test_repository.py -k six_files   (its full form)
"""

import ast
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import maxher
from maxher import Agent
from test_maxher import printed
from tooling import runs
from tooling import config
from tooling.config import RunConfig as Config

HERE = Path(__file__).resolve().parent.parent
SIX = ("README.md", "maxher.py", "nets.py", "envs.py", "experiments.ipynb", "test_maxher.py")
CORE = ("envs", "nets", "maxher")
ABOVE = ("tooling", "studies", "course")


def is_entry_block(node):
    """Whether ``node`` is a module's ``if __name__ == "__main__":`` block."""
    test = node.test if isinstance(node, ast.If) else None
    return (isinstance(test, ast.Compare) and isinstance(test.left, ast.Name) and test.left.id == "__name__"
            and len(test.comparators) == 1 and isinstance(test.comparators[0], ast.Constant)
            and test.comparators[0].value == "__main__")


def imports_of(path):
    """(module, line, where) for every import statement of a Python file, at any depth; ``where`` is "entry" inside
    the module's own ``if __name__ == "__main__":`` block, "function" inside a function, else "module"."""
    tree = ast.parse(path.read_text())
    found = []

    def visit(node, where):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                inner = "function"
            elif node is tree and is_entry_block(child):
                inner = "entry"
            else:
                inner = where
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, where) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0:
                found.append((child.module, child.lineno, where))
            visit(child, inner)
    visit(tree, "module")
    return found


def test_the_core_is_a_leaf_and_imports_run_one_way():
    """Catches the core importing the support code, the studies or the course (at module level or inside a
    function), the support code importing the studies or the course, and any circle among them."""
    allowed_core = set(sys.stdlib_module_names) | {"numpy", "matplotlib", *CORE}
    for name in CORE:
        for module, line, where in imports_of(HERE / f"{name}.py"):
            top = module.split(".")[0]
            if name == "maxher" and module == "tooling" and where == "entry":
                continue  # the one exception: python maxher.py hands the command line to tooling.cli where it is
            assert top in allowed_core, f"{name}.py:{line} imports {module}"
    order = {"envs": 0, "nets": 0, "maxher": 1, "tooling": 2, "studies": 3, "course": 3}
    graph = {}
    for path in [*(HERE / "tooling").glob("*.py"), *(HERE / f"{n}.py" for n in CORE)]:
        if path.name.startswith("test_"):
            continue
        me = path.stem if path.parent == HERE else f"tooling.{path.stem}"
        for module, line, _ in imports_of(path):
            top = module.split(".")[0]
            if top in ABOVE[1:]:
                pytest.fail(f"{path.relative_to(HERE)}:{line} imports {module}: the support code builds on the core only")
            if top in order and (path.parent == HERE or top == "tooling"):
                graph.setdefault(me, set()).add(module if top == "tooling" and module != "tooling" else top)
    for me, targets in graph.items():  # every edge points down or sideways within the support code
        for target in targets:
            if me in CORE and target.startswith("tooling"):
                assert me == "maxher", f"{me} imports {target}"
    seen, stack = set(), []

    def walk(node):  # a circle among the modules (the entry point's hand-over excepted)
        if node in stack:
            pytest.fail(f"an import circle: {' -> '.join(stack[stack.index(node):] + [node])}")
        if node in seen:
            return
        stack.append(node)
        for target in graph.get(node, ()):
            if not (node == "maxher" and target.startswith("tooling")):
                walk(target)
        stack.pop()
        seen.add(node)
    for node in list(graph):
        walk(node)


def test_core_tests_import_only_the_core():
    """Catches test_maxher.py importing the support code, the studies or the course."""
    for module, line, _ in imports_of(HERE / "test_maxher.py"):
        assert module.split(".")[0] not in ABOVE, f"test_maxher.py:{line} imports {module}"


def six_files_folder(tmp_path):
    """An empty folder holding only the six design files, as a new user would copy them."""
    folder = tmp_path / "six"
    folder.mkdir()
    for name in SIX:
        shutil.copy(HERE / name, folder / name)
    return folder


def run_in(folder, *argv, timeout=1800):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, *argv], cwd=folder, capture_output=True, text=True, timeout=timeout,
                          env=env)


def test_the_six_files_alone_import_train_and_run_their_command(tmp_path):
    """Catches the six files depending on the rest of the repository: in a folder holding only them, the import
    and train() work, the mission's command trains and writes its CSV and PNG, and a bad flag is one line and 2."""
    folder = six_files_folder(tmp_path)
    done = run_in(folder, "-c", "import maxher; h = maxher.train(maxher.Config(dim=1, strategy='max', seed=3, "
                  "episodes=5)); print(len(h['episode']))")
    assert done.returncode == 0 and done.stdout.strip() == "5", done.stderr
    done = run_in(folder, "maxher.py", "--dim", "1", "--strategy", "max", "--episodes", "8", "--seeds", "2")
    assert done.returncode == 0, done.stderr
    (run,) = (folder / "runs").iterdir()
    assert re.fullmatch(r"\d{8}-\d{6}_1d_max_seed0x2", run.name), run.name  # named as the repository names it
    assert {p.name for p in run.iterdir()} == {"max_seed0.csv", "max_seed1.csv", "summary.txt", "curves.png"}
    assert "first 90% (eval)" in done.stdout
    bad = run_in(folder, "maxher.py", "--resume", "runs")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    helped = run_in(folder, "maxher.py", "--help")
    assert "need the repository's tooling/" in " ".join(helped.stdout.split())


def test_the_six_files_alone_pass_their_tests_and_run_their_notebook(tmp_path):
    """Catches test_maxher.py or experiments.ipynb needing anything beyond the six files.  The short form (CI)
    runs a smoke set of the core's tests there (the gradients, relabelling, Max HER, Algorithm 1, the command
    line); MAXHER_SIX_FILES_IN_FULL=1 runs the whole file, the notebook too."""
    folder = six_files_folder(tmp_path)
    full = os.environ.get("MAXHER_SIX_FILES_IN_FULL") == "1"
    done = run_in(folder, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_maxher.py",  # short: a smoke test
                  *([] if full else ["-x", "-k", "finite_differences or relabel or batched or reproducible or "
                                     "algorithm or standalone or atomic"]))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]


def test_maze_defaults_are_documented_and_used():
    """Catches the maze defaults drifting from the README's table, or leaking into the paper's tasks."""
    maze = Config(env="PointMaze_UMaze-v3").resolved()
    readme = (HERE / "studies" / "README.md").read_text()
    for name, value in config.TASK_DEFAULTS["gym"].items():
        assert getattr(maze, name) == value
        if value is not None and name not in {**config.RECIPE_OFF, "eps_start": 1.0}:  # as for the paper's tasks
            assert f"| `--{name.replace('_', '-')}` | {value:g} |" in readme, name
    assert Config(dim=2).resolved().hidden == 20 and Config(dim=2).resolved().depth == 1
    assert Agent(4, 2, 2, maze, np.random.default_rng(0)).actor.sizes == [6, 64, 64, 2]


def test_ci_runs_the_readme_test_command():
    """Catches CI running a different test command from the README's."""
    readme = (HERE / "README.md").read_text()
    ci = (HERE / ".ci" / "run").read_text()
    command = "python -m pytest -q"
    assert f"pip install -r requirements.txt && {command}" in readme.split("## The paper in the code")[0]  # first
    assert ci.strip().splitlines()[-1] == command
    assert "pip install" in ci and "-r requirements.txt" in ci and "-r requirements-test.txt" in ci  # nothing skipped
    assert re.search(r"^python -m venv ", ci, re.M) and re.search(r"^source .*/bin/activate", ci, re.M)  # a fresh venv
    ignored = subprocess.run(["git", "check-ignore", "-q", ".venv/x"], cwd=HERE)  # the README's set-up leaves no ??
    assert ignored.returncode == 0 or not (HERE / ".git").exists(), ".gitignore does not list .venv/"


def test_readme_points_at_the_lines_that_implement_the_paper():
    """Catches the README's map from Algorithm 1 and Eq. (1)-(10) to the code going stale: every row names the
    text that must stand at its file:line, and every line of Algorithm 1's box and every equation has a row."""
    readme = (HERE / "README.md").read_text()
    section = readme.split("## The paper in the code")[1].split("\n## ")[0]
    rows = re.findall(r"^\| (.+?) \| `(.+?)` \| \[([\w/.]+):(\d+)\]\(([\w/.]+)#L(\d+)\) \|$", section, re.M)
    assert len(rows) >= 30, "the table lost its rows, or their form"
    for label, anchor, path, line, link, link_line in rows:
        assert (path, line) == (link, link_line), f"{label}: the text says {path}:{line}, the link {link}#L{link_line}"
        lines = (HERE / path).read_text().splitlines()
        now = [i + 1 for i, text in enumerate(lines) if anchor in text]
        assert anchor in lines[int(line) - 1], f"{label}: `{anchor}` is no longer at {path}:{line} (now at {now})"
    labels = " ".join(r[0] for r in rows)
    for eq in ["(1)", "(2)", "(3)", "(4)", "(5)", "(6)", "(7)", "(8)", "(9)–(10)"]:
        assert f"Eq. {eq}:" in labels, f"no row for Eq. {eq}"
    for step in ("initialise replay buffer R", "for episode = 1, M", "for t = 1, T", "sample a random minibatch",
                 "set y_t", "update the critic", "gradient ascent", "update the target networks", "for ĝ ∈ E",
                 "δ_E", "g_new ← ĝ", "compute r̂_t", "store the new transitions", "decay exploration factor"):
        assert step in labels, f"no row for Algorithm 1's {step!r}"


def test_readme_fits_three_readers_and_links_the_rest():
    """Catches the README growing back into the manual: 250 lines at most, and a link to each folder's README."""
    readme = (HERE / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    for target in ("studies/README.md", "course/README.md", "docs/reference.md"):
        assert f"]({target})" in readme and (HERE / target).is_file(), target
    assert readme.index("## Start here") < readme.index("## The paper in the code") < readme.index("## Results") \
        < readme.index("## Errata") < readme.index("## Choices the paper leaves open")


def test_the_top_level_holds_the_six_files_of_the_design():
    """Catches a module or script added at the top level instead of in the folder that says what it is."""
    files = {p.name for p in HERE.iterdir() if p.is_file() and not p.name.startswith(".")}
    tracked = set(subprocess.run(["git", "ls-files"], cwd=HERE, capture_output=True, text=True).stdout.split())
    files &= tracked or files  # what the repository holds (not a stray file of a local run)
    design = {"README.md", "maxher.py", "nets.py", "envs.py", "experiments.ipynb", "test_maxher.py"}
    assert files == design | {"requirements.txt", "requirements-extra.txt", "requirements-test.txt", "pytest.ini"}, files


def test_default_runs_are_bit_for_bit_the_saved_ones():
    """Catches a change that moves the numbers of a default run, by one bit anywhere: four default runs (1D and 2D,
    max and future) against the digests saved before the layout redesign (python -m studies.reference_runs), on
    each platform that has an entry (an Intel Xeon's and an AMD EPYC's, from the same commit)."""
    from studies import reference_runs

    here, entries = reference_runs.saved_here()
    if here is None:
        pytest.skip(f"no digests were made with this NumPy, BLAS and processor ({reference_runs.platform_id()}); "
                    f"saved: {[e['platform'] for e in entries]}; python -m studies.reference_runs --write adds this one")
    assert reference_runs.differences(here["runs"], reference_runs.current()) == []


NUMBER = re.compile(r"(?<![\w.^,])[−-]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?(?:e[−-]?\d+)?%?(?![\w,]\d)")


def quoted_numbers(text, integers=False):
    """The numbers a text quotes, as (value, decimals, percent): decimals (0.85, −0.036), percentages (72%),
    thousands (16,384; 1,446), scientific (1.9e-06), and with ``integers`` plain integers too (35).  Without it,
    a plain integer is left out (section, equation and figure numbers, counts of seeds)."""
    found = []
    for m in NUMBER.finditer(text):
        s = m.group(0).replace("−", "-")
        pct = s.endswith("%")
        s = s.rstrip("%")
        plain = re.fullmatch(r"-?\d+", s) is not None
        if plain and not (integers or pct):
            continue
        mantissa = s.split("e")[0]
        found.append((float(s.replace(",", "")), len(mantissa.split(".")[1]) if "." in mantissa else 0, pct))
    return found


def test_quoted_numbers_reads_every_format_the_text_uses():
    """Catches a reader of quoted numbers that misses a format, as "16,000" once escaped it."""
    text = "about 16,000 pairs, 0.85 and −0.036, 72% of 1.9e-06, in §3 with 5 seeds; Eq. (8), 1,446 s"
    assert quoted_numbers(text) == [(16000.0, 0, False), (0.85, 2, False), (-0.036, 3, False), (72.0, 0, True),
                                    (1.9e-06, 1, False), (1446.0, 0, False)]
    assert (5.0, 0, False) in quoted_numbers(text, integers=True) and (3.0, 0, False) not in quoted_numbers(text)


def core_constants():
    """The numbers of the core a section may quote without printing them: every Config default, the two tasks'
    geometry and Max HER's batch sizes."""
    from envs import PointGoalEnv

    envs = [PointGoalEnv(dim=d) for d in (1, 2)]
    geometry = " ".join(f"{e.observation_space['observation']} {e.action_space} {e.reward_range}" for e in envs)
    return (repr(Config()) + " " + " ".join(repr(Config(dim=d).resolved()) for d in (1, 2)) + " " + geometry
            + f" {maxher.MAX_HER_WHOLE:,} {maxher.MAX_HER_ROWS:,}")


def test_numbers_quoted_in_the_notebook_are_printed_by_it_or_in_the_results_it_cites():
    """Catches a sentence of the notebooks quoting a number (decimal, percentage, with thousands separators or in
    scientific notation) that neither the outputs of its own section nor the sections, READMEs or saved results
    it cites hold: a number left behind when the runs moved, or one typed in.  Every numbered section is read
    (the appendix checks equations, not results); the constants of the core count as printed."""
    import nbformat

    sections = {}
    for path in (HERE / "experiments.ipynb", HERE / "studies" / "beyond_the_paper.ipynb"):  # its sections 8 and 9
        current = None
        for c in nbformat.read(path, as_version=4).cells:
            if c.cell_type == "markdown" and c.source.startswith("## "):
                current = c.source.split("\n")[0]
            sections.setdefault(current, []).append(c)
    def outputs_of(cells):
        return " ".join(printed(c) + "".join(o.get("data", {}).get("text/markdown", "") for o in c.get("outputs", []))
                        for c in cells if c.cell_type == "code")

    by_number = {title.split(".")[0][3:]: cells for title, cells in sections.items() if title}
    readmes = (HERE / "README.md").read_text() + (HERE / "studies" / "README.md").read_text()
    constants = core_constants() + f" {json.loads((HERE / 'studies' / 'results' / 'sweep.json').read_text())['hard_tolerance']}"
    results = {p.stem: p.read_text() for p in (HERE / "studies" / "results").glob("*.md")}
    checked, missing = set(), []
    for title, cells in sections.items():
        if not title or not re.match(r"## \d+", title):
            continue
        outputs = outputs_of(cells) + " ".join(c.source for c in cells if c.cell_type == "code")  # and the code shown
        for c in cells:
            if c.cell_type != "markdown":
                continue
            cited = " ".join(outputs_of(by_number.get(n, [])) for n in re.findall(r"§(\d+)", c.source))
            named = " ".join(text for stem, text in results.items() if f"results/{stem}." in c.source)
            evidence = outputs + cited + named + constants + (readmes if "README" in c.source else "")
            values = quoted_numbers(evidence, integers=True)
            for value, decimals, pct in quoted_numbers(c.source):
                checked.add(title)
                if not any(round(v * (100 if p < pct else 1), decimals) == round(value, decimals) for v, d, p in values):
                    missing.append(f"{value:g}{'%' if pct else ''} in {title!r} ('{c.source[:40]}...')")
    assert not missing, "printed nowhere they cite: " + "; ".join(missing)
    assert len(checked) >= 8  # the sections still quote their numbers


def test_the_code_digest_ignores_prose_and_sees_every_change_of_code(tmp_path):
    """Catches a digest of the files' bytes (a docstring edit would retrain every kept run) and a digest that misses a
    change of code (a kept run of other code would be reused): maxher.py edited three ways in a copy, and the
    recipe, part of what trains a run though it lives in tooling/, as are the config's defaults, the variants, the
    recorder and the Gymnasium adapter."""
    assert runs.CODE == ("maxher.py", "nets.py", "envs.py", *(os.path.join("tooling", name) for name in
                                                             ("config.py", "variants.py", "recipe.py", "record.py",
                                                              "gymgoal.py")))
    for name in runs.CODE:
        os.makedirs(os.path.dirname(tmp_path / name), exist_ok=True)
        shutil.copy(HERE / name, tmp_path / name)
    before = runs.code_digest(str(tmp_path))
    assert before == runs.code_digest()
    source = (tmp_path / "maxher.py").read_text()
    edits = {"a docstring and a comment": source.replace('"""Every hyperparameter of a run.', '"""Each hyperparameter.')
             .replace("# line 3: initialise replay buffer R", "# line 3: R, empty"),
             "a layout": source.replace("DIVERGED_SPAN, DIVERGED_EPISODES, COLLAPSED_BELOW = 100.0, 5, 0.6",
                                        "DIVERGED_SPAN, DIVERGED_EPISODES, COLLAPSED_BELOW = (100.0, 5, 0.6)"),
             "a constant": source.replace("COLLAPSED_BELOW = 100.0, 5, 0.6", "COLLAPSED_BELOW = 100.0, 5, 0.61")}
    for what, text in edits.items():
        assert text != source, what
        (tmp_path / "maxher.py").write_text(text)
        assert (runs.code_digest(str(tmp_path)) == before) == (what != "a constant"), what
    (tmp_path / "maxher.py").write_text(source)
    recipe = (tmp_path / "tooling" / "recipe.py").read_text()
    assert recipe.count("1 - 1 / (1 + cfg.replay_k)") == 1
    (tmp_path / "tooling" / "recipe.py").write_text(recipe.replace("1 - 1 / (1 + cfg.replay_k)",
                                                                   "1 - 1 / (2 + cfg.replay_k)"))
    assert runs.code_digest(str(tmp_path)) != before  # the recipe's numbers changed: its kept runs are trained again
    (tmp_path / "tooling" / "recipe.py").write_text(recipe)
    config = (tmp_path / "tooling" / "config.py").read_text()
    assert config.count("episodes=200,") == 1  # Fetch's default length
    (tmp_path / "tooling" / "config.py").write_text(config.replace("episodes=200,", "episodes=201,"))
    assert runs.code_digest(str(tmp_path)) != before  # a default of RunConfig's: its kept runs are trained again


def test_the_suite_runs_on_a_worker_per_usable_cpu_only_where_xdist_is_installed(monkeypatch):
    """Catches a pytest.ini that needs pytest-xdist (the README's `pip install -r requirements.txt && python -m pytest
    -q` would stop at its options), or a plugin that overrides the user's -n or starts workers on one CPU."""
    from tooling import parallel

    class Early:  # what pytest hands the hook: a config whose plugin manager knows whether xdist is loaded
        def __init__(self, xdist):
            self.pluginmanager = type("PM", (), {"hasplugin": lambda _, name: xdist and name == "xdist"})()

    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    monkeypatch.setattr(parallel, "workers", lambda: 2)
    for xdist, given, expected in ((True, ["-q"], ["-n", "2", "--dist", "loadgroup", "-q"]), (False, ["-q"], ["-q"]),
                                   (True, ["-n", "0", "-q"], ["-n", "0", "-q"]), (True, ["-n3"], ["-n3"])):
        args = list(given)
        parallel.pytest_load_initial_conftests(Early(xdist), None, args)
        assert args == expected, (xdist, given)
    monkeypatch.setattr(parallel, "workers", lambda: 1)
    args = ["-q"]
    parallel.pytest_load_initial_conftests(Early(True), None, args)
    assert args == ["-q"]
    monkeypatch.undo()
    assert 1 <= parallel.workers() <= parallel.MAX_WORKERS
    item = lambda nodeid, fixtures=(): type("Item", (), {"nodeid": nodeid, "fixturenames": fixtures})()  # noqa: E731
    items = [item("a.py::test_quick"), item("b.py::test_the_nbgrader_route_x"), item("c.py::test_x", ("graded_class",)),
             item("t.py::test_notebook_executes_cleanly_y"), item("d.py::test_other")]
    order = sorted(items, key=parallel.rank)
    assert [i.nodeid for i in order] == ["c.py::test_x", "t.py::test_notebook_executes_cleanly_y",
                                         "b.py::test_the_nbgrader_route_x", "a.py::test_quick", "d.py::test_other"]
    for worker, expected in ((None, items), ("gw0", order)):  # one process (-n 0) keeps the collection order
        if worker:
            monkeypatch.setenv("PYTEST_XDIST_WORKER", worker)
        else:
            monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
        got = list(items)
        parallel.pytest_collection_modifyitems(None, None, got)
        assert got == expected, worker
    monkeypatch.undo()
