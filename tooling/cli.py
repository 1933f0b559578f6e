"""The command line of maxher.py: flags generated from RunConfig (tooling/config.py), run folders, --eval, --resume.

    python maxher.py --dim 1 --strategy max            one run, saved under runs/
    python maxher.py --dim 2 --strategy all --seeds 10 a sweep, in parallel
    python maxher.py --resume RUN_DIR                  finish an interrupted sweep
    python maxher.py --eval RUN_DIR                    a trained agent, noise-free

Every mistake is one line, ``maxher.py: error: ...``, and exit status 2 (docs/reference.md).
"""

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import sys
import time

import numpy as np

from maxher import (PAPER, STRATEGIES, Parser, by_strategy, config_flags, count_type, plot_curves, policy,
                    save_figure, summary_table, workers_for)
from nets import atomic_write_text
from tooling import Stopped, cluster, gymgoal, json_text, variants
from tooling.config import OFF_AT_ZERO, RunConfig, task_help
from tooling.recipe import agent_of
from tooling.checks import (check_env, check_memory, episode_limit, history_bytes, make_env,
                            memory_estimate, recorded_paths)
from tooling.plots import plot_trajectories, task_label
from tooling.runs import (CHECKPOINT, checkpoint_in, load_saved, mismatch, run_folder, run_many, save_run, stop_on_signals,
                          summarize, train_reporting)


class UsageError(Exception):
    """A mistake on the command line, or a file that cannot be read or written: one line, exit status 2."""


def build_parser():
    """Flags: one per RunConfig field (generated from it), plus how to run and report."""
    p = Parser(prog="maxher.py", description="DDPG + HER with Max HER goal selection on the paper's "
               "1D and 2D point-robot tasks, or on a Gymnasium goal env such as PointMaze (--env).",
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    config_flags(p, RunConfig, task_help(), OFF_AT_ZERO)
    p.add_argument("--preset", choices=["paper"], help="the paper's algorithm as printed: " + ", ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in PAPER.items()) + " (flags given explicitly still win)")
    p.add_argument("--seeds", type=count_type(1), default=1, help="repeat over seeds seed, seed+1, ...")
    p.add_argument("--jobs", type=count_type(1), default=os.cpu_count() or 1,
                   help="worker processes for several runs (never more than the runs or the cores)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the sweep's runs on the Dask scheduler at ADDRESS "
                   "(tcp://host:8786), or on a LocalCluster of --jobs workers if ADDRESS is 'local' (optional extra)")
    p.add_argument("--out", default="runs", help="folder in which the run folder is made")
    p.add_argument("--no-plot", action="store_true", help="write no PNG")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--strict", action="store_true", help="exit 1 when a run collapsed or diverged, not only when "
                   "one could not complete (a CI gate)")
    p.add_argument("--eval", metavar="RUN_DIR", help="evaluate a trained run instead of training")
    p.add_argument("--eval-episodes", type=count_type(1), default=20, help="episodes for --eval")
    p.add_argument("--checkpoint-every", type=count_type(0), default=50, metavar="N",
                   help="save each unfinished run every N episodes, so that --resume goes on from there, bit for bit "
                        "(0: none; default 50; --resume keeps the sweep's own N unless given)")
    p.add_argument("--resume", metavar="RUN_DIR", help="finish an interrupted sweep, skipping its finished runs")
    return p


UNSET = object()  # the value of a flag that was not given, while parsing


def parse_flags(parser, argv):
    """(args, the set of flags given explicitly): argparse fills defaults only where a name is missing."""
    blank = argparse.Namespace(**{a.dest: UNSET for a in parser._actions if a.dest != "help"})
    args = parser.parse_args(argv, namespace=blank)
    given = {dest for dest, value in vars(args).items() if value is not UNSET}
    for a in parser._actions:
        if getattr(args, a.dest, None) is UNSET:
            setattr(args, a.dest, a.default)
    return args, given


def flag(dest):
    return "--" + dest.replace("_", "-")


def check_modes(args, given):
    """UsageError for a flag that does nothing in the chosen mode (train, --eval or --resume)."""
    if args.eval and args.resume:
        raise UsageError("--eval and --resume are two different modes: give one")
    if args.eval:
        idle = sorted(given - {"eval", "eval_episodes", "seed", "no_plot", "quiet"})
        if idle:
            raise UsageError(f"{flag(idle[0])} does nothing with --eval, which uses the saved run's own config")
    elif args.resume:
        idle = sorted(given - {"resume", "jobs", "dask", "no_plot", "quiet", "strict", "checkpoint_every"})
        if idle:
            raise UsageError(f"{flag(idle[0])} does nothing with --resume, which uses the sweep's saved plan")
    else:
        strategies = list(STRATEGIES) if args.strategy == "all" else [args.strategy]
        point_only = ("dim", "dt", "tolerance", "snapshot_every", "ground_truth")  # the paper's task, its Q landscapes, Q*
        if args.env != "point" and given & set(point_only):
            raise UsageError(f"{flag(sorted(given & set(point_only))[0])} does nothing with --env {args.env}, "
                             "which has its own dynamics and goal radius")
        if "continuing" in given and not gymgoal.is_maze(args.env):
            where = "the paper's tasks" if args.env == "point" else f"--env {args.env}"
            raise UsageError(f"{flag('continuing')} does nothing with {where} (only maze envs have it)")
        if "eval_episodes" in given:
            raise UsageError("--eval-episodes does nothing without --eval")
        uses_k = [name for name, s in STRATEGIES.items() if s.uses_k]
        uses_alpha = list(variants.USES_ALPHA)
        if "k" in given and not set(strategies) & set(uses_k):
            raise UsageError(f"--k does nothing with --strategy {args.strategy} (only {', '.join(uses_k)} use it)")
        if "alpha" in given and not set(strategies) & set(uses_alpha):
            raise UsageError(f"--alpha does nothing with --strategy {args.strategy} (only {', '.join(uses_alpha)} "
                             "uses it)")


def new_run_folder(out, name):
    """``out/name``, or ``out/name-2``, ... if that exists."""
    try:
        os.makedirs(out, exist_ok=True)
        path, i = os.path.join(out, name), 1
        while True:
            try:
                os.mkdir(path)
                return path
            except FileExistsError:
                i += 1
                path = os.path.join(out, f"{name}-{i}")
    except OSError as err:
        raise UsageError(f"--out {out}: cannot make a run folder there ({folder_problem(out, err)})") from None


def folder_problem(path, err):
    """What is wrong with ``path`` as a folder, in a few words: the real problem behind an OSError such as
    makedirs' "File exists" for a file, a device or a symbolic link that loops or leads nowhere."""
    if os.path.islink(path) and not os.path.exists(path):
        return "it is a symbolic link that loops or leads nowhere"
    if os.path.exists(path) and not os.path.isdir(path):
        return f"it is {'a device' if not os.path.isfile(path) else 'a file'}, not a folder"
    return err.strerror or str(err)


def plan_sweep(args, given):
    """The configs a training command asks for, checked (values, env, memory) before any is built."""
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(RunConfig)}
    if args.preset == "paper":
        fields.update({k: v for k, v in PAPER.items() if k not in given})
    strategies = list(STRATEGIES) if args.strategy == "all" else [args.strategy]
    try:
        firsts = [RunConfig(**{**fields, "strategy": s}) for s in strategies]
    except ValueError as err:
        raise UsageError(str(err)) from None
    if "norm_clip" in given and not firsts[0].resolved().normalise:
        raise UsageError("--norm-clip does nothing without --normalise (the inputs are not normalised)")
    dims = check_sweep(firsts, len(firsts) * args.seeds, args.jobs)  # before a list of a billion configs is made
    return [dataclasses.replace(c, seed=args.seed + i) for c in firsts for i in range(args.seeds)], dims


def task_of(cfg):
    """What decides a run's env and so its networks' shapes."""
    return cfg.env, cfg.dim


def env_fields(cfg):
    """The fields of a config that make_env reads: configs alike in them build the same env."""
    cfg = cfg.resolved()
    return cfg.env, cfg.dim, cfg.dt, cfg.max_steps, cfg.tolerance, cfg.continuing


def check_sweep(configs, n_runs, jobs):
    """UsageError unless a sweep of ``n_runs`` runs of the ``configs``' kinds can start: each of their envs
    builds and keeps Gymnasium's goal-env contract, and the runs fit in memory, as many at once as there are
    workers.  Returns {task_of(config): (obs_dim, act_dim, goal_dim)}."""
    dims, limits, largest = {}, {}, {}
    try:
        for cfg in configs:
            made = env_fields(cfg)
            if made not in limits:
                env = make_env(cfg)  # for a Gymnasium env: are the extras installed, is the id known
                try:
                    dims[task_of(cfg)], limits[made] = check_env(env), episode_limit(env, cfg)
                except ValueError as err:  # name the env whose contract is broken
                    raise ValueError(str(err) if cfg.env == "point" else f"env {cfg.env!r}: {err}") from None
            parts = memory_estimate(cfg, dims[task_of(cfg)], limits[made])
            largest = max(largest, parts, key=lambda p: sum(p.values()))
        check_memory(largest, copies=workers_for(jobs, n_runs), extra=n_runs * history_bytes(configs[0]))
    except ValueError as err:
        raise UsageError(str(err)) from None
    return dims


def load_plan(folder, prefix=None):
    """--resume: the configs that a sweep's plan.json lists (at least one, each a valid RunConfig); a UsageError
    begins with ``prefix`` (default: --resume FOLDER)."""
    prefix = prefix or f"--resume {folder}"
    path = os.path.join(folder, "plan.json")
    try:
        with open(path) as f:
            plan = json.load(f)
        configs = [RunConfig(**c) for c in plan["configs"]]
    except FileNotFoundError:
        raise UsageError(f"{prefix}: no plan.json there (not a run folder of maxher.py)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UsageError(f"{prefix}: {path} is not a readable plan ({err})") from None
    if not configs:
        raise UsageError(f"{prefix}: {path} lists no runs")
    seen = set()
    for cfg in configs:  # each run has one folder, <strategy>/seed<n>: a second entry would be averaged in twice
        if (cfg.strategy, cfg.seed) in seen:
            raise UsageError(f"{prefix}: {path} lists {run_name(cfg)} more than once (an edited plan?)")
        seen.add((cfg.strategy, cfg.seed))
    return plan, configs


@contextlib.contextmanager
def locked(folder):
    """Within the block, hold an exclusive lock on a run folder: a second command on it is a UsageError.

    The lock (flock on ``folder/.lock``) goes with the process however it ends, and is shared with
    the workers it starts, which die with it."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    try:
        fd = os.open(os.path.join(folder, ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise UsageError(f"{folder}: cannot lock it ({err.strerror or err})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UsageError(f"{folder} is in use by another maxher.py command: wait for it to end, "
                             "or stop it") from None
        yield
    finally:
        os.close(fd)


def probe_writable(folder):
    """UsageError now, before any training, if a run's files cannot be written into ``folder`` (which is left
    as it was: a folder made for the probe is removed again)."""
    made = not os.path.exists(folder)
    try:
        os.makedirs(folder, exist_ok=True)
        atomic_write_text(os.path.join(folder, ".probe"), "")
        os.unlink(os.path.join(folder, ".probe"))
    except OSError as err:
        raise UsageError(f"cannot write the run's files into {folder}: {err.strerror or err}") from None
    if made:
        with contextlib.suppress(OSError):
            os.removedirs(folder)  # and its parents while they are empty: never the run folder, which has plan.json


def find_trained_run(folder):
    """The folder holding actor.npz and config.json: ``folder`` itself or its only run."""
    if all(os.path.isfile(os.path.join(folder, name)) for name in ("config.json", "actor.npz")):
        return folder
    leaves = sorted(os.path.dirname(os.path.join(root, "config.json")) for root, _, files in
                    os.walk(folder) if "config.json" in files and "actor.npz" in files)
    if len(leaves) == 1:
        return leaves[0]
    if not leaves:
        raise FileNotFoundError(f"{folder} holds no trained run (no config.json with actor.npz)")
    raise FileNotFoundError(f"{folder} holds {len(leaves)} runs; pass one of them, e.g. {leaves[0]}")


def evaluate_run(folder, episodes, seed):
    """--eval: load a run's actor and critic, run noise-free episodes, plot them."""
    folder = find_trained_run(folder)
    path = os.path.join(folder, "config.json")
    with open(path) as f:
        try:
            cfg = RunConfig(**json.load(f)).resolved()
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not JSON ({err})") from None
    env = make_env(cfg)
    dims = check_env(env)  # (obs_dim, act_dim, goal_dim)
    check_memory({"recorded evaluation episodes": recorded_paths(episodes, episode_limit(env, cfg), dims[2])})
    agent = agent_of(cfg, dims, np.random.default_rng(0))
    agent.actor.load(os.path.join(folder, "actor.npz"))
    from_actor = {k: v.copy() for k, v in (agent.actor.inputs.state() if cfg.normalise else {}).items()}
    agent.critic.load(os.path.join(folder, "critic.npz"))  # the same RunningNorms: they must hold what the actor's did
    from_critic = agent.critic.inputs.state() if cfg.normalise else {}
    for (a, x), (c, y) in zip(from_actor.items(), from_critic.items()):  # (s, g) of the actor, (s, a, g) of the critic
        if not np.array_equal(x, y):
            raise ValueError(f"actor.npz ({a}) and critic.npz ({c}) hold different input statistics, though both are "
                             "saved from the one normaliser the agent has")
    seeds = np.random.default_rng(seed).integers(2 ** 63, size=episodes)
    act = lambda o, g: policy(agent.actor, o, g)[0]  # noqa: E731
    result = gymgoal.rollouts(act, [make_env(cfg) for _ in range(episodes)], seeds, record=True)
    result["walls"] = env.walls() if hasattr(env, "walls") else None
    return folder, cfg, result


def eval_main(args):
    """--eval RUN_DIR: a trained agent's success rate and return over noise-free episodes."""
    try:
        folder, cfg, result = evaluate_run(args.eval, args.eval_episodes, args.seed)
    except (OSError, ValueError, TypeError) as err:  # a missing, corrupt or mismatched file
        raise UsageError(f"--eval {args.eval}: {err}") from None
    print(f"{folder}: success rate {result['success'].mean():.2f} over {len(result['success'])} "
          f"noise-free episodes, average return {result['return'].mean():.1f}")
    if not args.no_plot:
        path = os.path.join(folder, "eval_trajectories.png")
        save_figure(plot_trajectories(result, cfg.dim if cfg.env == "point" else 2, result["walls"]), path)
        print(f"trajectories: {path}")
    return 0


def open_sweep(args, given, hold):
    """(folder, configs, dims) of a training command: a new run folder with its plan, or --resume's; locked
    for as long as the ExitStack ``hold`` lasts."""
    if args.resume:
        folder = args.resume
        if not os.path.isdir(folder):
            raise UsageError(f"--resume {folder}: no plan.json there (no such folder)")
        hold.enter_context(locked(folder))
        plan, configs = load_plan(folder)
        if "checkpoint_every" not in given:  # the interval the sweep was started with (older plans: the default)
            args.checkpoint_every = plan.get("checkpoint_every", args.checkpoint_every)
        return folder, configs, check_sweep(configs, len(configs), args.jobs)  # the same checks as a new sweep
    configs, dims = plan_sweep(args, given)
    task = task_label(configs[0]).lower().replace("/", "-")
    tag = f"{time.strftime('%Y%m%d-%H%M%S')}_{task}_{args.strategy}_seed{args.seed}"
    folder = new_run_folder(args.out, tag + (f"x{args.seeds}" if args.seeds > 1 else ""))
    hold.enter_context(locked(folder))
    plan = {"dim": args.dim, "env": args.env, "strategy": args.strategy, "checkpoint_every": args.checkpoint_every,
            "configs": [dataclasses.asdict(c) for c in configs]}
    atomic_write_text(os.path.join(folder, "plan.json"), json_text(plan))
    return folder, configs, dims


def run_name(cfg):
    """'max seed 2' for a Config or a history's config dict."""
    fields = cfg if isinstance(cfg, dict) else vars(cfg)
    return f"{fields['strategy']} seed {fields['seed']}"


def train_main(args, given):
    """Train what the flags ask for (or what --resume's plan lists), save as it goes, report."""
    with contextlib.ExitStack() as hold:
        remote = None
        if args.dask is not None:  # before any folder is made: a wrong address, or no distributed, leaves nothing
            try:
                if args.dask != "local":
                    cluster.parse_address(args.dask)  # its form first, before any import, lookup or connection
                cluster.distributed()
            except ValueError as err:
                raise UsageError(str(err)) from None
            if args.dask != "local":
                remote = on_cluster(hold, args.dask, 0)
        return train_locked(args, *open_sweep(args, given, hold), remote)


def on_cluster(stack, address, workers):
    """--dask: (executor, stop) of the cluster at ``address``, closed with ``stack``; UsageError if none."""
    try:
        return stack.enter_context(cluster.connect(address, workers))
    except ValueError as err:
        raise UsageError(str(err)) from None


def train_locked(args, folder, configs, dims, remote=None):
    """train_main's work, with the run folder locked; ``remote``: (executor, stop) of --dask ADDRESS."""
    todo = []
    for cfg in configs:  # --resume keeps a run only if it is whole and is the plan's; a new folder has none
        where = run_folder(folder, cfg.strategy, cfg.seed)
        why = mismatch(where, cfg, dims[task_of(cfg)]) if os.path.exists(os.path.join(where, "summary.json")) else "not run"
        if why:
            if why not in ("not run", "it was interrupted"):
                print(f"maxher.py: {run_name(cfg)} in {where}: {why}; training it again", file=sys.stderr)
            elif args.checkpoint_every and os.path.exists(os.path.join(where, CHECKPOINT)):
                try:
                    saved = checkpoint_in(where, args.checkpoint_every)
                    after = saved.current(cfg)
                except ValueError as err:
                    raise UsageError(str(err)) from None
                why = f"its checkpoint is damaged ({saved.damaged})" if saved.damaged else "its checkpoint was made by other " \
                    "code (maxher.py, nets.py, envs.py or what in tooling/ trains a run has changed since)"
                print(f"maxher.py: {run_name(cfg)}: " + (f"going on from its checkpoint, after episode {after:,} "
                      if after else f"{why}: training it from the start ") + f"({os.path.join(where, CHECKPOINT)})",
                      file=sys.stderr)
            probe_writable(where)
            todo.append(cfg)
    show = not args.quiet
    in_place = sys.stderr.isatty() and len(todo) == 1  # one run on a terminal: its line updated in place; else lines
    write_error, failed = [], []
    checkpoints = lambda cfg: checkpoint_in(run_folder(folder, cfg.strategy, cfg.seed), args.checkpoint_every)  # noqa: E731
    progress = Progress(in_place) if show else None

    def run_done(n, hist):
        try:
            save_run(hist, run_folder(folder, hist["config"]["strategy"], hist["config"]["seed"]))
        except OSError as err:
            write_error.append(err)
        if show and len(todo) > 1:  # several runs: lines, never in place (their progress lines come between)
            print(f"runs saved: {len(configs) - len(todo) + n}/{len(configs)}", file=sys.stderr, flush=True)

    def run_failed(cfg, why):
        failed.append(f"maxher.py: {run_name(cfg)} failed: {why}; {kept(checkpoints(cfg))}")

    with stop_on_signals() as stop:
        def should_stop():
            return stop.is_set() or bool(write_error)

        if todo and args.dask is not None:
            with contextlib.ExitStack() as local:  # --dask local: a LocalCluster of no more workers than runs
                try:
                    executor, stop_runs = remote or on_cluster(local, "local", workers_for(args.jobs, len(todo)))
                except RuntimeError:  # "Nanny failed to start": a stop signal reached its workers as they started
                    if not stop.is_set():
                        raise
                else:
                    run_many(todo, on_done=run_done, should_stop=should_stop, on_fail=run_failed, executor=executor,
                             stop=stop_runs, checkpoints=checkpoints)
        elif len(todo) == 1:
            try:
                run_done(1, train_reporting(todo[0], should_stop, checkpoints(todo[0]), progress))
            except Exception as err:  # a broken env, say: the run fails, the command reports it, as a sweep's worker
                run_failed(todo[0], f"{type(err).__name__}: {err}")
        elif todo:
            run_many(todo, workers_for(args.jobs, len(todo)), on_done=run_done, should_stop=should_stop,
                     on_fail=run_failed, checkpoints=checkpoints, progress=progress)
        if show and in_place:
            print(file=sys.stderr)
        if write_error:
            raise write_error[0]
        return report(folder, configs, failed, stop, args.no_plot, args.strict)


def kept(checkpoint):
    """What a failed run leaves: its checkpoint, which --resume goes on from, or nothing.  (A Dask worker writes it
    where the client's run folder is on the worker's machine: here only on this machine or a shared file system.)"""
    try:
        head = checkpoint.read() if checkpoint else None
    except ValueError:
        head = None
    if not head:
        return "nothing of it was saved"
    return f"its checkpoint after episode {head['episode']:,} is in its folder, and --resume goes on from it"


class Progress:
    """A run's progress on stderr after its episodes: one line updated in place (``in_place``: a terminal, one run),
    else a line every 10% of its episodes, from whichever process trains it (run_many's workers too)."""

    def __init__(self, in_place):
        self.in_place = in_place

    def __call__(self, cfg, episode, row):
        total = cfg.resolved().episodes
        if self.in_place or episode % max(1, total // 10) == 0:
            start, end = ("\r", "") if self.in_place else ("", "\n")
            print(f"{start}{task_label(cfg)} {cfg.strategy} seed {cfg.seed}:"
                  f" episode {episode}/{total}  eval success {row['eval_success']:.2f}"
                  f"  return {row['train_return']:7.1f}  eps {row['epsilon']:.3f}",
                  end=end, file=sys.stderr, flush=True)


def report(folder, configs, failed, stop, no_plot, strict=False):
    """Write the sweep's summary and figure, print its table and one line for each run that failed, diverged,
    collapsed or was cut short; returns the exit status: 0 when every run completed, whatever it learned (a
    collapse or a finite divergence is a warning, and with ``strict`` exit 1), 1 when one could not complete."""
    histories = [h for cfg in configs if (h := load_saved(run_folder(folder, cfg.strategy, cfg.seed))) is not None]
    groups = by_strategy(histories)
    table = summary_table(groups) if groups else "no run finished an episode"
    atomic_write_text(os.path.join(folder, "summary.txt"), table + "\n")
    atomic_write_text(os.path.join(folder, "summary.json"), json_text([summarize(h) for h in histories]))
    if not no_plot and groups and not stop.is_set():  # a stop must be quick: --resume draws it
        point = configs[0].env == "point"
        title = task_label(configs[0]) + (" task" if point else "")
        save_figure(plot_curves(groups, title, configs[0].dim if point else None), os.path.join(folder, "curves.png"))
    print(table)
    print(f"results: {folder}")
    problems, warnings = list(failed), []  # runs that could not complete; runs that completed but learned poorly
    for h in histories:
        where = run_folder(folder, h["config"]["strategy"], h["config"]["seed"])
        if h["diverged"]:
            (problems if h.get("failed") else warnings).append(
                f"maxher.py: {'' if h.get('failed') else 'warning: '}{run_name(h['config'])} diverged: {h['diverged']}; "
                f"its results so far are in {where} (README, errata; studies/README.md, 'Why the paper saw no advantage')")
        elif h.get("failed"):  # an env fault ended it: its finished episodes are saved
            problems.append(f"maxher.py: {run_name(h['config'])} failed: {h['failed']}; its {len(h['episode'])} "
                            f"finished episodes are in {where}")
        elif h.get("collapsed"):
            paper_1d = h["config"].get("env") == "point" and h["config"].get("dim") == 1
            why = "studies/README.md, 'Why 1D runs collapse'" if paper_1d else "it learned the task, then lost it"
            warnings.append(f"maxher.py: warning: {run_name(h['config'])} collapsed: {h['collapsed']} ({why})")
    cut = [h for h in histories if h["interrupted"]]
    for line in problems + warnings:
        print(line, file=sys.stderr)
    if stop.is_set():
        print(f"maxher.py: stopped by {signal.Signals(stop.signum).name}: {len(histories) - len(cut)} of "
              f"{len(configs)} runs finished and {len(cut)} saved up to the last finished episode, in {folder}; "
              f"to finish: python maxher.py --resume {folder}", file=sys.stderr)
        return 128 + stop.signum
    if cut:
        print(f"maxher.py: {len(cut)} of {len(configs)} runs were stopped by a signal to their worker and end early "
              f"({', '.join(run_name(h['config']) for h in cut)}); to finish them: python maxher.py --resume {folder}",
              file=sys.stderr)
    if failed:
        print(f"maxher.py: {len(failed)} of {len(configs)} runs failed; to run them again: "
              f"python maxher.py --resume {folder}", file=sys.stderr)
    return 1 if problems or cut or (strict and warnings) else 0


def main(argv=None):
    signal.signal(signal.SIGINT, signal.default_int_handler)  # from here on Ctrl-C is a KeyboardInterrupt, below
    for s in (signal.SIGTERM, signal.SIGHUP):  # ... and SIGTERM or SIGHUP a Stopped, until the runs' own handlers
        signal.signal(s, stopped_early)
    parser = build_parser()
    try:
        args, given = parse_flags(parser, argv)
        import matplotlib

        matplotlib.use("Agg")
        check_modes(args, given)
        return eval_main(args) if args.eval else train_main(args, given)
    except UsageError as err:
        parser.error(str(err))
    except OSError as err:  # a file that could not be written (reads are UsageErrors): a full disk, say
        parser.error(f"cannot write {err.filename}: {err.strerror or err}")
    except KeyboardInterrupt:  # before training started: nothing to keep
        print("maxher.py: interrupted before any run started", file=sys.stderr)
        return 130
    except Stopped as stop:
        print(f"maxher.py: stopped by {signal.Signals(stop.signum).name} before any run started", file=sys.stderr)
        return 128 + stop.signum


def stopped_early(signum, frame):
    """SIGTERM or SIGHUP before the runs' own handlers (runs.stop_on_signals): unwind, once; a second is absorbed."""
    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    raise Stopped(signum)

