"""The front door every study and course command shares with python maxher.py (tooling.front_door, run_command,
and classroom.py's own, which may import only the core): each command is run as a user runs it with a bad flag, an
output it cannot write, a damaged input file, and a Ctrl-C while it works; each ends in one line on stderr, with the
status the README gives, and no traceback.

Run:  python -m pytest -q      (from the repository's top folder, as CI does)
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent.parent  # the repository
UNWRITABLE = "/proc/maxher-nope/out"  # no process can make a folder in /proc, root included
STUDY = ["--seeds", "1", "--episodes", "100000", "--jobs", "1"]  # a study that trains for longer than any test waits

# every command of the studies and the course: (name, argv, the flag that names an output, a damaged input's flags)
COMMANDS = {
    "sweep": (["-m", "studies.sweep", *STUDY, "--tasks", "2D", "--strategies", "future"], "--out", "--from"),
    "ablation": (["-m", "studies.ablation", *STUDY, "--settings", "defaults"], "--out", "--from"),
    "groundtruth": (["-m", "studies.groundtruth", *STUDY, "--tasks", "1D", "--strategies", "future"], "--out",
                    "--from"),
    "maze": (["-m", "studies.maze", *STUDY, "--strategies", "future", "--no-goals"], "--out", "--from"),
    "fetch_push": (["-m", "studies.fetch_push"], "--out", "folder"),
    "benchmark": (["-m", "studies.benchmark"], "--out", "--maze-only"),
    "reference_runs": (["-m", "studies.reference_runs"], "--digests", "--digests"),
    "course benchmark": (["course/benchmark.py", "--size", "2", "--jobs", "1"], "--json", "--source"),
    "release": (["course/classroom.py", "release"], "--out", "--source"),
    "grade": (["course/classroom.py", "grade"], "--out", "--marks-only"),
}


def run(argv):
    return subprocess.run([sys.executable, *argv], cwd=HERE, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MPLBACKEND": "Agg"})


def one_line(proc, status, fragment):
    """The command ended with ``status`` and a single line on stderr holding ``fragment``, no traceback."""
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == status, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], proc.stderr
    return lines[0]


def plain_args(name, tmp_path):
    """What each command needs besides its base: the folders it reads, an output of its own in tmp_path."""
    out = {"fetch_push": [str(tmp_path / "push")], "grade": [str(tmp_path / "class")]}.get(name, [])
    flag = COMMANDS[name][1]
    target = tmp_path / ("digests.json" if flag == "--digests" else "out.json" if flag == "--json" else "out")
    if name == "reference_runs":
        return out + ["--write", flag, str(target)]
    if name in ("groundtruth", "maze"):
        out += ["--figure" + ("s" if name == "maze" else ""), str(tmp_path / "figure")]
    if name == "fetch_push":
        out += ["--figure", str(tmp_path / "figure.png")]
    return out + [flag, str(target)]


@pytest.mark.parametrize("name", COMMANDS)
def test_a_bad_flag_is_one_line_and_status_2(name, tmp_path):
    """Catches argparse's usage block, or a command that takes an unknown flag for something else."""
    argv = COMMANDS[name][0] + plain_args(name, tmp_path) + ["--no-such-flag"]
    one_line(run(argv), 2, "--no-such-flag")


@pytest.mark.parametrize("name", COMMANDS)
def test_an_output_that_cannot_be_written_is_found_before_any_work(name, tmp_path):
    """Catches a traceback from nets.atomic_write after the work (a results file of reference_runs refused after
    40 s of training): each command is given an output in a folder nobody can make, and must say so at once."""
    base, flag, _ = COMMANDS[name]
    argv = base + plain_args(name, tmp_path)
    argv[argv.index(flag) + 1] = UNWRITABLE + (".json" if flag in ("--json", "--digests") else "")
    if name == "fetch_push":  # a readable folder of runs, so that only the output is wrong
        make_fetch_runs(tmp_path / "push")
    if name == "grade":
        (tmp_path / "class" / "student").mkdir(parents=True)
    start = time.monotonic()
    line = one_line(run(argv), 2, UNWRITABLE)
    assert time.monotonic() - start < 120, f"refused only after the work: {line}"  # (the work is minutes)


def damaged(name, tmp_path):
    """The command's argv with one damaged input file, and the fragment its one line must hold."""
    base, _, where = COMMANDS[name]
    argv = base + plain_args(name, tmp_path)
    cut = '{"seeds": 1, "runs": [{"strategy": "fut'  # a file cut short as a killed writer leaves it
    if where == "--from":
        (tmp_path / "saved.json").write_text(cut)
        return argv + ["--from", str(tmp_path / "saved.json")], "saved.json"
    if name == "fetch_push":
        make_fetch_runs(tmp_path / "push")
        (tmp_path / "push" / "plan.json").write_text(cut)
        return argv, "plan.json"
    if name == "benchmark":  # --maze-only keeps the other rows of a saved against.json, here cut short
        (tmp_path / "against.json").write_text(cut)
        argv[argv.index("--out") + 1] = str(tmp_path / "benchmark.json")
        return argv + ["--against", "HEAD", "--maze-only"], "against.json"
    if name == "reference_runs":
        (tmp_path / "digests.json").write_text(cut)
        return [a for a in argv if a != "--write"], "digests.json"
    if name == "grade":  # --marks-only merges the marks into a grades.csv whose header was edited
        out = tmp_path / "out"
        out.mkdir()
        (out / "grades.csv").write_text("student,question,score\nada,q1,1\n")
        return argv + ["--marks-only"], "grades.csv"
    (tmp_path / "teacher.ipynb").write_bytes(b'{"cells": [\xff\xfe')  # the teacher's notebook: cut, not UTF-8
    return argv + ["--source", str(tmp_path / "teacher.ipynb")], "teacher.ipynb"


@pytest.mark.parametrize("name", COMMANDS)
def test_a_damaged_input_file_is_one_line_naming_it(name, tmp_path):
    """Catches KeyError, JSONDecodeError, UnicodeDecodeError and TypeError tracebacks from a saved study, a plan, a
    saved against.json, the saved digests, an edited grades.csv and a teacher's notebook cut short."""
    argv, fragment = damaged(name, tmp_path)
    one_line(run(argv), 2, fragment)


def cpu_seconds(pid):
    """CPU time a process and its children (a pool's workers) have used (user + system), from /proc."""
    try:
        own = sum(map(int, Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[11:13]))
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:  # it has ended meanwhile
        return 0.0
    return own / os.sysconf("SC_CLK_TCK") + sum(cpu_seconds(int(child)) for child in children)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the command's CPU time in /proc")
@pytest.mark.parametrize("cpu", [0.3, 1.5])
@pytest.mark.parametrize("name", COMMANDS)
def test_ctrl_c_is_one_line_and_128_plus_the_signal(name, cpu, tmp_path):
    """Catches a KeyboardInterrupt traceback, a stop dropped (the command running to its end), or a stop reported
    twice: Ctrl-C (SIGINT to the process group, as a terminal sends it) once the command has used ``cpu`` seconds
    of CPU: 0.3 s, while its imports run; 1.5 s, its imports behind it and its work begun (a fast command is stopped
    wherever it is then: the rule is the same)."""
    argv = COMMANDS[name][0] + plain_args(name, tmp_path)
    if name == "fetch_push":
        make_fetch_runs(tmp_path / "push")
    if name == "grade":
        make_class(tmp_path / "class")
    proc = subprocess.Popen([sys.executable, *argv], cwd=HERE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, env={**os.environ, "MPLBACKEND": "Agg"})
    try:
        while proc.poll() is None and cpu_seconds(proc.pid) < cpu:
            time.sleep(0.02)
        finished = proc.poll() is not None
        if not finished:
            os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    if finished and name in ("fetch_push", "release"):  # done within that CPU time: nothing was left to stop
        assert proc.returncode == 0, err
        return
    assert not finished, f"{name} ended before it was stopped: {err}"
    one_line(subprocess.CompletedProcess(argv, proc.returncode, out, err), 128 + signal.SIGINT, "stopped by SIGINT")


def make_fetch_runs(folder):
    """A run folder of python maxher.py --env FetchPush-v4 (its numbers those of a short 1D run)."""
    import dataclasses

    import maxher
    from tooling.config import RunConfig
    from tooling.runs import save_run

    cfg = RunConfig(env="FetchPush-v4", strategy="future", seed=4001, episodes=3)
    hist = maxher.train(maxher.Config(dim=1, strategy="future", episodes=3, seed=1))
    hist["config"] = dataclasses.asdict(cfg.resolved())
    save_run(hist, folder / "future" / "seed4001")
    (folder / "plan.json").write_text(json.dumps({"env": "FetchPush-v4", "configs": [dataclasses.asdict(cfg)]}))


def make_class(folder):
    """A class of two students, each handing in the teacher's notebook's student version."""
    sys.path.insert(0, str(HERE / "course"))
    try:
        import classroom
    finally:
        sys.path.remove(str(HERE / "course"))
    import nbformat

    nb = classroom.student_version(nbformat.read(classroom.SOURCE, as_version=4))
    for student in ("ada", "bob"):
        (folder / student).mkdir(parents=True)
        nbformat.write(nb, str(folder / student / "exercises.ipynb"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the command's CPU time in /proc")
@pytest.mark.parametrize("where", ["repository", "six files"])
def test_a_flood_of_ctrl_c_during_a_sweep_ends_in_its_one_line(where, tmp_path):
    """Catches "Exception ignored in: <module 'threading'> ... KeyboardInterrupt" after the stop line, and a command
    killed by a later SIGINT while the interpreter exits (status -2, CPython having put the default handlers back):
    SIGINT to the process group every 10 ms for 2 s, from the moment a --jobs 2 sweep has used 1.5 s of CPU."""
    folder = HERE
    if where == "six files":
        folder = tmp_path / "six"
        folder.mkdir()
        for name in ("maxher.py", "nets.py", "envs.py"):
            (folder / name).write_bytes((HERE / name).read_bytes())
    proc = subprocess.Popen([sys.executable, "maxher.py", "--dim", "1", "--strategy", "future", "--seeds", "4",
                             "--jobs", "2", "--episodes", "3000", "--out", str(tmp_path / "runs")], cwd=folder,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "MPLBACKEND": "Agg"})
    try:
        while proc.poll() is None and cpu_seconds(proc.pid) < 1.5:
            time.sleep(0.02)
        end = time.monotonic() + 2
        while proc.poll() is None and time.monotonic() < end:
            os.killpg(proc.pid, signal.SIGINT)
            time.sleep(0.01)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + signal.SIGINT, (proc.returncode, err[-2000:])
    assert "Traceback" not in err and "Exception ignored" not in err, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("maxher.py: stopped by SIGINT"), err[-2000:]
