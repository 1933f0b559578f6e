"""Tests for the support code (tooling/): the command line, run folders, signals and --resume,
workers, the memory estimate, file writing and the figures.

Run:  python -m pytest -q      (from the repository's top folder, as CI does)
"""

import contextlib
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import maxher
import nets
from maxher import STRATEGIES, Agent, Batch, bellman_target
from nets import MLP
from tooling import checks, cli, plots, runs
from tooling.runs import run_many
from tooling.config import RunConfig as Config

HERE = Path(__file__).resolve().parent.parent  # the repository


# ----------------------------------------------------------------------------
# tooling.py
# ----------------------------------------------------------------------------
def test_memory_is_estimated_before_anything_is_allocated():
    """Catches a run that cannot fit (Max HER's T x T batch, the buffer) starting anyway and dying of MemoryError."""
    parts = checks.memory_estimate(Config(dim=2, strategy="future", buffer_size=10 ** 12), (2, 2, 2), 100)
    assert parts["replay buffer"] > 10 ** 13
    with pytest.raises(ValueError, match=r"needs about \d+(\.\d+)? TB of memory \(replay buffer \d+(\.\d+)? TB"):
        checks.check_memory(parts)
    maze = checks.memory_estimate(Config(env="PointMaze_UMaze-v3", strategy="max"), (4, 2, 2), 300)
    long = checks.memory_estimate(Config(dim=2, strategy="max", max_steps=10 ** 5), (2, 2, 2), 10 ** 5)
    pairs = "scored (transition, goal) pairs"
    assert maze[pairs] < 2 ** 28 > long[pairs]  # scored in batches of MAX_HER_ROWS
    small = checks.memory_estimate(Config(dim=1, strategy="future"), (1, 1, 1), 100)
    assert pairs not in small and 10 ** 6 < sum(small.values()) < 10 ** 9
    checks.check_memory(small)  # a default run fits


def test_memory_estimate_reads_what_a_strategy_adds_from_its_registry_entry():
    """Catches the estimate keeping its own list of strategies: a strategy registered as exercise 8 does, with
    3k goals per transition, must be estimated at 3k goals, not at a default; and a bare function is refused."""
    def relabelled(cfg):
        return checks.memory_estimate(cfg, (1, 1, 1), 100)["relabelled transitions"]

    STRATEGIES["triple"] = maxher.Strategy(maxher.relabel_future, goals=lambda k: 3 * k, uses_k=True)
    try:
        triple, future = relabelled(Config(strategy="triple", k=5)), relabelled(Config(strategy="future", k=5))
        assert triple == 3 * future > 0
        assert relabelled(Config(strategy="final")) == future / 5 and relabelled(Config(strategy="none")) == 0
        assert "scored (transition, goal) pairs" not in checks.memory_estimate(Config(strategy="triple"), (1, 1, 1), 100)
        STRATEGIES["bare"] = maxher.relabel_future
        with pytest.raises(ValueError, match=r"STRATEGIES\['bare'\] must be a Strategy"):
            Config(strategy="bare")
    finally:
        STRATEGIES.pop("triple")
        STRATEGIES.pop("bare", None)
    for name, entry in STRATEGIES.items():  # the registry's own facts, against what each relabel returns
        ep = maxher.Episode(np.arange(9.0)[:, None], np.arange(9.0)[:, None], np.ones((8, 1)), np.array([20.0]))
        cfg = Config(hidden=3).resolved()
        agent = Agent(1, 1, 1, cfg, np.random.default_rng(0))
        ctx = maxher.RelabelContext(rng=np.random.default_rng(0), k=3, agent=agent, env=maxher.PointGoalEnv(1),
                                    gamma=0.98, seen=np.zeros((5, 1)), cfg=cfg)
        t, _ = entry.relabel(ep, ctx)
        assert len(t) == 8 * entry.goals(3), name


def test_workers_never_outnumber_runs_or_usable_cpus(monkeypatch):
    """Catches --jobs 100000 --seeds 2 forking thousands of processes, `taskset -c 0` getting two workers, and a
    sweep with more runs in flight than workers (a run per worker at a time: a stop reaches every queued run)."""
    cpus = len(os.sched_getaffinity(0))
    assert runs.workers_for(100_000, 2) == min(2, cpus)
    assert runs.workers_for(6, 100) == min(6, cpus) and runs.workers_for(3, 1) == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})  # as under taskset -c 0
    assert runs.workers_for(6, 100) == 1
    monkeypatch.undo()
    real, started, alive_at_start = runs.multiprocessing.get_context(), [], []

    class Counting:  # the real context, counting the workers alive whenever one starts
        Pipe, Event, get_start_method = real.Pipe, real.Event, real.get_start_method

        def Process(self, *args, **kwargs):
            alive_at_start.append(sum(p.is_alive() for p in started))
            started.append(real.Process(*args, **kwargs))
            return started[-1]

    monkeypatch.setattr(runs.multiprocessing, "get_context", Counting)
    monkeypatch.setattr(maxher, "usable_cpus", lambda: 2)
    hists = run_many([Config(episodes=1, n_eval=0, seed=s) for s in range(5)], jobs=6)
    assert [h["config"]["seed"] for h in hists] == list(range(5)) and len(started) == 5
    assert max(alive_at_start) <= 1  # two workers: at most one other alive when one starts


def test_plot_and_table_keep_every_seed_and_mark_the_diverged_ones():
    """Catches a run diverged in episode 1 crashing plot_curves, and one short seed cutting every curve short."""
    def fake(n, diverged=None):
        h = {panel[0]: np.linspace(0, 1, n) for panel in maxher.PANELS}
        h.update(episode=np.arange(1, n + 1), eval_success=np.full(n, 1.0), train_success=np.full(n, 1.0),
                 config={"strategy": "future"}, diverged=diverged, interrupted=False,
                 episodes_to_90_eval=1 if n else None, episodes_to_90_train=None,
                 episodes_to_sustained_90_eval=1 if n else None)
        return h

    groups = {"future": [fake(20), fake(5, "non-finite loss"), fake(0, "non-finite loss")]}
    fig = maxher.plot_curves(groups, dim=2)
    titles = [ax.get_title() for ax in fig.axes]
    assert "Fig. 1" not in titles[0] and "not in the paper" in titles[0] and "Fig. 3" in titles[2]
    (line,) = [ln for ln in fig.axes[0].lines if ln.get_label().startswith("future")]
    assert len(line.get_xdata()) == 20  # the longest run, not the shortest
    assert "2 diverged" in line.get_label()
    assert "3 (2 diverged)" in cli.summary_table(groups)


def robotics_or_skip():
    pytest.importorskip("mujoco", reason="the optional extras are not installed: pip install -r requirements-extra.txt")
    pytest.importorskip("gymnasium_robotics", reason="the optional extras are not installed: "
                        "pip install -r requirements-extra.txt")


def test_smoke_real_point_maze_trains_from_the_command_line(tmp_path):
    """Runs a few episodes of `python maxher.py --env PointMaze_UMaze-v3` on the real MuJoCo maze
    (skipped, with its reason, without the extras): catches the adapter missing what the real env does."""
    robotics_or_skip()
    proc = run_cli("--env", "PointMaze_UMaze-v3", "--strategy", "max", "--episodes", "2", "--n-eval", "1",
                   "--out", tmp_path, "--quiet", timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run,) = tmp_path.iterdir()
    hist = runs.load_history(run / "max" / "seed0")
    assert hist["train_length"].tolist() == [300, 300] and hist["config"]["depth"] == 2
    assert hist["config"]["env"] == "PointMaze_UMaze-v3" and (run / "curves.png").exists()
    assert_one_line_error(run_cli("--env", "PointMaze_Nope-v3", "--out", tmp_path), "PointMaze_Nope")


@pytest.mark.parametrize("continuing", [True, False])
def test_a_real_maze_answers_termination_for_a_batch_as_it_does_row_by_row(continuing):
    """Catches the adapter's shortcut for a continuing maze (never terminated) disagreeing with what the env itself
    says one pair at a time, or being taken for an episodic maze."""
    robotics_or_skip()
    from tooling import gymgoal

    env = gymgoal.make("PointMaze_UMaze-v3", None, continuing)
    assert env.never_terminates is continuing
    rng = np.random.default_rng(0)
    ag = rng.uniform(-1.5, 1.5, (500, 2))
    dg = ag + rng.normal(scale=0.4, size=ag.shape)  # some within the goal radius (0.45), some not
    row_by_row = [env.env.unwrapped.compute_terminated(a, d, {}) for a, d in zip(ag, dg)]
    assert env.compute_terminated(ag, dg, {}).tolist() == row_by_row
    assert any(row_by_row) is not continuing


def test_smoke_real_fetch_reach_trains_with_baselines_recipe_from_the_command_line(tmp_path):
    """Runs a few episodes of `python maxher.py --env FetchReach-v4` on the real MuJoCo robot (skipped, with its
    reason, without the extras): catches the Fetch defaults, the normaliser, minibatch-time relabelling or the
    adapter failing on the real env, and a non-goal env or an unknown Fetch id not being one line."""
    robotics_or_skip()
    proc = run_cli("--env", "FetchReach-v4", "--strategy", "future", "--episodes", "3", "--n-eval", "1",
                   "--eval-every", "1", "--updates", "2", "--batch-size", "32", "--out", tmp_path, "--quiet", timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run,) = tmp_path.iterdir()
    hist = runs.load_history(run / "future" / "seed0")
    assert hist["train_length"].tolist() == [50, 50, 50]
    cfg = hist["config"]
    assert (cfg["hidden"], cfg["depth"], cfg["replay_k"], cfg["normalise"], cfg["updates"]) == (256, 3, 4, True, 2)
    assert np.isfinite(hist["critic_loss"]).all() and np.isfinite(hist["eval_success"]).all()
    assert_one_line_error(run_cli("--env", "FetchReach-v9", "--out", tmp_path), "FetchReach-v9")
    assert_one_line_error(run_cli("--env", "CartPole-v1", "--out", tmp_path), "a goal env")


def test_a_real_fetch_env_never_terminates_as_the_adapter_says():
    """Catches the adapter's shortcut for the robot envs (never terminated) disagreeing with the env's own answer
    for each pair, or being taken for an env that can terminate."""
    robotics_or_skip()
    from tooling import gymgoal

    env = gymgoal.make("FetchReach-v4")
    assert env.never_terminates and not gymgoal.make("PointMaze_UMaze-v3", None, False).never_terminates
    rng = np.random.default_rng(0)
    ag = rng.uniform(1.0, 1.5, (200, 3))
    dg = ag + rng.normal(scale=0.03, size=ag.shape)  # many within Fetch's 0.05 of the goal
    assert not any(env.env.unwrapped.compute_terminated(a, d, {}) for a, d in zip(ag, dg))
    assert env.compute_terminated(ag, dg, {}).tolist() == [False] * 200
    assert (env.compute_reward(ag, dg, {}) == 0.0).any()  # reached goals, paid 0, still not terminal


# ----------------------------------------------------------------------------
def run_cli(*args, timeout=120, **kwargs):
    return subprocess.run([sys.executable, str(HERE / "maxher.py"), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, **kwargs)


def assert_one_line_error(proc, fragment):
    """Exit status 2, no traceback, and one line that says what is wrong."""
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("maxher.py: error: "), proc.stderr
    assert fragment in lines[0], lines[0]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A run folder of one tiny 1D run, made once for the tests that read one."""
    out = tmp_path_factory.mktemp("trained")
    assert cli.main(["--episodes", "2", "--out", str(out), "--quiet", "--no-plot"]) == 0
    (run,) = out.iterdir()
    return run / "max" / "seed0"


BAD_FLAGS = [  # (flags, what the one line must say)
    (["--updates", "100000000000", "--episodes", "2"], "updates must lie in [0, 10,000] per episode"),
    (["--action-noise", "1e308"], "action_noise must lie in [0, 10] half-widths"),
    (["--action-l2", "1e9"], "action_l2 must lie in [0, 1000]"),
    (["--norm-clip", "3"], "--norm-clip does nothing without --normalise"),
    (["--strategy", "maxx"], "invalid choice: 'maxx'"), (["--dim", "3"], "invalid choice: 3"),
    (["--episodes", "0"], "expected a positive integer"), (["--seeds", "0"], "expected a positive integer"),
    (["--episodes", "ten"], "expected a positive integer, got 'ten'"), (["--gamma", "1.5"], "gamma must lie in (0, 1)"),
    (["--bogus"], "unrecognized arguments: --bogus"), (["--seed", "-1"], "seed must be non-negative"),
    (["--seed", "1.5"], "invalid int value: '1.5'"), (["--gamma", "nan"], "gamma must be a finite number"),
    (["--dt", "inf"], "dt must be a finite number"), (["--dt", "50"], "dt must be a finite number in (0, 10]"),
    (["--tolerance", "inf"], "tolerance must be a finite number"),
    (["--tolerance", "5"], "most episodes would start solved"),
    (["--dim", "2", "--tolerance", "3"], "tolerance must lie in [1e-06, 1.5)"),
    (["--tolerance", "1e-9"], "tolerance must lie in [1e-06, 5)"),
    (["--lr-critic", "-1"], "learning rates must be positive"),
    (["--eval-episodes", "3"], "--eval-episodes does nothing without --eval"),
    (["--strategy", "max", "--k", "3"], "--k does nothing with --strategy max"),
    (["--strategy", "future", "--alpha", "2"], "--alpha does nothing with --strategy future"),
    (["--buffer-size", str(10 ** 12)], "needs about"), (["--hidden", str(10 ** 9)], "needs about"),
    (["--n-eval", str(10 ** 9)], "needs about"), (["--seeds", str(10 ** 9)], "needs about"),
    (["--strategy", "future", "--k", str(10 ** 6)], "needs about"),
    (["--max-steps", str(10 ** 9)], "needs about"),
    (["--env", "PointMaze_UMaze-v3", "--dim", "2"], "--dim does nothing with --env PointMaze_UMaze-v3"),
    (["--env", "PointMaze_UMaze-v3", "--tolerance", "0.1"], "--tolerance does nothing with --env"),
    (["--continuing"], "--continuing does nothing with the paper's tasks"),
    (["--env", ""], "env must be 'point' or a Gymnasium env id"),
    (["--depth", "0"], "expected a positive integer"), (["--eval-every", "0"], "expected a positive integer"),
    (["--eval", "/nonexistent/run"], "holds no trained run"), (["--resume", "/nonexistent/run"], "no plan.json"),
    (["--eval", "RUN", "--strategy", "max"], "--strategy does nothing with --eval"),
    (["--eval", "RUN", "--resume", "RUN"], "two different modes"),
    (["--resume", "RUN", "--episodes", "5"], "--episodes does nothing with --resume"),
]


@pytest.mark.parametrize("flags, fragment", BAD_FLAGS, ids=[" ".join(f)[:40] for f, _ in BAD_FLAGS])
def test_cli_bad_input_exits_2_with_one_line_and_no_traceback(flags, fragment, tmp_path, trained_run):
    """Catches a CLI mistake that prints a traceback, exits with another status, hangs, or starts a run folder."""
    flags = [str(trained_run) if f == "RUN" else f for f in flags]
    out = [] if "--eval" in flags or "--resume" in flags else ["--out", tmp_path]
    assert_one_line_error(run_cli(*flags, *out, timeout=60), fragment)
    assert not any(tmp_path.iterdir())  # refused up front: no run folder, so nothing was trained


@pytest.mark.parametrize("where, fragment", [("file", "cannot make a run folder there (it is a file, not a folder)"),
                                              ("/dev/null", "cannot make a run folder there (it is a device, not a folder)"),
                                              ("/dev/null/sub", "Not a directory"),
                                              ("/proc/maxher-runs", "cannot make a run folder there")])
def test_cli_unusable_out_folder_is_one_line(where, fragment, tmp_path):
    """Catches a traceback when --out names a file, /dev/null or a place nobody can write."""
    if where == "file":
        where = tmp_path / "a-file"
        where.write_text("not a folder")
    assert_one_line_error(run_cli("--episodes", "1", "--out", where), fragment)


def test_cli_corrupt_or_mismatched_parameter_file_is_one_line(trained_run, tmp_path):
    """Catches BadZipFile/EOFError tracebacks from a truncated actor.npz, and a mismatched one accepted."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    whole = (run / "actor.npz").read_bytes()
    (run / "actor.npz").write_bytes(whole[:len(whole) // 2])
    assert_one_line_error(run_cli("--eval", run), "actor.npz is not a readable .npz parameter file")
    MLP([3, 7, 1]).save(run / "actor.npz")
    assert_one_line_error(run_cli("--eval", run), "needs {'W1': (2, 4)")


def test_cli_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    """Catches a full disk turning into chained tracebacks instead of one line naming the file."""
    import errno

    def full(path, write):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    for module in (cli, runs):
        monkeypatch.setattr(module, "atomic_write_text", lambda path, text: full(path, None))
    for module in (runs, maxher, nets):
        monkeypatch.setattr(module, "atomic_write", full)
    with pytest.raises(SystemExit, match="^2$"):
        cli.main(["--episodes", "1", "--out", str(tmp_path), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("maxher.py: error: cannot write ")
    assert err[0].endswith("plan.json: No space left on device (see --help)")


def test_cli_help_lists_the_registry():
    """Catches --strategy choices that are not exactly the registry's (plus 'all')."""
    proc = subprocess.run([sys.executable, str(HERE / "maxher.py"), "--help"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    assert "--strategy {" + ",".join([*STRATEGIES, "all"]) + "}" in proc.stdout.replace("\n", "")
    assert "--eval RUN_DIR" in proc.stdout


def test_cli_run_folder_and_eval(tmp_path, capsys):
    """Catches a run folder missing a file, half-written files, and --eval failing on a real run."""
    assert cli.main(["--dim", "2", "--strategy", "future", "--episodes", "3", "--out", str(tmp_path),
                        "--quiet"]) == 0
    (run,) = tmp_path.iterdir()
    assert run.name.endswith("_2d_future_seed0")  # as the six files' command names it (tooling/test_repository.py)
    leaf = run / "future" / "seed0"
    for name in ("config.json", "metrics.csv", "history.npz", "actor.npz", "critic.npz", "summary.json"):
        assert (leaf / name).is_file(), name
    assert (run / "curves.png").read_bytes()[:4] == b"\x89PNG"
    lines = (leaf / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("episode,train_return") and len(lines) == 4
    assert json.loads((leaf / "config.json").read_text())["hidden"] == 20
    hist = runs.load_history(leaf)
    assert hist["eval_success"].shape == (3,) and hist["q_snapshots"]["q"].shape == (2, 41, 41)
    assert not [p for p in tmp_path.rglob(".tmp-*")]  # no half-written files
    capsys.readouterr()
    assert cli.main(["--eval", str(run), "--eval-episodes", "4"]) == 0
    assert "success rate" in capsys.readouterr().out
    assert (leaf / "eval_trajectories.png").is_file()
    # a critic of the wrong shape is a clear error, exit status 2
    MLP([3, 7, 1]).save(leaf / "critic.npz")
    with pytest.raises(SystemExit, match="^2$"):
        cli.main(["--eval", str(leaf)])
    assert "needs" in capsys.readouterr().err


def test_config_json_records_only_the_fields_that_apply_to_the_task(tmp_path):
    """Catches a maze run recording the point task's dim, dt and tolerance (or a point run the maze's continuing),
    and a recorded config that does not load back into the config that ran."""
    from tooling.test_checks import adapted_stand_in

    point = maxher.train(Config(dim=2, episodes=2, n_eval=1))
    maze = maxher.train(Config(env="stand-in maze", hidden=4, episodes=2, n_eval=1, batch_size=8), adapted_stand_in)
    for hist, absent in ((point, {"continuing"}), (maze, {"dim", "dt", "tolerance", "ground_truth"})):
        folder = tmp_path / hist["config"]["env"]
        runs.save_run(hist, folder)
        recorded = json.loads((folder / "config.json").read_text())
        assert absent.isdisjoint(recorded) and set(recorded) | absent == set(hist["config"])
        assert Config(**recorded) == Config(**hist["config"])  # what is left out is what the task never reads


def test_cli_several_strategies_and_seeds(tmp_path, capsys):
    """Catches --strategy all / --seeds losing runs or writing them to the wrong folders."""
    assert cli.main(["--strategy", "all", "--seeds", "2", "--episodes", "2", "--jobs", "2",
                        "--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    (run,) = tmp_path.iterdir()
    assert sorted(p.name for p in run.iterdir() if p.is_dir()) == sorted(STRATEGIES)
    assert (run / "max" / "seed1" / "actor.npz").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary) == 2 * len(STRATEGIES)
    out = capsys.readouterr().out
    assert all(s in out for s in STRATEGIES)


def test_cli_divergence_writes_results_and_says_where(tmp_path, capsys):
    """Catches a diverged run that exits 0, hides where it diverged, or writes nothing."""
    code = cli.main(["--episodes", "3", "--lr-critic", "1e200", "--no-clip-target",
                        "--out", str(tmp_path), "--quiet"])
    assert code == 1
    err = capsys.readouterr().err
    assert "max seed 0 diverged: non-finite loss at episode 1, step" in err  # diverges in its first episode
    (run,) = tmp_path.iterdir()
    assert json.loads((run / "max" / "seed0" / "summary.json").read_text())["diverged"]
    assert "1 (1 diverged)" in (run / "summary.txt").read_text()
    assert (run / "curves.png").read_bytes()[:4] == b"\x89PNG"  # a run with no finished episode still plots


# -- Ctrl-C, SIGTERM and --resume ---------------------------------------------------
def live_processes(field, value):
    """Pids of the live processes whose /proc/<pid>/stat has ``value`` in ``field`` (after the name: 1 is the
    parent's pid, 3 the session id)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[field]) == value and fields[0] != "Z":
                pids.append(int(entry))
    return pids


def session_processes(sid):
    """Pids of the live processes in session ``sid`` (a CLI started with start_new_session=True and its workers)."""
    return live_processes(3, sid)


def saved_now(folder, pattern):
    """How many files match ``pattern`` under ``folder`` now; 0 while a folder vanishes mid-glob (the CLI's write
    probe makes and removes <strategy>/seed<n> before training, and Python 3.11's glob raises on that)."""
    try:
        return len(list(folder.glob(pattern)))
    except FileNotFoundError:
        return 0


def interrupted_cli(tmp_path, flags, sig, to_group, after_saved):
    """Start the CLI in its own session, wait until ``after_saved`` runs are saved, send ``sig`` (to the
    whole process group, as a terminal's Ctrl-C does, or to the main process only); return what it did."""
    proc = subprocess.Popen([sys.executable, str(HERE / "maxher.py"), *flags, "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 600  # a hang guard, generous for a busy machine
    while saved_now(tmp_path, "*/*/seed*/summary.json") < after_saved or not saved_now(tmp_path, "*/plan.json"):
        assert proc.poll() is None and time.time() < deadline, "the run ended before it could be interrupted"
        time.sleep(0.05)
    time.sleep(1.0)  # well inside a run
    (os.killpg if to_group else os.kill)(proc.pid, sig)
    out, err = proc.communicate(timeout=600)
    time.sleep(0.2)
    return proc.returncode, out, err, session_processes(proc.pid)


def metrics(run_dir):
    """{run: its saved arrays, wall time aside} for every run of a run folder."""
    out = {}
    for npz in sorted(run_dir.glob("*/seed*/history.npz")):
        with np.load(npz) as data:
            out[str(npz.parent.relative_to(run_dir))] = {k: data[k] for k in data.files if k != "wall_time"}
    return out


def test_a_closed_terminal_sighup_saves_like_sigterm(tmp_path):
    """Catches SIGHUP (a closed terminal, sent to the whole group) killing the runs in progress without saving
    their finished episodes, where SIGTERM saves them."""
    flags = ["--dim", "1", "--strategy", "max", "--seeds", "4", "--episodes", "100", "--jobs", "2", "--quiet"]
    code, out, err, left = interrupted_cli(tmp_path, flags, signal.SIGHUP, to_group=True, after_saved=1)
    assert code == 128 + signal.SIGHUP and not left, (code, left, err)
    assert "maxher.py: stopped by SIGHUP: " in err and "--resume" in err and "Traceback" not in err
    (run,) = tmp_path.iterdir()
    saved = [json.loads(p.read_text()) for p in run.glob("max/seed*/summary.json")]
    assert any(not s["interrupted"] for s in saved) and any(s["interrupted"] for s in saved), saved


def test_ctrl_c_on_a_single_run_keeps_every_finished_episode(tmp_path):
    """Catches Ctrl-C losing every finished episode, leaving an empty folder, a traceback or a half-written file."""
    code, out, err, left = interrupted_cli(tmp_path, ["--dim", "2", "--episodes", "300", "--quiet"],
                                           signal.SIGINT, to_group=True, after_saved=0)
    assert code == 130 and not left
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("maxher.py: stopped by SIGINT: 0 of 1 runs finished and 1 saved up to the last "
                           "finished episode")
    (run,) = tmp_path.iterdir()
    summary = json.loads((run / "max" / "seed0" / "summary.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["episodes"] < 300
    assert len((run / "max" / "seed0" / "metrics.csv").read_text().splitlines()) == summary["episodes"] + 1
    assert not list(tmp_path.rglob(".tmp-*"))


@pytest.mark.parametrize("sig, to_group", [(signal.SIGINT, True), (signal.SIGTERM, False)])
def test_interrupted_sweep_saves_what_ran_leaves_no_worker_and_resumes_bit_for_bit(tmp_path, sig, to_group):
    """Catches a sweep that runs its queue after Ctrl-C, discards finished runs, leaves orphan workers on
    SIGTERM, or resumes into numbers that differ from an uninterrupted sweep."""
    flags = ["--dim", "2", "--strategy", "future", "--seeds", "4", "--episodes", "100", "--jobs", "2", "--quiet"]
    code, out, err, left = interrupted_cli(tmp_path / "cut", flags, sig, to_group, after_saved=1)
    assert code == 128 + sig and not left, (code, left)
    (run,) = (tmp_path / "cut").iterdir()
    assert f"maxher.py: stopped by {signal.Signals(sig).name}: " in err and f"--resume {run}" in err
    saved = [json.loads(p.read_text()) for p in run.glob("future/seed*/summary.json")]
    assert 1 <= sum(not s["interrupted"] for s in saved) < 4  # the finished runs, not the queue
    assert all(0 <= s["episodes"] < 100 for s in saved if s["interrupted"])  # 0: stopped in its first episode
    assert "interrupted" in (run / "summary.txt").read_text()
    resumed = run_cli("--resume", run, "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    whole = run_cli(*flags, "--out", tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr
    (reference,) = (tmp_path / "whole").iterdir()
    a, b = metrics(run), metrics(reference)
    assert sorted(a) == [f"future/seed{s}" for s in range(4)] and sorted(a) == sorted(b)
    for name in a:
        assert sorted(a[name]) == sorted(b[name])
        for key in a[name]:
            assert np.array_equal(a[name][key], b[name][key], equal_nan=True), (name, key)
    assert (run / "summary.txt").read_text() == (reference / "summary.txt").read_text()
    assert (run / "curves.png").is_file()


@pytest.mark.parametrize("damaged", [False, True])
def test_resume_goes_on_from_a_stopped_runs_checkpoint_bit_for_bit(damaged, tmp_path):
    """Catches --resume training a stopped run from scratch although it has a checkpoint, a resumed run whose numbers
    differ from a run never stopped, a checkpoint left behind once the run is whole, and --resume forgetting the
    sweep's --checkpoint-every (plan.json keeps it).  A checkpoint cut short (``damaged``) is said in one line and
    the run trained from the start, to the same numbers; before, the run failed, and so did every --resume."""
    flags = ["--dim", "1", "--strategy", "max", "--episodes", "60", "--checkpoint-every", "5", "--no-plot"]
    proc = subprocess.Popen([sys.executable, str(HERE / "maxher.py"), *flags, "--out", str(tmp_path / "cut")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 600
    while not list((tmp_path / "cut").glob("*/max/seed0/checkpoint.pkl")):
        assert proc.poll() is None and time.time() < deadline, "the run ended before its first checkpoint"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGTERM)
    proc.communicate(timeout=600)
    assert proc.returncode == 128 + signal.SIGTERM
    (run,) = (tmp_path / "cut").iterdir()
    assert (run / "max" / "seed0" / "checkpoint.pkl").is_file()
    assert json.loads((run / "plan.json").read_text())["checkpoint_every"] == 5
    if damaged:
        checkpoint = run / "max" / "seed0" / "checkpoint.pkl"
        checkpoint.write_bytes(checkpoint.read_bytes()[:200])
    resumed = run_cli("--resume", run)
    assert resumed.returncode == 0, resumed.stderr
    if damaged:
        assert re.search(r"max seed 0: its checkpoint is damaged \(.*\): training it from the start", resumed.stderr), \
            resumed.stderr
    else:
        after = re.search(r"going on from its checkpoint, after episode (\d+)", resumed.stderr)
        assert after and int(after.group(1)) % 5 == 0, resumed.stderr
    assert not (run / "max" / "seed0" / "checkpoint.pkl").exists()
    assert run_cli(*flags, "--out", tmp_path / "whole").returncode == 0
    (reference,) = (tmp_path / "whole").iterdir()
    a, b = metrics(run), metrics(reference)
    assert sorted(a) == sorted(b) == ["max/seed0"]
    for key in a["max/seed0"]:
        assert np.array_equal(a["max/seed0"][key], b["max/seed0"][key], equal_nan=True), key


def test_resume_of_a_finished_sweep_trains_nothing(tmp_path, capsys):
    """Catches --resume retraining runs that were already complete."""
    assert cli.main(["--seeds", "2", "--episodes", "2", "--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    (run,) = tmp_path.iterdir()
    before = {p: p.stat().st_mtime_ns for p in run.glob("*/seed*/history.npz")}
    assert cli.main(["--resume", str(run), "--quiet", "--no-plot"]) == 0
    assert {p: p.stat().st_mtime_ns for p in run.glob("*/seed*/history.npz")} == before


@pytest.mark.parametrize("make, fragment", [
    (lambda p: p.write_text("x"), "it is a file, not a folder"),
    (lambda p: p.symlink_to(p), "it is a symbolic link that loops or leads nowhere"),
    (lambda p: p.symlink_to("/dev/null"), "it is a device, not a folder"),
])
def test_out_that_is_not_a_folder_says_what_it_is(tmp_path, capsys, make, fragment):
    """Catches a file, a device or a looping link as --out reported as "File exists", which names no problem."""
    out = tmp_path / "out"
    make(out)
    with pytest.raises(SystemExit, match="^2$"):
        cli.main(["--episodes", "1", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err


@pytest.mark.parametrize("tamper, fragment", [
    (("critic.npz", "norm0_sum", lambda v: v * np.nan), "critic.npz holds values that are not finite numbers in norm0_sum"),
    (("actor.npz", "norm1_count", lambda v: -v), "holds the count -"),
    (("actor.npz", "W1", lambda v: v + np.inf), "actor.npz holds values that are not finite numbers in W1"),
    (("actor.npz", "norm0_sum", lambda v: v + 1.0), "actor.npz (norm0_sum) and critic.npz (norm0_sum) hold different "
                                                    "input statistics"),
])
def test_eval_refuses_a_parameter_file_that_is_not_finite_or_disagrees(tmp_path, capsys, tamper, fragment):
    """Catches a tampered parameter file evaluated anyway: a NaN in the normaliser (success 0.00 and exit 0), a
    negative count the critic's file then overrode, weights set to inf."""
    assert cli.main(["--episodes", "2", "--normalise", "--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    (leaf,) = tmp_path.glob("*/max/seed0")
    name, key, change = tamper
    with np.load(leaf / name) as data:
        arrays = {k: data[k] for k in data.files}
    arrays[key] = change(arrays[key])
    np.savez(leaf / name, **arrays)
    capsys.readouterr()
    with pytest.raises(SystemExit, match="^2$"):
        cli.main(["--eval", str(leaf), "--no-plot"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err


def test_eval_of_a_config_that_is_not_json_names_the_file(trained_run, tmp_path, capsys):
    """Catches a corrupt config.json reported with the parser's position but not the file's name."""
    import shutil

    run = shutil.copytree(trained_run, tmp_path / "run")
    (run / "config.json").write_text("{not json")
    with pytest.raises(SystemExit, match="^2$"):
        cli.main(["--eval", str(run)])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{run / 'config.json'} is not JSON (" in err[0], err


def test_resume_refuses_a_plan_that_lists_a_run_twice(tmp_path, capsys):
    """Catches --resume of a plan with a duplicated entry, whose run was then averaged in twice (4 runs from 3)."""
    assert cli.main(["--seeds", "2", "--episodes", "2", "--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    (run,) = tmp_path.iterdir()
    plan = json.loads((run / "plan.json").read_text())
    plan["configs"].append(plan["configs"][0])
    (run / "plan.json").write_text(json.dumps(plan))
    capsys.readouterr()
    with pytest.raises(SystemExit, match="^2$"):
        cli.main(["--resume", str(run), "--quiet", "--no-plot"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lists max seed 0 more than once" in err[0], err


def test_collapse_report_reads_a_run_folder(trained_run):
    """Catches the 1D collapse analysis breaking on a real run folder, or a remedy that is not a valid Config."""
    from studies import groundtruth

    text = groundtruth.collapse_report(str(trained_run.parent.parent))
    lines = text.splitlines()
    assert lines[0].startswith("strategy") and lines[1].split()[:2] == ["max", "0"]
    for change in groundtruth.REMEDIES.values():
        Config(dim=1, **change)


def test_paper_preset_runs_the_printed_algorithm(tmp_path):
    """Catches --preset paper that does not apply the printed choices, or overrides a flag given explicitly."""
    assert cli.main(["--preset", "paper", "--eps-schedule", "step", "--episodes", "2", "--out", str(tmp_path),
                        "--quiet", "--no-plot"]) == 0
    (run,) = tmp_path.iterdir()
    cfg = json.loads((run / "max" / "seed0" / "config.json").read_text())
    assert cfg["eps_schedule"] == "step"  # given explicitly: it wins
    assert all(cfg[k] == v for k, v in maxher.PAPER.items() if k != "eps_schedule")
    agent = Agent(1, 1, 1, Config(hidden=3).resolved(), np.random.default_rng(0))
    batch = Batch(np.zeros((4, 1)), np.zeros((4, 1)), np.full(4, 100.0), np.zeros((4, 1)), np.zeros((4, 1)), np.ones(4))
    with_done = bellman_target(agent, batch.r, batch.o2, batch.g, batch.done, 0.5, (-np.inf, np.inf))
    assert np.array_equal(with_done, batch.r)  # terminal: no bootstrap
    printed = dataclasses.replace(Config(hidden=3), terminal_in_target=False, printed_target_update=True).resolved()
    before = agent.critic.params.flat.copy()
    maxher.optimise(agent, batch, printed, (-np.inf, np.inf))
    assert np.array_equal(agent.critic_targ.params.flat, agent.critic.params.flat)  # erratum 1 as printed
    assert not np.array_equal(agent.critic.params.flat, before)


def test_missing_extras_are_one_line_saying_what_to_install():
    """Catches `--env PointMaze_UMaze-v3` without Gymnasium-Robotics ending in an ImportError traceback."""
    code = ("import sys; sys.modules['gymnasium_robotics'] = None; sys.argv[0] = 'maxher.py'; from tooling import cli; "
            "sys.exit(cli.main(['--env', 'PointMaze_UMaze-v3', '--episodes', '1']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=HERE)
    assert_one_line_error(proc, "env PointMaze_UMaze-v3 needs the optional extras: pip install -r requirements-extra.txt")
    assert (HERE / "requirements-extra.txt").read_text().count("==") == 4  # gymnasium, -robotics, mujoco, distributed pinned


# -- Reliability: dead workers, folders that do not match their plan, locks, signals to one worker ----------
def workers_of(pid):
    """Pids of the live child processes of ``pid``."""
    return live_processes(1, pid)


def started_sweep(tmp_path, flags, workers=2):
    """A CLI sweep in its own session, once ``workers`` workers run and plan.json is written."""
    proc = subprocess.Popen([sys.executable, str(HERE / "maxher.py"), *flags, "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 600  # a hang guard, generous for a busy machine
    while len(workers_of(proc.pid)) < workers or not list(tmp_path.glob("*/plan.json")):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.05)
    return proc


def test_a_killed_worker_is_a_failed_run_the_others_finish_and_resume_reruns_it(tmp_path):
    """Catches a worker killed by the OOM killer (SIGKILL) hanging the whole command, losing the finished runs,
    or ending with status 0; and --resume not rerunning the lost run."""
    flags = ["--dim", "1", "--strategy", "future", "--seeds", "4", "--episodes", "40", "--jobs", "2", "--quiet",
             "--no-plot"]
    proc = started_sweep(tmp_path, flags)
    time.sleep(0.5)
    victim = workers_of(proc.pid)[0]
    os.kill(victim, signal.SIGKILL)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 1, err
    assert "Traceback" not in err
    assert "failed: its worker was killed by SIGKILL; nothing of it was saved" in err
    assert "1 of 4 runs failed; to run them again: python maxher.py --resume" in err
    (run,) = tmp_path.iterdir()
    assert len(list(run.glob("future/seed*/summary.json"))) == 3  # the other three finished and were saved
    assert not session_processes(proc.pid)
    resumed = run_cli("--resume", run, "--quiet", "--no-plot")
    assert resumed.returncode == 0, resumed.stderr
    assert len(list(run.glob("future/seed*/summary.json"))) == 4


def test_a_stop_reaches_every_queued_run_at_once(tmp_path):
    """Catches a stop that lets queued runs start afterwards (the executor had handed them out already) or that
    waits for the running runs to end: after SIGTERM, no run that had not started may start."""
    flags = ["--dim", "2", "--strategy", "future", "--seeds", "3", "--episodes", "300", "--jobs", "2", "--quiet"]
    proc = started_sweep(tmp_path, flags)
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 143, err
    (run,) = tmp_path.iterdir()
    assert not (run / "future" / "seed2").exists()  # queued at the signal: never started
    assert all(json.loads(p.read_text())["interrupted"] for p in run.glob("future/seed*/summary.json"))
    assert not session_processes(proc.pid)


def test_sigterm_to_one_worker_is_a_run_cut_short_and_a_non_zero_status(tmp_path):
    """Catches a sweep that exits 0 and averages a run truncated by a signal to its worker as if it were whole."""
    flags = ["--dim", "2", "--strategy", "future", "--seeds", "2", "--episodes", "300", "--jobs", "2", "--quiet",
             "--no-plot"]
    proc = started_sweep(tmp_path, flags)
    time.sleep(1.0)
    os.kill(workers_of(proc.pid)[0], signal.SIGTERM)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 1, err
    assert "1 of 2 runs were stopped by a signal to their worker and end early" in err
    assert "1 interrupted" in out


@pytest.fixture
def small_sweep(tmp_path):
    """A finished sweep of 3 short 1D runs: (its folder, the command that made it)."""
    flags = ["--seeds", "3", "--episodes", "3", "--quiet", "--no-plot", "--out", tmp_path / "base"]
    assert run_cli(*flags).returncode == 0
    (run,) = (tmp_path / "base").iterdir()
    return run, flags


def reran(proc):
    """The runs a --resume trained again, from its one line each."""
    return [line for line in proc.stderr.splitlines() if line.endswith("training it again")]


@pytest.mark.parametrize("damage, why", [
    ("plan 5 episodes", "its config.json has episodes = 3, the plan 5"),
    ("config strategy", "its config.json has strategy = 'future', the plan 'max'"),
    ("config gamma", "its config.json has gamma = 0.5, the plan 0.98"),
    ("config extra field", "its config.json has zeta = 1, the plan '(absent)'"),
    ("delete metrics.csv", "metrics.csv is missing"),
    ("delete actor.npz", "actor.npz is missing"),
    ("truncate history.npz", "cannot be read"),
    ("truncate critic.npz", "critic.npz is not a readable .npz parameter file"),
])
def test_resume_verifies_every_finished_run_against_the_plan_and_reruns_what_does_not_match(small_sweep, damage,
                                                                                            why):
    """Catches --resume keeping a run whose files are missing, unreadable or of another config than plan.json's
    (it exited 0 with a wrong table), or failing on them with a traceback."""
    run, flags = small_sweep
    leaf = run / "max" / "seed1"
    if damage == "plan 5 episodes":
        plan = json.loads((run / "plan.json").read_text())
        for c in plan["configs"]:
            c["episodes"] = 5
        (run / "plan.json").write_text(json.dumps(plan))
    elif damage.startswith("config"):
        cfg = json.loads((leaf / "config.json").read_text())
        cfg.update({"config strategy": {"strategy": "future"}, "config gamma": {"gamma": 0.5},
                    "config extra field": {"zeta": 1}}[damage])
        (leaf / "config.json").write_text(json.dumps(cfg))
    elif damage.startswith("delete"):
        (leaf / damage.split()[1]).unlink()
    else:
        name = damage.split()[1]
        (leaf / name).write_bytes((leaf / name).read_bytes()[:100])
    proc = run_cli("--resume", run, "--quiet", "--no-plot")
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    expected = 3 if damage == "plan 5 episodes" else 1
    assert len(reran(proc)) == expected and all(why in line for line in reran(proc)), proc.stderr
    for seed in range(3):
        hist = runs.load_history(run / "max" / f"seed{seed}")
        assert len(hist["episode"]) == (5 if damage == "plan 5 episodes" else 3)
        assert hist["config"]["strategy"] == "max" and hist["config"]["gamma"] == 0.98
    again = run_cli("--resume", run, "--quiet", "--no-plot")  # now whole: nothing to train
    assert again.returncode == 0 and not reran(again)


@pytest.mark.parametrize("edit, fragment", [
    ({"buffer_size": 10 ** 11}, "of memory"),
    ({"env": "CartPole-v1"}, "CartPole-v1"),
    ({"buffer_size": 1e11}, "buffer_size must be an integer"),
])
def test_resume_makes_the_checks_a_new_sweep_makes(small_sweep, edit, fragment):
    """Catches --resume skipping the memory and env checks of a new sweep (a raw ValueError or MissingExtra)."""
    run, _ = small_sweep
    plan = json.loads((run / "plan.json").read_text())
    plan["configs"][2].update(edit)
    (run / "max" / "seed2" / "summary.json").unlink()  # one run left to do
    (run / "plan.json").write_text(json.dumps(plan))
    assert_one_line_error(run_cli("--resume", run), fragment)


def test_resume_of_a_plan_with_no_runs_or_a_folder_in_use_is_one_line(small_sweep):
    """Catches an empty plan exiting 0, and two commands on one run folder at once (one overwrote the other's
    finished run with an interrupted copy)."""
    import fcntl

    run, _ = small_sweep
    with open(run / ".lock", "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        assert_one_line_error(run_cli("--resume", run), "is in use by another maxher.py command")
    plan = json.loads((run / "plan.json").read_text())
    (run / "plan.json").write_text(json.dumps({**plan, "configs": []}))
    assert_one_line_error(run_cli("--resume", run), "lists no runs")


def test_an_unwritable_run_folder_is_one_line_before_any_training(small_sweep):
    """Catches a run folder that cannot be written being found out only after the whole run has trained, and
    then named by a temporary file's name."""
    run, _ = small_sweep
    leaf = run / "max" / "seed1"
    for f in leaf.iterdir():
        f.unlink()
    leaf.rmdir()
    leaf.write_text("not a folder")
    proc = run_cli("--resume", run)
    assert_one_line_error(proc, f"cannot write the run's files into {leaf}")
    assert ".tmp-" not in proc.stderr


def test_memory_check_honours_the_address_space_limit(tmp_path):
    """Catches `ulimit -v` being ignored: a buffer that fits in the machine's memory but not under RLIMIT_AS
    must be refused up front, not die of MemoryError with a traceback."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (4 * 10 ** 9, resource.RLIM_INFINITY))

    proc = subprocess.run([sys.executable, str(HERE / "maxher.py"), "--buffer-size", "100000000", "--out", tmp_path],
                          capture_output=True, text=True, timeout=120, preexec_fn=limit)
    assert_one_line_error(proc, "of memory")


def test_eval_estimates_the_episodes_it_records(trained_run):
    """Catches --eval's estimate leaving out the paths it records (6.4 MB estimated, 74 MB used)."""
    parts = {"recorded evaluation episodes": checks.recorded_paths(20, 200_000, 1)}
    assert sum(parts.values()) > 74 * 2 ** 20
    assert checks.memory_estimate(Config(ground_truth=True), (1, 1, 1), 100)["evaluation envs"] > \
        checks.memory_estimate(Config(), (1, 1, 1), 100)["evaluation envs"]


def test_summaries_are_strict_json(tmp_path):
    """Catches NaN in summary.json (--n-eval 0), which strict JSON readers reject."""
    assert cli.main(["--episodes", "2", "--n-eval", "0", "--out", str(tmp_path), "--quiet", "--no-plot"]) == 0
    for path in tmp_path.rglob("*.json"):
        json.loads(path.read_text(), parse_constant=lambda name: pytest.fail(f"{path} holds {name}"))


def test_a_collapsed_run_and_a_finitely_diverged_one_say_so(tmp_path, capsys):
    """Catches the default 1D Max HER run (seed 0: 0.9 reached, final 0.29) printing its table like any other,
    and the printed algorithm's critic (|Q| near 1e7, loss near 1e12, finite) passing as a run that learned nothing."""
    assert cli.main(["--dim", "1", "--strategy", "max", "--out", str(tmp_path / "a"), "--quiet", "--no-plot"]) == 0
    err = capsys.readouterr().err  # a completed run that learned poorly is a result: a warning, and exit 0
    assert "warning: max seed 0 collapsed: it reached 0.9 evaluation success at episode" in err and "ended at 0.29" in err
    assert "Why 1D runs collapse" in err
    (folder,) = (tmp_path / "a").iterdir()
    assert cli.main(["--resume", str(folder), "--strict", "--quiet", "--no-plot"]) == 1  # --strict: a CI gate
    assert "warning: max seed 0 collapsed" in capsys.readouterr().err
    (leaf,) = (tmp_path / "a").glob("*/max/seed0")
    assert json.loads((leaf / "summary.json").read_text())["collapsed"]
    hist = maxher.train(Config(dim=2, seed=5000, episodes=40, n_eval=1, **maxher.PAPER))
    assert "the critic diverged though its numbers stay finite" in hist["diverged"]
    assert len(hist["episode"]) == 40  # marked, not stopped: the study's numbers keep their length


def test_ctrl_c_while_the_imports_run_is_one_line_and_130(tmp_path):
    """Catches Ctrl-C in the first few tenths of a second (NumPy loading) ending in a KeyboardInterrupt traceback
    and status 1: the signal is sent as soon as NumPy's core is mapped into the process, before any training."""
    proc = subprocess.Popen([sys.executable, str(HERE / "maxher.py"), "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while proc.poll() is None and time.time() < deadline:
        with contextlib.suppress(OSError), open(f"/proc/{proc.pid}/maps") as f:
            if "_multiarray_umath" in f.read():
                break
        time.sleep(0.002)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines() == ["maxher.py: interrupted before any run started"]


def test_run_many_with_a_strategy_registered_here_works_under_spawn(monkeypatch):
    """Catches exercise 9 (a strategy registered in the notebook, then run_many(jobs=2)) depending on the fork start
    method: under spawn (macOS, Windows, Linux from Python 3.14) the workers would not know the strategy."""
    spawn = runs.multiprocessing.get_context("spawn")
    monkeypatch.setattr(runs.multiprocessing, "get_context", lambda: spawn)
    STRATEGIES["window-test"] = maxher.Strategy(maxher.relabel_episode, goals=lambda k: k, uses_k=True)
    try:
        configs = [Config(strategy="window-test", episodes=2, n_eval=1, seed=s) for s in (0, 1)]
        hists = run_many(configs, jobs=2)
        alone = [maxher.train(c) for c in configs]
    finally:
        STRATEGIES.pop("window-test")
    assert [h["config"]["seed"] for h in hists] == [0, 1]
    for h, a in zip(hists, alone):
        assert np.array_equal(h["eval_success"], a["eval_success"]) and np.array_equal(h["critic_loss"], a["critic_loss"],
                                                                                         equal_nan=True)
    built_in = run_many([Config(strategy="future", episodes=1, n_eval=0, seed=s) for s in (0, 1)], jobs=2)
    assert len(built_in) == 2  # the registry's own strategies still go to spawned workers


def test_palette_png_is_the_same_picture_in_a_fraction_of_the_bytes():
    """Catches the notebook's figure formatter writing something that is not a PNG of the figure, or no smaller."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    fig, ax = plt.subplots(figsize=(6, 4))
    for k in range(5):
        ax.plot(np.sin(np.linspace(0, 10, 300) + k), color=maxher.COLOURS[list(maxher.COLOURS)[k]], label=str(k))
        ax.fill_between(np.arange(300), -0.1 * k, 0.1 * k, alpha=0.2)
    ax.legend()
    small = plots.palette_png(fig, dpi=72)
    full = io.BytesIO()
    fig.savefig(full, format="png", dpi=72, bbox_inches="tight")
    plt.close(fig)
    a, b = Image.open(io.BytesIO(small)), Image.open(io.BytesIO(full.getvalue())).convert("RGB")
    assert a.mode == "P" and a.size == b.size and len(small) < 0.7 * len(full.getvalue())
    diff = np.abs(np.asarray(a.convert("RGB"), dtype=float) - np.asarray(b, dtype=float))
    assert diff.mean() < 2.0  # the same picture, to within the palette's rounding


@pytest.mark.parametrize("jobs", [1, 2], ids=["in this process", "in two workers"])
def test_a_sweep_logs_each_runs_progress_every_tenth_of_its_episodes(jobs, tmp_path):
    """Catches a sweep of several runs that logs nothing but "runs saved" until a run ends (hours for FetchPush),
    in this process or from run_many's workers, and --quiet that does not silence it: two 1D seeds of 10 episodes,
    stderr to a pipe (a log, not a terminal): a line after each episode of each run, ten a run."""
    proc = run_cli("--dim", 1, "--strategy", "future", "--seeds", 2, "--episodes", 10, "--jobs", jobs, "--no-plot",
                   "--out", tmp_path / "a")
    assert proc.returncode == 0, proc.stderr
    for seed in (0, 1):
        got = re.findall(rf"1D future seed {seed}: episode (\d+)/10  eval success", proc.stderr)
        assert got == [str(m) for m in range(1, 11)], proc.stderr
    quiet = run_cli("--dim", 1, "--strategy", "future", "--seeds", 2, "--episodes", 10, "--jobs", jobs, "--no-plot",
                    "--quiet", "--out", tmp_path / "b")
    assert quiet.returncode == 0 and "episode" not in quiet.stderr, quiet.stderr
