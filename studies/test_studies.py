"""Tests for the studies (studies/): Q* two independent ways, the statistics against values worked
out by hand, and the study commands against their own saved numbers.

Run:  python -m pytest -q      (from the repository's top folder, as CI does)
"""

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import maxher
from envs import PointGoalEnv
from maxher import train
from studies import probe, sweep
from tooling import optimal
from tooling.checks import checked_train
from test_maxher import TINY, TinyGoalEnv
from tooling.test_checks import adapted_stand_in
from tooling.config import RunConfig as Config

HERE = Path(__file__).resolve().parent.parent  # the repository


# ----------------------------------------------------------------------------
# optimal.py: Q* two independent ways
# ----------------------------------------------------------------------------
def test_q_star_by_hand_in_1d():
    """Catches a closed form that miscounts the steps to the goal or mis-discounts the return."""
    env, gamma = PointGoalEnv(dim=1), 0.98
    # from s = 0 with g = 1: a = +1 moves to 0.1, then |0.1 - 1| - 0.05 = 0.85 needs 9 more steps of 0.1
    m = 9
    expected = -1 + gamma * (100 * gamma ** (m - 1) - (1 - gamma ** (m - 1)) / (1 - gamma))
    got = optimal.q_star(env, np.array([[0.0]]), np.array([[1.0]]), np.array([[1.0]]), gamma)
    assert got[0] == pytest.approx(expected, rel=1e-12)
    assert optimal.q_star(env, np.array([[0.96]]), np.array([[0.5]]), np.array([[1.0]]), gamma)[0] == 100.0
    assert optimal.min_steps(env, np.array([[0.0], [0.05], [5.0]]), np.array([[1.0], [0.0], [-5.0]])).tolist() == \
        [10, 1, 100]  # 0.95 / 0.1 -> 10; already within: still one step; across the line: 9.95 / 0.1 -> 100


@pytest.mark.parametrize("dim, n", [(1, 10), (2, 5)])
def test_q_star_closed_form_equals_value_iteration(dim, n):
    """Catches a closed form that disagrees with dynamic programming on the task's own dynamics."""
    env, gamma = PointGoalEnv(dim=dim), 0.98
    axis, V, steps, goal = optimal.value_iteration(env, n, gamma)
    mesh = np.stack(np.meshgrid(*[axis] * dim, indexing="ij"), axis=-1).reshape(-1, dim)
    goals = np.broadcast_to(goal, mesh.shape)
    assert np.array_equal(steps.reshape(-1), optimal.min_steps(env, mesh, goals, floats=False))  # real numbers
    assert np.allclose(V.reshape(-1), optimal.value_of_steps(steps.reshape(-1), gamma), rtol=1e-12)
    rng = np.random.default_rng(dim)
    pick = rng.choice(len(mesh), 300)
    a = rng.integers(-n, n + 1, size=(300, dim)) / n  # grid actions: s' is a grid point
    s2 = optimal.next_state(env, mesh[pick], a)
    k = np.rint((s2 - axis[0]) / (axis[1] - axis[0])).astype(int)
    by_vi = np.where(env.compute_terminated(s2, goals[pick], {}), 100.0, -1 + gamma * V[tuple(k.T)])
    assert np.allclose(optimal.q_star(env, mesh[pick], a, goals[pick], gamma, floats=False), by_vi, rtol=1e-12)
    floats = optimal.min_steps(env, mesh, goals)  # the env's float arithmetic: one more step at some ties, never fewer
    assert np.all((floats == steps.reshape(-1)) | (floats == steps.reshape(-1) + 1))


def env_steps_to_goal(start, goal, dt=0.1, tolerance=0.05):
    """Steps the real 1D env takes from ``start`` until it reports the goal reached, moving at full speed
    (a = +-1) while the goal is a step or more away and then straight onto it."""
    env = PointGoalEnv(dim=1, dt=dt, tolerance=tolerance, max_steps=10_000)
    env.reset(seed=0)
    env._pos, env._goal = np.array([start]), np.array([goal])  # the env's own state, set by hand
    for k in range(1, 10_000):
        _, _, terminated, _, _ = env.step(np.clip((env._goal - env._pos) / dt, -1.0, 1.0))
        if terminated:
            return k
    raise AssertionError("never reached")


@pytest.mark.parametrize("goal", [0.0, 0.3, -1.7, 2.0])
def test_min_steps_matches_the_env_at_exact_step_boundaries(goal):
    """Catches a tie rule with slack (ceil(d/dt - 1e-9) counted 3.0000000001 as 3 steps) or none: at starts whose
    distance to the disc is a whole number of steps, give or take a few ulps, the count must be the env's own."""
    env = PointGoalEnv(dim=1)
    starts = []
    for n in (1, 2, 3, 7, 10, 49):
        rim = goal - env.tolerance - n * env.dt  # exactly n steps in real numbers
        starts += [np.nextafter(rim, -np.inf), rim, np.nextafter(rim, np.inf), rim + 1e-12, rim - 1e-12]
        rim = goal + env.tolerance + n * env.dt  # from the other side
        starts += [np.nextafter(rim, -np.inf), rim, np.nextafter(rim, np.inf)]
    starts = np.clip(starts, -5.0, 5.0)
    got = optimal.min_steps(env, starts[:, None], np.full((len(starts), 1), goal))
    assert got.tolist() == [env_steps_to_goal(s, goal) for s in starts]


def test_training_records_the_critic_against_q_star_and_the_optimality_gap():
    """Catches ground-truth measures that are missing, constant, or computed on the wrong episodes."""
    hist = checked_train(Config(dim=1, strategy="max", episodes=21, snapshot_every=10, seed=3, ground_truth=True))
    snaps = hist["q_snapshots"]
    plain = train(Config(dim=1, strategy="max", episodes=21, snapshot_every=10, seed=3))  # opt-in: off by default
    assert np.all(np.isnan(plain["q_snapshots"]["critic_rms_grid"])) and len(plain["q_snapshots"]["critic_rms_grid"]) == 4
    for key in ("eval_success", "critic_loss", "train_return", "relabel_time"):  # measuring changes nothing else
        assert np.array_equal(plain[key], hist[key], equal_nan=True), key
    assert snaps["episode"].tolist() == [1, 10, 20, 21]
    assert np.all(np.isfinite(snaps["critic_rms_grid"])) and np.all(np.isfinite(snaps["critic_rms_visited"]))
    assert snaps["critic_rms_grid"][-1] < snaps["critic_rms_grid"][0]  # the critic learns towards Q*
    gap = snaps["optimality_gap"][np.isfinite(snaps["optimality_gap"])]
    assert len(gap) and np.all(gap >= 0)  # never fewer steps than the minimum
    direct = train(Config(dim=1, strategy="max", episodes=21, snapshot_every=10, seed=3, ground_truth=True))
    assert np.array_equal(direct["q_snapshots"]["critic_rms_grid"], snaps["critic_rms_grid"])  # RunConfig's recorder
    core = train(maxher.Config(dim=1, strategy="max", episodes=21, snapshot_every=10, seed=3))  # the paper's alone
    assert "critic_rms_grid" not in core["q_snapshots"] and np.array_equal(core["eval_success"], hist["eval_success"])
    tiny = checked_train(Config(strategy="max", ground_truth=True, **TINY), env_factory=TinyGoalEnv)  # no Q* there
    assert np.all(np.isnan(tiny["q_snapshots"]["critic_rms_grid"]))


def test_maze_goal_recorder_only_reads_and_the_study_tables_recompute(tmp_path):
    """Catches the goal figure's recorder changing the run it records (it must be the study's own run of that
    seed, bit for bit), recording the wrong goal, or maze.py --from failing on its own saved numbers."""
    from studies import maze

    make = adapted_stand_in
    cfg = Config(strategy="max", hidden=8, episodes=5, batch_size=8, n_eval=1, eval_every=2)
    records, recorded = maze.record_max_her_goals(cfg, env_factory=make)
    plain = train(cfg, env_factory=make)
    assert np.array_equal(recorded["critic_loss"], plain["critic_loss"], equal_nan=True)
    assert len(records) == 5 and all(np.any(np.all(r["ag"][1:] == r["chosen"], axis=1)) for r in records)
    assert all(np.array_equal(r["chosen"], r["ag"][1 + np.argmax(r["delta"])]) for r in records)
    records[1] = {k: (v[:-3] if k in ("ag", "delta") else v) for k, v in records[1].items()}  # a shorter episode
    maze.save_goals(records, tmp_path / "goals.npz")
    back = maze.load_goals(tmp_path / "goals.npz")
    assert all(np.array_equal(a[k], b[k]) for a, b in zip(records, back) for k in ("ag", "delta", "goal", "chosen"))
    runs = [dict(maze.numbers(train(dataclasses.replace(cfg, strategy=s, seed=k), env_factory=make)))
            for s in ("future", "max") for k in range(2)]
    saved = tmp_path / "m.json"
    saved.write_text(json.dumps({"env": "stand-in", "seeds": 2, "runs": runs, "table": {}}))
    maze.main(["--from", str(saved), "--figures", str(tmp_path / "fig")])
    text = (tmp_path / "m.md").read_text()
    assert "| max |" in text and "wall time per run" in text and (tmp_path / "fig_curves.png").exists()



def test_against_compares_any_step_auc_paired_by_seed_and_keeps_the_comparison(tmp_path, capsys):
    """Catches a precision comparison that reads the last-step measure of one study and the any-step one of the
    other, pairs runs of different seeds, or is lost when the tables are rebuilt with --from."""
    from studies import maze

    def run(strategy, seed, any_step, last=None):
        r = {"strategy": strategy, "seed": seed, "episodes": 4, "episodes_to_90": 5, "reached_90": False,
             "final_success": 0.0, "auc": 0.0, "diverged": None, "wall_time": 1.0, "eval_success": [any_step] * 4}
        if last is not None:  # a run that recorded both: eval_success is the last step's, the any-step one beside it
            r.update(eval_success=[last] * 4, eval_success_any=[any_step] * 4)
        return r

    old = [run(s, 3000 + k, 0.5 + 0.1 * k) for s in ("future", "max") for k in range(3)]
    new = [run(s, 3000 + k, 0.5 + 0.1 * k + (0.05 if s == "max" else 0.0), last=0.0) for s in ("future", "max")
           for k in (2, 1, 0)]  # other order, same seeds
    (tmp_path / "old.json").write_text(json.dumps({"env": "stand-in", "seeds": 3, "runs": old, "table": {}}))
    (tmp_path / "new.json").write_text(json.dumps({"env": "stand-in", "seeds": 3, "runs": new, "table": {}}))
    maze.main(["--from", str(tmp_path / "new.json"), "--against", str(tmp_path / "old.json"), "--no-goals",
               "--figures", str(tmp_path / "fig")])
    text = (tmp_path / "new.md").read_text()
    assert "| future | 3 | 0.600 | 0.600 | +0.000 [+0.000, +0.000] |" in text, text
    assert "| max | 3 | 0.650 | 0.600 | +0.050 [+0.050, +0.050] |" in text, text
    maze.main(["--from", str(tmp_path / "new.json"), "--no-goals", "--figures", str(tmp_path / "fig")])
    assert (tmp_path / "new.md").read_text() == text  # kept in new.json: the rebuild repeats it
    (tmp_path / "other.json").write_text(json.dumps({"env": "elsewhere", "seeds": 3, "runs": old, "table": {}}))
    with pytest.raises(SystemExit) as info:
        maze.main(["--from", str(tmp_path / "new.json"), "--against", str(tmp_path / "other.json"), "--no-goals"])
    assert info.value.code == 2 and "its env is elsewhere" in capsys.readouterr().err


def test_maze_add_trains_only_the_missing_strategy_on_the_saved_seeds_and_merges_it(tmp_path, monkeypatch):
    """Catches --add retraining what is saved, using other seeds or episodes, or leaving max-soft's control
    comparison out of the merged table."""
    from studies import maze

    def fake_run(strategy, seed, auc):
        curve = [auc] * 5
        return {"strategy": strategy, "seed": seed, "episodes": 5, "episodes_to_90": 6, "reached_90": False,
                "final_success": auc, "auc": auc, "diverged": None, "wall_time": 1.0, "eval_success": curve}

    asked = []

    def fake_train_groups(groups, jobs, numbers, progress=None):
        (configs,) = groups.values()
        asked.extend(configs)
        return {k: [fake_run(c.strategy, c.seed, 0.5) for c in configs] for k in groups}

    monkeypatch.setattr(maze, "train_groups", fake_train_groups)
    monkeypatch.setattr(maze, "make_env", lambda cfg: None)
    runs = [fake_run(s, maze.FIRST_SEED + k, 0.2 + 0.1 * k) for s in ("future", "max-soft") for k in range(2)]
    saved = tmp_path / "m.json"
    saved.write_text(json.dumps({"env": "stand-in", "seeds": 2, "runs": runs, "table": {}}))
    maze.main(["--from", str(saved), "--add", "episode", "max-soft", "--figures", str(tmp_path / "fig")])
    assert [(c.strategy, c.seed, c.episodes) for c in asked] == [("episode", 3000, 5), ("episode", 3001, 5)]
    merged = json.loads(saved.read_text())["runs"]
    assert [r["strategy"] for r in merged] == ["future"] * 2 + ["episode"] * 2 + ["max-soft"] * 2
    assert "max-soft against `episode`" in (tmp_path / "m.md").read_text()


# ----------------------------------------------------------------------------
# sweep.py: the statistics, against values worked out by hand
# ----------------------------------------------------------------------------
def test_steps_to_a_success_level_and_their_table_by_hand():
    """Catches steps counted to the wrong episode (the first evaluation at or above the level), episodes of unequal
    length summed wrongly, and a run that never got there vanishing from the median or the "never" count."""
    from studies.maze import steps_lines, steps_to

    hist = {"eval_success": np.array([0.0, 0.5, 0.92, 0.9, 0.96]), "train_length": np.array([50, 30, 50, 50, 50])}
    assert (steps_to(hist, 0.9), steps_to(hist, 0.95), steps_to(hist, 0.99)) == (130.0, 230.0, None)
    runs = [{"strategy": "future", "steps_to_90": a, "steps_to_95": b} for a, b in ((100, 200), (300, None), (500, None))]
    runs += [{"strategy": "max", "steps_to_90": 1000, "steps_to_95": 1500}]
    table = steps_lines(runs)
    assert table[2] == "| future | 300 [100-500] | never [200-never] | 2/3 |"
    assert table[3] == "| max | 1,000 [1,000-1,000] | 1,500 [1,500-1,500] | 0/1 |"


def test_mann_whitney_without_ties_by_hand():
    """Catches a Mann-Whitney U or p-value that differs from the hand computation."""
    # x all below y: U_x = 0, mean n1 n2 / 2 = 4.5, variance n1 n2 (n + 1) / 12 = 5.25,
    # z = (4.5 - 0.5) / sqrt(5.25), two-sided p = erfc(z / sqrt 2) = 0.0808556
    u, p = sweep.mann_whitney_u([1, 2, 3], [4, 5, 6])
    assert u == 0.0
    assert p == pytest.approx(math.erfc(4 / math.sqrt(5.25) / math.sqrt(2)), rel=1e-12)
    assert p == pytest.approx(0.0808556, abs=1e-7)
    assert sweep.mann_whitney_u([4, 5, 6], [1, 2, 3])[0] == 9.0


def test_mann_whitney_with_ties_by_hand():
    """Catches a tie correction that is missing or wrong."""
    # pooled 1,1,1 -> rank 2; 2,2,2 -> 5; 3,3 -> 7.5; 5 -> 9.  R_x = 2+2+5+9 = 18, U_x = 18 - 10 = 8.
    # tie term sum(t^3 - t) = 24 + 24 + 6 = 54; var = 20/12 * (10 - 54/72) = 15.41667
    u, p = sweep.mann_whitney_u([1, 1, 2, 5], [1, 2, 2, 3, 3])
    assert u == 8.0
    assert p == pytest.approx(math.erfc((2 - 0.5) / math.sqrt(20 / 12 * 9.25) / math.sqrt(2)), rel=1e-12)
    assert sweep.mann_whitney_u([3, 3], [3, 3, 3]) == (3.0, 1.0)  # all tied: no evidence
    assert sweep.average_ranks([3, 1, 3, 2]).tolist() == [3.5, 1.0, 3.5, 2.0]


def test_sweep_command_writes_tables_and_recomputes_them(tmp_path, capsys):
    """Catches a sweep whose tables cannot be regenerated from the saved numbers."""
    out = tmp_path / "s"
    sweep.main(["--seeds", "2", "--tasks", "1D", "--strategies", "future", "max", "--episodes", "3",
                "--jobs", "1", "--out", str(out)])
    saved = json.loads((tmp_path / "s.json").read_text())
    assert [r["strategy"] for r in saved["runs"]["1D"]] == ["future", "future", "max", "max"]
    assert set(saved["table"]["1D"]) == {"future", "max"} and "p_vs_future" in saved["table"]["1D"]["max"]
    text = (tmp_path / "s.md").read_text()
    assert "| max |" in text and "Mann-Whitney" in text
    sweep.main(["--from", str(tmp_path / "s.json")])
    assert (tmp_path / "s.md").read_text() == text  # the same tables from the saved numbers
    assert not (tmp_path / "s.partial.jsonl").exists()  # its runs are in s.json


def test_a_killed_study_resumes_from_its_progress_file_to_the_same_numbers(tmp_path, monkeypatch):
    """Catches a study that loses its finished runs when it is killed, trains them again when rerun, resumes
    into numbers that differ from an unbroken study, trusts a line cut short or runs of other code, or keeps
    its progress file once OUT.json is written."""
    groups = {"1D": [Config(dim=1, episodes=3, n_eval=2, strategy=s, seed=k) for s in ("future", "max")
                     for k in (0, 1)]}
    whole = sweep.train_groups(groups, 1, sweep.run_numbers)
    progress = str(tmp_path / "s.partial.jsonl")
    kept = []

    def killed_at_the_third(hist):
        if len(kept) == 2:
            raise KeyboardInterrupt  # as Ctrl-C or a killed study: the third run is never kept
        kept.append(hist["config"]["seed"])
        return sweep.run_numbers(hist)

    with pytest.raises(KeyboardInterrupt):
        sweep.train_groups(groups, 1, killed_at_the_third, progress)
    assert len(Path(progress).read_text().splitlines()) == 2
    with open(progress, "a") as f:
        f.write('{"key": "[\\"1D\\", {\\"alg')  # a line cut short by a kill in the middle of writing it
    trained, run_many = [], sweep.run_many
    monkeypatch.setattr(sweep, "run_many", lambda configs, *a, **k: trained.extend(configs) or run_many(configs, *a, **k))
    assert sweep.train_groups(groups, 1, sweep.run_numbers, progress) == whole  # bit for bit
    assert trained == groups["1D"][2:]  # only the two that were not kept
    assert len(sweep.read_progress(progress)) == 4  # and the line cut short did not swallow the next one
    monkeypatch.setattr(sweep, "code_digest", lambda: "other code")
    trained.clear()
    assert sweep.train_groups(groups, 1, sweep.run_numbers, progress) == whole
    assert trained == groups["1D"]  # what other code trained is not reused
    sweep.write_results(str(tmp_path / "s"), {"runs": whole}, "tables")
    assert not Path(progress).exists()


@pytest.mark.parametrize("edit, fragment", [
    (lambda e: e["numbers"].update(final_success=1.0, episodes_to_90=1), "line 1: not a whole line"),  # the case
    (lambda e: e.update(numbers="1.0"), "line 1: not a whole line"),  # it gave a TypeError after retraining
    (lambda e: e.pop("sha256"), "line 1: not a whole line"),
])
def test_a_tampered_progress_line_is_trained_again_and_said(tmp_path, monkeypatch, capsys, edit, fragment):
    """Catches a hand-edited progress line trusted (one edit moved future's median episodes to 90% from 41 to 27)
    and a line whose numbers are not a dict crashing the study after the other runs were retrained."""
    groups = {"1D": [Config(dim=1, episodes=3, n_eval=2, strategy="future", seed=k) for k in (0, 1)]}
    progress = str(tmp_path / "s.partial.jsonl")
    whole = sweep.train_groups(groups, 1, sweep.run_numbers, progress)
    lines = Path(progress).read_text().splitlines()
    entry = json.loads(lines[0])
    edit(entry)
    Path(progress).write_text(json.dumps(entry) + "\n" + lines[1] + "\n")
    trained, run_many = [], sweep.run_many
    monkeypatch.setattr(sweep, "run_many", lambda configs, *a, **k: trained.extend(configs) or run_many(configs, *a, **k))
    capsys.readouterr()
    assert sweep.train_groups(groups, 1, sweep.run_numbers, progress) == whole  # the true numbers again
    assert trained == groups["1D"][:1]  # the tampered run, and only it, trained again
    err = capsys.readouterr().err
    assert fragment in err and "that run is trained again" in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("flags, fragment", [
    (["--seeds", "0"], "--seeds: expected a positive integer, got '0'"),
    (["--seeds", "-2"], "--seeds: expected a positive integer, got '-2'"),
    (["--episodes", "0"], "--episodes: expected a positive integer, got '0'"),
    (["--jobs", "0"], "--jobs: expected a positive integer, got '0'"),
    (["--strategies", "future", "bogus"], "--strategies: invalid choice: 'bogus'"),
    (["--strategies", "max"], "--strategies must include future"),
    (["--from", "/nonexistent.json"], "--from /nonexistent.json: No such file or directory"),
    (["--out", "/proc/nope/x"], "--out /proc/nope/x: its files cannot be written there"),
    (["--hard-tolerance", "0"], "--hard-tolerance 0.0: tolerance must lie in [1e-06, 1.5)"),
    (["--hard-tolerance", "nan"], "--hard-tolerance nan: tolerance must be a finite number"),
    (["--seeds", "1000000000"], "--seeds 1,000,000,000: the runs' histories alone need at least"),
])
def test_a_study_refuses_bad_input_in_one_line_before_any_training(flags, fragment, tmp_path):
    """Catches a study that trains on bad input, ends in a traceback (KeyError: 'future'), or writes its progress
    file where it cannot and loses the finished runs."""
    out = ["--out", str(tmp_path / "s")] if "--out" not in flags else []
    proc = subprocess.run([sys.executable, "-m", "studies.sweep", *flags, *out, "--tasks", "1D"], cwd=HERE,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and fragment in proc.stderr, proc.stderr
    assert not any(tmp_path.iterdir())  # nothing trained, nothing written


@pytest.mark.parametrize("text, fragment", [
    ("[]", "not a saved study (a JSON list, not an object)"),
    ('{"configs": []}', "not a saved study: it has no 'runs', 'seeds', 'hard_tolerance'"),
    ('{"runs": 3, "seeds": 2, "hard_tolerance": 0.02}', "its 'runs' is not each run's numbers"),
    ('{"runs": {"1D": [3]}, "seeds": 2, "hard_tolerance": 0.02}', "its 'runs' is not each run's numbers"),
    ('{"runs": [], "seeds": 2', "Expecting"),  # cut short
])
def test_a_study_from_a_file_that_is_not_one_is_one_line(text, fragment, tmp_path):
    """Catches --from a JSON file that is not a saved study ending in KeyError: 'runs' (or TypeError)."""
    (tmp_path / "other.json").write_text(text)
    proc = subprocess.run([sys.executable, "-m", "studies.sweep", "--from", str(tmp_path / "other.json")], cwd=HERE,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and fragment in proc.stderr, proc.stderr


def test_a_progress_line_that_is_not_utf8_is_dropped_and_its_run_trained_again(tmp_path, capsys):
    """Catches a progress file with bytes that are not UTF-8 (a disk error, an editor) stopping the study for ever
    with a UnicodeDecodeError."""
    path = tmp_path / "s.partial.jsonl"
    line = sweep.progress_line("1D", {"auc": 0.5})
    path.write_bytes(line.encode() + b'{"key": "\xff\xfe"}\n' + line.encode())
    assert sweep.read_progress(path) == {"1D": {"auc": 0.5}}
    assert "line 2: not a whole line" in capsys.readouterr().err


@pytest.mark.parametrize("argv, fragment", [
    (["groundtruth", "--collapse", "/nonexistent"], "--collapse /nonexistent: no finished 1D run in /nonexistent"),
    (["benchmark", "--against", "nosuchrev"], "--against nosuchrev: not a commit of this repository"),
    (["benchmark", "--maze-only"], "--maze-only times only the maze's row of --against: give --against too"),
    (["maze", "--env", "CartPole-v1", "--seeds", "2"], "--env CartPole-v1: observation_space must map"),
])
def test_a_study_s_bad_flag_is_one_line_before_any_work(argv, fragment, tmp_path):
    """Catches an empty table and status 0 for a folder that does not exist, a CalledProcessError from git, minutes of
    timing the help says need --against, and five runs that each fail on an env that is not a goal env."""
    if argv[0] == "maze":
        pytest.importorskip("gymnasium", reason="gymnasium is an optional extra (pip install -r requirements-test.txt)")
    proc = subprocess.run([sys.executable, "-m", f"studies.{argv[0]}", *argv[1:], "--out", str(tmp_path / "s")],
                          cwd=HERE, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and fragment in proc.stderr, proc.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("argv, fragment", [
    (["groundtruth", "--from", "COPY/groundtruth.json", "--figure", "/proc/nope/g.png"], "--figure /proc/nope/g.png:"),
    (["maze", "--from", "COPY/maze.json", "--figures", "/proc/nope/m"], "--figures /proc/nope/m_curves.png:"),
    (["fetch_push", "COPY", "--out", "/proc/nope/t"], "--out /proc/nope/t:"),
    (["fetch_push", "COPY", "--out", "COPY/t", "--figure", "/proc/nope/f.png"], "--figure /proc/nope/f.png:"),
    (["benchmark", "--quick", "--out", "/proc/nope/b.json"], "--out /proc/nope/b.json:"),
])
def test_a_study_s_unwritable_output_is_found_before_any_work(argv, fragment, tmp_path):
    """Catches an --out or --figure that cannot be written ending in a traceback from nets.atomic_write after the
    work (a rebuild, the timings), and a half-written result."""
    for name in ("groundtruth.json", "maze.json"):
        shutil.copy(HERE / "studies" / "results" / name, tmp_path / name)
    before = sorted(p.name for p in tmp_path.iterdir())
    argv = [a.replace("COPY", str(tmp_path)) for a in argv]
    proc = subprocess.run([sys.executable, "-m", f"studies.{argv[0]}", *argv[1:]], cwd=HERE, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and fragment in proc.stderr, proc.stderr
    assert "its files cannot be written there" in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.parametrize("study", ["ablation", "groundtruth", "maze"])
def test_every_study_refuses_more_seeds_than_memory_holds_before_building_a_config(study, tmp_path):
    """Catches a study that builds a billion configs (minutes, no output) where maxher.py refuses in a second."""
    proc = subprocess.run([sys.executable, "-m", f"studies.{study}", "--seeds", "1000000000", "--out",
                           str(tmp_path / "s")], cwd=HERE, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "histories alone need at least" in proc.stderr, proc.stderr
    assert not any(tmp_path.iterdir())


def test_ctrl_c_stops_a_study_with_one_line_and_the_same_command_finishes_it_bit_for_bit(tmp_path):
    """Catches a study that prints a traceback on Ctrl-C, ends with status 0, keeps a run cut short, or
    whose rerun trains again what was kept or gives other numbers than an unbroken study."""
    def command(out):
        return [sys.executable, "-m", "studies.sweep", "--tasks", "1D", "--strategies", "future", "--seeds", "4",
                "--episodes", "80", "--jobs", "2", "--out", str(out)]

    proc = subprocess.Popen(command(tmp_path / "cut"), cwd=HERE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    progress = tmp_path / "cut.partial.jsonl"
    while not progress.exists() or not progress.read_text().endswith("\n"):  # one run kept, the next ones running
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    (line,) = err.strip().splitlines()
    assert line.startswith("stopped by SIGINT: ") and "the same command resumes the study" in line
    kept = len(progress.read_text().splitlines())
    assert 1 <= kept < 4 and f"{kept} finished runs are kept" in line  # what finished, not what was cut short
    resumed = subprocess.run(command(tmp_path / "cut"), cwd=HERE, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0 and f"resuming: {kept} finished runs" in resumed.stdout, resumed.stderr
    whole = subprocess.run(command(tmp_path / "whole"), cwd=HERE, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr
    assert (tmp_path / "cut.json").read_text() == (tmp_path / "whole.json").read_text()
    assert not progress.exists()


def test_spearman_by_hand():
    """Catches a rank correlation that differs from the hand computation."""
    assert sweep.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert sweep.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (1, 2, 3) against (1, 3, 2): 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6 * 2 / 24 = 0.5
    assert sweep.spearman([1, 2, 3], [5, 9, 7]) == pytest.approx(0.5)
    assert np.isnan(sweep.spearman([1, 1, 1], [1, 2, 3]))


def test_single_run_ordering_probability_by_hand():
    """Catches a wrong count of the one-seed-per-method comparisons that show the paper's ordering."""
    from studies import ablation

    # final < future < max holds for (1, 2, 3), (1, 2, 4), (1, 3, 4), (2, 3, 4) out of 2 * 2 * 2 = 8 combinations
    e90 = {"final": [1, 2], "future": [2, 3], "max": [3, 4]}
    assert ablation.single_run_ordering(e90) == pytest.approx(4 / 8)
    assert ablation.single_run_ordering({"final": [5], "future": [5], "max": [6]}) == 0.0  # a tie is no ordering
    assert set(ablation.SETTINGS["paper (all of them)"]) == set(maxher.PAPER)
    for change in ablation.SETTINGS.values():
        Config(dim=2, **change)




@pytest.mark.parametrize("study, name, extra", [
    ("sweep", "sweep", []), ("ablation", "ablation", []), ("groundtruth", "groundtruth", ["--figure", "{tmp}/g.png"]),
    *[("maze", name, ["--no-goals", "--figures", "{tmp}/m"])
      for name in ("maze", "maze_medium", "maze_umaze_mujoco337", "fetch_reach", "fetch_reach_float64", "fetch_push")]])
def test_every_study_rebuilds_its_saved_tables_from_its_saved_numbers(study, name, extra, tmp_path):
    """Catches a study whose committed tables no longer follow from its committed per-run numbers (a table edited
    by hand, or analysis code changed without regenerating): --from on a copy of the numbers, without training;
    and a rebuild that deletes the progress file of a study of the same name under way (it lost 13 FetchReach runs)."""
    import importlib
    import shutil

    module = importlib.import_module(f"studies.{study}")
    saved = HERE / "studies" / "results" / f"{name}.json"
    shutil.copy(saved, tmp_path / saved.name)
    progress = tmp_path / f"{name}.partial.jsonl"  # a study of the same name under way, whose runs a rebuild keeps
    progress.write_text("a line of a run that finished\n")
    module.main(["--from", str(tmp_path / saved.name), *(x.format(tmp=tmp_path) for x in extra)])
    assert progress.read_text() == "a line of a run that finished\n"
    committed = saved.with_suffix(".md").read_text()
    rebuilt = (tmp_path / f"{name}.md").read_text()
    if "--no-goals" in extra:  # the goal figure's summary line needs the real maze (the optional extras)
        committed = committed.split("\nMax HER's goals over")[0].rstrip("\n") + "\n"
    assert rebuilt == committed


def test_probe_records_the_goal_max_her_picks_and_leaves_the_registry_as_it_was():
    """Catches a probe that records another goal than Max HER's pick, or leaves its strategy registered."""
    records = probe.probe_max_her(1, [0, 1], episodes=4)
    assert len(records) == 8 and "max-probe" not in maxher.STRATEGIES
    assert {r["kind"] for r in records} <= {"first", "middle", "wall", "last"}
    assert all(0 < r["time"] <= 1 for r in records)
    assert ["rho" in r for r in records] == [False, True, True, True] * 2  # from each run's second episode on
    plain = maxher.train(Config(dim=1, strategy="max", seed=0, episodes=4, n_eval=0))  # the same run, unprobed
    picked = [r["time"] for r in records[:4]]  # its goal's j/T, recorded by train() itself as relabel_time
    same = [abs(a - b) < 1e-12 for a, b, r in zip(picked, plain["relabel_time"], records) if r["kind"] != "wall"]
    assert same and all(same)  # (at a wall a state repeats, and train() records its first time)


def test_the_beyond_the_paper_notebook_executes_and_its_saved_outputs_are_current():
    """Catches a cell of studies/beyond_the_paper.ipynb that fails on the current code or the saved results, and
    saved outputs that no longer match (compared only on the machine that made them: its last cell says which)."""
    nbclient = pytest.importorskip("nbclient")
    import nbformat

    from test_maxher import printed

    path = Path(__file__).resolve().parent / "beyond_the_paper.ipynb"
    saved, nb = nbformat.read(path, as_version=4), nbformat.read(path, as_version=4)
    nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent.parent)}}).execute()
    if printed(saved.cells[-1]) != printed(nb.cells[-1]):
        pytest.skip(f"its checks pass here; its saved outputs were made on another machine: {printed(saved.cells[-1])}")
    for i, (old, new) in enumerate(zip(saved.cells, nb.cells)):
        if new.cell_type == "code":
            assert printed(new) == printed(old), f"cell {i} prints something else now: re-run the notebook"


def test_the_beyond_the_paper_notebook_s_code_cells_are_at_most_15_lines():
    """Catches a wall of plumbing in the study's notebook: each code cell shows the one thing it demonstrates."""
    import nbformat

    nb = nbformat.read(Path(__file__).resolve().parent / "beyond_the_paper.ipynb", as_version=4)
    walls = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and len(c.source.splitlines()) > 15]
    assert not walls, f"cells {walls} are longer than 15 lines"


def test_fetch_push_reads_evaluations_and_smooths_them_as_its_docstring_says():
    """Catches the Push table counting the repeated rows between evaluations as evaluations, "final" or "steps to X%"
    over another window than the last 5 evaluations, and a stopped run reported as finished: a history made by hand,
    evaluated every 2nd episode, stopped after 12 of a budget of 14; then the same with a budget of 12, whose last
    episode is evaluated too."""
    from studies import fetch_push

    evals = {1: 0.0, 3: 0.2, 5: 0.6, 7: 0.8, 9: 0.9, 11: 1.0, 12: 1.0}
    success, latest = [], None
    for m in range(1, 13):
        latest = evals.get(m, latest)
        success.append(latest)
    hist = {"config": {"strategy": "future", "seed": 4001, "eval_every": 2, "episodes": 14, "updates": 5,
                       "batch_size": 1024, "tau": 0.00625},
            "episode": np.arange(1, 13), "train_length": np.full(12, 50.0), "eval_success": np.array(success),
            "wall_time": np.linspace(1, 120, 12)}
    steps, got = fetch_push.evaluations(hist)
    assert steps.tolist() == [50, 150, 250, 350, 450, 550] and got.tolist() == [0.0, 0.2, 0.6, 0.8, 0.9, 1.0]
    row = fetch_push.run_row(hist)
    # windows of 5: (0 + .2 + .6 + .8 + .9) / 5 = 0.5 at the 5th evaluation (450 steps); then 0.7 at the 6th
    assert row["steps_to_50"] == 450 and row["steps_to_90"] is None
    assert math.isclose(row["final"], 0.7) and math.isclose(row["auc"], 3.5 / 6)
    assert row["role"] == "held out" and not row["finished"] and row["steps"] == 600 and row["wall_time"] == 120
    hist["config"]["episodes"] = 12  # the same run, its budget reached: the last episode is evaluated too
    steps, got = fetch_push.evaluations(hist)
    assert steps.tolist()[-1] == 600 and fetch_push.run_row(hist)["finished"]


def test_fetch_push_compares_strategies_on_the_seeds_all_of_them_finished():
    """Catches a comparison of strategies over different seeds (max's unfinished third seed counted, or future's
    seed that max never ran), a tuning run among the held-out ones, a target counted by "reached" instead of
    "ended at", and an AUC difference taken against the wrong run: hand-made rows."""
    from studies import fetch_push

    def row(strategy, seed, final, auc, finished=True, role="held out"):
        return {"strategy": strategy, "seed": seed, "final": final, "auc": auc, "finished": finished, "role": role}

    rows = [row("future", 0, 0.95, 0.9, role="tuning"), row("future", 4000, 0.72, 0.23), row("future", 4001, 0.98, 0.38),
            row("future", 4002, 0.91, 0.30), row("max", 4000, 0.90, 0.33), row("max", 4001, 0.5, 0.20),
            row("max", 4002, 0.1, 0.05, finished=False)]
    summary = {r["strategy"]: r for r in fetch_push.strategies(rows)}
    assert summary["future"]["seeds"] == summary["max"]["seeds"] == [4000, 4001]
    assert summary["future"]["at_target"] == 1 and summary["max"]["at_target"] == 1  # 0.90 counts, 0.72 does not
    assert math.isclose(summary["max"]["final"], 0.70) and math.isclose(summary["future"]["auc"], 0.305)
    assert np.allclose(summary["max"]["auc_minus_baseline"], [0.10, -0.18])
    assert np.allclose(summary["future"]["auc_minus_baseline"], [0.0, 0.0])
    table = fetch_push.strategies_markdown(fetch_push.strategies(rows))
    assert "seeds 4000, 4001" in table and "| max | 1 of 2 | 0.70 | 0.265 | +0.100, -0.180 |" in table
    assert fetch_push.strategies_markdown(fetch_push.strategies([row("future", 0, 0.9, 0.3, role="tuning")])) == ""


def test_fetch_push_refuses_a_folder_that_is_no_run_folder_in_one_line(tmp_path):
    """Catches a traceback for a mistyped folder, and a table of a task whose episodes are not Fetch's 50 steps."""
    out = subprocess.run([sys.executable, "-m", "studies.fetch_push", str(tmp_path), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, cwd=HERE, timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "not a run folder" in out.stderr
    (tmp_path / "plan.json").write_text(json.dumps({"env": "point", "dim": 1, "configs": [dataclasses.asdict(Config())]}))
    out = subprocess.run([sys.executable, "-m", "studies.fetch_push", str(tmp_path), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, cwd=HERE, timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "not of a Fetch env" in out.stderr


def test_benchmark_calls_the_core_as_it_is_now():
    """Catches studies/benchmark.py falling behind a core signature: scoring_share's wrapper of max_her_scores took
    no keyword arguments, so once relabel_max passed poll= the whole benchmark stopped at that row with a TypeError.
    Tiny sizes; no time is asserted, only that each piece runs and what it checks holds."""
    from studies import benchmark
    share = benchmark.scoring_share(Config(dim=1, strategy="max", episodes=2, n_eval=0, snapshot_every=0))
    assert 0 < share < 1
    (row,) = benchmark.max_her_rows((6,), 1)
    assert row["T"] == 6 and row["agree"]  # the batched scores are the double loop's


def test_benchmark_refuses_an_out_it_cannot_write_before_timing_anything(tmp_path):
    """Catches a traceback after minutes of timing: --out's folder is made (or refused, one line) first."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    run = subprocess.run([sys.executable, "-m", "studies.benchmark", "--quick", "--out", str(blocker / "b.json")],
                         cwd=HERE, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.count("\n") == 1 and "--out" in run.stderr and "Traceback" not in run.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_reference_runs_stopped_is_one_line_and_writes_nothing(sig):
    """Catches python -m studies.reference_runs ending a Ctrl-C in a KeyboardInterrupt traceback, or a SIGTERM
    without a word."""
    proc = subprocess.Popen([sys.executable, "-m", "studies.reference_runs"], cwd=HERE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    ticks = os.sysconf("SC_CLK_TCK")
    while proc.poll() is None and sum(map(int, Path(f"/proc/{proc.pid}/stat").read_text().split()[13:15])) < 2 * ticks:
        time.sleep(0.05)  # until it has used 2 s of CPU: its imports done, its first of four runs training
    os.killpg(proc.pid, sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig and "Traceback" not in err, err
    (line,) = err.strip().splitlines()
    assert line.startswith(f"python -m studies.reference_runs: stopped by {signal.Signals(sig).name} before"), line


def test_fetch_push_says_a_damaged_run_folder_in_one_line(tmp_path):
    """Catches a plan.json that is [] or lacks its configs, a run's config.json edited to eval_every 0, and folders
    whose only history is cut short ending in a KeyError, a ZeroDivisionError or matplotlib's ValueError."""
    from tooling.runs import save_run

    cfg = Config(env="FetchPush-v4", strategy="future", seed=4001, episodes=3)
    hist = train(maxher.Config(dim=1, strategy="future", episodes=3, seed=1))  # its numbers, under Push's config
    hist["config"] = dataclasses.asdict(cfg.resolved())
    run = tmp_path / "push"
    save_run(hist, run / "future" / "seed4001")

    def fetch_push(*plans):
        (run / "plan.json").write_text(plans[0])
        proc = subprocess.run([sys.executable, "-m", "studies.fetch_push", str(run), "--out", str(tmp_path / "t"),
                               "--figure", str(tmp_path / "t.png")], cwd=HERE, capture_output=True, text=True,
                              timeout=120)
        assert "Traceback" not in proc.stderr, proc.stderr
        return proc

    plan = json.dumps({"env": "FetchPush-v4", "configs": [dataclasses.asdict(cfg)]})
    assert fetch_push(plan).returncode == 0  # the folder as saved
    for text, fragment in (("[]", "plan.json is not a readable plan"), ('{"env": "FetchPush-v4"}', "configs")):
        proc = fetch_push(text)
        assert proc.returncode == 2 and fragment in proc.stderr and len(proc.stderr.splitlines()) == 1, proc.stderr
    config = run / "future" / "seed4001" / "config.json"
    config.write_text(config.read_text().replace('"eval_every": 5', '"eval_every": 0'))
    proc = fetch_push(plan)
    assert proc.returncode == 2 and "config.json: eval_every must be" in proc.stderr, proc.stderr
    (run / "future" / "seed4001" / "history.npz").write_bytes(b"PK\x03\x04cut")
    proc = fetch_push(plan)
    assert proc.returncode == 2 and "has a readable history" in proc.stderr, proc.stderr
