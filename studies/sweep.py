"""Beyond the paper: do Bellman-error goal variants beat `future`?  Measured over many seeds.

    python -m studies.sweep --seeds 20         # train, then write studies/results/sweep.json and sweep.md
    python -m studies.sweep --from studies/results/sweep.json   # recompute the tables from the saved per-run numbers
    python -m studies.sweep --seed0 7000       # the same study on fresh seeds 7000, 7001, ...

Tasks: the paper's 1D and 2D tasks, and "2D-hard": the 2D task with the goal
tolerance cut from 0.05 to 0.02 (``--hard-tolerance``), so that the robot must
slow down to land on the goal (a step can move 0.1) and reached states are rarer.

Per task and strategy, over the seeds:
  * episodes to 90% evaluation success: median with a bootstrap 95% CI (a run
    that never gets there counts as episodes + 1, worse than any that did);
  * final success (mean evaluation success over the last 10 episodes) and the
    area under the evaluation-success curve (its mean over all episodes), each
    with a bootstrap 95% CI of the mean;
  * against `future`: a two-sided Mann-Whitney U test on episodes-to-90%, and a
    bootstrap 95% CI of the difference in AUC.
Everything is NumPy; nothing here is used by training.
"""

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import signal
import sys

import tooling

if __name__ == "__main__":
    tooling.front_door("python -m studies.sweep")  # before NumPy is imported: one BLAS thread, a stop is one line

import numpy as np

from maxher import STRATEGIES, Parser, bootstrap_ci, bootstrap_diff_ci, count_type  # noqa: F401
from tooling.checkpoint import Checkpoint
from tooling.checks import available_memory, gib, history_bytes
# (bootstrap_ci and bootstrap_diff_ci: the core's, which the other studies import from here too)
from nets import atomic_write_text
from tooling import finite_or_none
from tooling.runs import code_digest, run_many, stop_on_signals
from tooling.config import RunConfig

VARIANTS = ("future", "episode", "max", "max-soft", "max-future", "future+max")  # episode: max-soft at alpha = 0
CHECKPOINT_EVERY = 50  # episodes between an unfinished run's checkpoints (OUT.partial.jsonl.checkpoints/)


# ----------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------
def average_ranks(x):
    """Ranks 1..n of x, ties sharing the mean of their ranks."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return sums[inverse] / counts[inverse]


def spearman(x, y):
    """Spearman's rank correlation: the Pearson correlation of the average ranks."""
    rx, ry = average_ranks(x), average_ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry) / denom if denom > 0 else float("nan")


def mann_whitney_u(x, y):
    """Two-sided Mann-Whitney U test of x against y (normal approximation, tie and
    continuity corrections).  Returns (U of x, p-value); U > n_x n_y / 2 means x tends larger."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    n1, n2 = len(x), len(y)
    n = n1 + n2
    both = np.concatenate([x, y])
    ranks = average_ranks(both)
    u1 = ranks[:n1].sum() - n1 * (n1 + 1) / 2
    mu = n1 * n2 / 2
    _, counts = np.unique(both, return_counts=True)
    var = n1 * n2 / 12 * ((n + 1) - np.sum(counts ** 3 - counts) / (n * (n - 1)))
    if var == 0:
        return float(u1), 1.0
    z = (abs(u1 - mu) - 0.5) / math.sqrt(var)
    return float(u1), float(min(1.0, math.erfc(max(z, 0.0) / math.sqrt(2))))


# ----------------------------------------------------------------------------
# Studies: train groups of runs, keep their numbers, write the tables (also used by ablation.py, groundtruth.py)
# ----------------------------------------------------------------------------
def study_configs(base, strategies, seeds):
    """``base`` with every strategy over every seed, strategy by strategy: the runs of one table."""
    return [dataclasses.replace(base, strategy=s, seed=k) for s in strategies for k in seeds]


def train_groups(groups, jobs, numbers, progress=None):
    """{group: [Config, ...]} -> {group: [numbers(history), ...]}, each group trained with run_many.

    With ``progress`` (a path: progress_path(out)), each run's numbers are appended there as the run
    ends, and a run found there (same group, config and algorithm files, from a study that was
    stopped or killed) is not trained again: running the same command resumes the study.  Ctrl-C or
    SIGTERM stops it (the runs cut short are not kept), and so does a run that failed once the others
    have ended: one line, and SystemExit with 128 + the signal's number or 1."""
    done = read_progress(progress) if progress else {}
    if progress and os.path.exists(progress):  # rewritten whole: a line cut short would swallow the next one
        atomic_write_text(progress, "".join(progress_line(key, row) for key, row in done.items()))
        print(f"resuming: {len(done)} finished runs read from {progress}", flush=True)
    runs, failed, digest = {}, [], code_digest()
    with stop_on_signals() as stop:
        for name, configs in groups.items():
            keys = [progress_key(name, cfg, digest) for cfg in configs]
            todo = [cfg for cfg, key in zip(configs, keys) if key not in done]

            def checkpoint(cfg, name=name):  # an unfinished run goes on from its last checkpoint when resumed
                key = hashlib.sha256(progress_key(name, cfg, digest).encode()).hexdigest()[:20]
                return Checkpoint(os.path.join(progress + ".checkpoints", key + ".pkl"), CHECKPOINT_EVERY, digest) \
                    if progress else None

            def keep(_, hist, name=name):
                if hist["interrupted"]:
                    return
                if hist["failed"] and not hist["diverged"]:  # an env fault ended it: not a result of the study
                    failed.append(f"{hist['config']['strategy']} seed {hist['config']['seed']}: {hist['failed']}")
                    return
                cfg = RunConfig(**hist["config"])
                key, row = progress_key(name, cfg, digest), numbers(hist)
                done[key] = row
                if progress:
                    append_line(progress, progress_line(key, row))
                    with contextlib.suppress(FileNotFoundError):  # the run is whole in the progress file now
                        os.remove(checkpoint(cfg).path)

            if todo:
                run_many(todo, jobs, on_done=keep, should_stop=stop.is_set, checkpoints=checkpoint,
                         on_fail=lambda cfg, why: failed.append(f"{cfg.strategy} seed {cfg.seed}: {why}"))
            if stop.is_set() or failed:
                how = f"stopped by {signal.Signals(stop.signum).name}" if stop.is_set() else \
                    f"{len(failed)} of {len(todo)} runs failed ({'; '.join(failed)})"
                kept = f"{len(done)} finished runs are kept in {progress}; the same command resumes the study" \
                    if progress else "nothing is kept"
                print(f"{how}: {kept}", file=sys.stderr, flush=True)
                raise SystemExit(128 + stop.signum if stop.is_set() else 1)
            runs[name] = [done[key] for key in keys]
            print(f"{name}: {len(configs)} runs done", flush=True)
    return runs


def progress_path(out):
    """Where a study keeps its finished runs until OUT.json is written (write_results removes it)."""
    return out + ".partial.jsonl"


def progress_key(group, cfg, digest):
    """A run's identity in a progress file: its group, its resolved config and the algorithm files' digest."""
    return json.dumps([group, dataclasses.asdict(cfg.resolved()), digest], sort_keys=True)


def line_digest(key, numbers):
    """SHA-256 of a progress line's key and numbers, as canonical JSON: what the line was written with."""
    return hashlib.sha256(json.dumps([key, numbers], sort_keys=True).encode()).hexdigest()


def progress_line(key, numbers):
    return json.dumps({"key": key, "numbers": numbers, "sha256": line_digest(key, numbers)}) + "\n"


def read_progress(path):
    """{key: numbers} of a progress file; {} if there is none.  A line is reused only if it is whole and its
    numbers (a dict) and key match its SHA-256; any other line -- cut short by a kill, edited by hand, of an
    older format -- is dropped with one line saying so, and its run is trained again.  The digest catches an
    edit, not a forgery: whoever recomputes it can change a line unseen (it is a checksum, not a signature)."""
    try:
        with open(path, "rb") as f:  # bytes that are not UTF-8 spoil their line only, which is then dropped below
            lines = f.read().decode("utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        return {}
    done = {}
    for n, line in enumerate(lines, 1):
        try:
            entry = json.loads(line)
            ok = isinstance(entry["numbers"], dict) and entry["sha256"] == line_digest(entry["key"], entry["numbers"])
        except (ValueError, KeyError, TypeError):
            ok, entry = False, None
        if ok:
            done[entry["key"]] = entry["numbers"]
        elif n < len(lines) or line.endswith("}"):  # not merely the last line, cut short by a kill
            print(f"{path}, line {n}: not a whole line of a run's numbers matching its digest (edited?); that run "
                  "is trained again", file=sys.stderr, flush=True)
    return done


def append_line(path, line):
    """One line appended and flushed to disk before the next run is kept."""
    with open(path, "a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def load_saved(path, needs=()):
    """A study's saved OUT.json, to recompute its tables without training; ValueError naming what is missing if it is
    not one (its "runs", each run's numbers, its "seeds", and the study's own keys ``needs``)."""
    with open(path) as f:  # bytes that are not UTF-8: a UnicodeDecodeError, a ValueError as a bad JSON is
        saved = json.load(f)
    if not isinstance(saved, dict):
        raise ValueError(f"not a saved study (a JSON {type(saved).__name__}, not an object)")
    missing = [key for key in ("runs", "seeds", *needs) if key not in saved]
    if missing:
        raise ValueError(f"not a saved study: it has no {', '.join(map(repr, missing))}")
    runs = saved["runs"]  # each run's numbers: a list, or (a study of several tasks) a list per task
    groups = runs.values() if isinstance(runs, dict) else [runs]
    if not all(isinstance(g, list) and all(isinstance(r, dict) for r in g) for g in groups):
        raise ValueError("not a saved study: its 'runs' is not each run's numbers (a list, or a list per task)")
    return saved


def write_results(out, saved, text, trained=True):
    """OUT.json (the per-run numbers and the tables) and OUT.md (the tables), atomically; prints the tables.
    ``trained``: whether this command trained the runs it writes (then its progress file is done with); a
    rebuild with --from trains nothing, and leaves alone the progress file of a study of the same name."""
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    atomic_write_text(out + ".json", json.dumps(finite_or_none(saved), indent=1, allow_nan=False))  # strict JSON
    atomic_write_text(out + ".md", text)
    if trained and os.path.exists(progress_path(out)):  # its runs are all in OUT.json now
        os.remove(progress_path(out))
    if trained:
        shutil.rmtree(progress_path(out) + ".checkpoints", ignore_errors=True)
    print(text)


# ----------------------------------------------------------------------------
# Sweep
# ----------------------------------------------------------------------------
def task_configs(args):
    """{task name: base Config}."""
    return {"1D": RunConfig(dim=1), "2D": RunConfig(dim=2), "2D-hard": RunConfig(dim=2, tolerance=args.hard_tolerance)}


def run_numbers(hist):
    """The per-run numbers the tables are built from."""
    episodes = len(hist["episode"])
    e90 = hist["episodes_to_90_eval"]
    return {"strategy": hist["config"]["strategy"], "seed": hist["config"]["seed"], "episodes": episodes,
            "episodes_to_90": e90 if e90 is not None else episodes + 1, "reached_90": e90 is not None,
            "final_success": float(np.mean(hist["eval_success"][-10:])),
            "auc": float(np.mean(hist["eval_success"])), "diverged": hist["diverged"]}


def paired_by_seed(runs, base, key):
    """(runs' ``key``, base's ``key``) over the seeds both groups have, in seed order: two groups run on the same
    seeds are pairs (maxher.bootstrap_diff_ci(..., paired=True)); a seed one group lacks (a failed run) is left out."""
    x, y = ({r["seed"]: r[key] for r in rs} for rs in (runs, base))
    seeds = sorted(x.keys() & y.keys())
    return [x[s] for s in seeds], [y[s] for s in seeds]


def analyse(runs, rng):
    """Per task and strategy: medians, means and CIs, and the comparison with future."""
    table = {}
    for task, task_runs in runs.items():
        by = {}
        for r in task_runs:
            by.setdefault(r["strategy"], []).append(r)
        base = by["future"]
        rows = {}
        for strategy, rs in by.items():
            e90 = [r["episodes_to_90"] for r in rs]
            fin = [r["final_success"] for r in rs]
            auc = [r["auc"] for r in rs]
            row = {"seeds": len(rs), "never": sum(not r["reached_90"] for r in rs),
                   "median_e90": float(np.median(e90)), "median_e90_ci": bootstrap_ci(e90, np.median, rng),
                   "final": float(np.mean(fin)), "final_ci": bootstrap_ci(fin, np.mean, rng),
                   "auc": float(np.mean(auc)), "auc_ci": bootstrap_ci(auc, np.mean, rng)}
            if strategy != "future":
                u, p = mann_whitney_u(e90, [r["episodes_to_90"] for r in base])
                row.update(u_vs_future=u, p_vs_future=p,  # the same seeds: the AUC difference is paired by seed
                           auc_diff_ci=bootstrap_diff_ci(*paired_by_seed(rs, base, "auc"), np.mean, rng, paired=True))
            rows[strategy] = row
        table[task] = rows
    control = np.random.default_rng(1)  # a stream of its own: the comparisons above keep their draws
    for task, task_runs in runs.items():
        soft = [r for r in task_runs if r["strategy"] == "max-soft"]
        plain = [r for r in task_runs if r["strategy"] == "episode"]
        if soft and plain:  # max-soft against its alpha = 0 control: what the Bellman error adds
            auc_s, auc_e = paired_by_seed(soft, plain, "auc")
            table[task]["max-soft"]["vs_episode"] = {
                "auc_diff": float(np.mean(auc_s) - np.mean(auc_e)),
                "auc_diff_ci": bootstrap_diff_ci(auc_s, auc_e, np.mean, control, paired=True),
                "p": mann_whitney_u([r["episodes_to_90"] for r in soft], [r["episodes_to_90"] for r in plain])[1]}
    return table


def markdown(table, seeds):
    lines = []
    for task, rows in table.items():
        lines += [f"**{task}** ({seeds} seeds per strategy)", "",
                  "| strategy | episodes to 90% eval success, median [95% CI] | never | final success [95% CI] "
                  "| AUC [95% CI] | vs future: Mann-Whitney p (episodes to 90%) | vs future: AUC difference [95% CI] |",
                  "|---|---|---|---|---|---|---|"]
        for strategy, r in rows.items():
            lo, hi = r["median_e90_ci"]
            cmp = ("–", "–") if strategy == "future" else (
                f"{r['p_vs_future']:.2g}", f"{r['auc'] - rows['future']['auc']:+.3f} "
                f"[{r['auc_diff_ci'][0]:+.3f}, {r['auc_diff_ci'][1]:+.3f}]")
            lines.append(f"| {strategy} | {r['median_e90']:g} [{lo:g}, {hi:g}] | {r['never']}/{r['seeds']} | "
                         f"{r['final']:.2f} [{r['final_ci'][0]:.2f}, {r['final_ci'][1]:.2f}] | "
                         f"{r['auc']:.3f} [{r['auc_ci'][0]:.3f}, {r['auc_ci'][1]:.3f}] | {cmp[0]} | {cmp[1]} |")
        vs = rows.get("max-soft", {}).get("vs_episode")
        if vs:
            lines += ["", f"max-soft against `episode`, its alpha = 0 control: AUC difference {vs['auc_diff']:+.3f} "
                      f"[{vs['auc_diff_ci'][0]:+.3f}, {vs['auc_diff_ci'][1]:+.3f}], Mann-Whitney p = {vs['p']:.2g}"]
        lines.append("")
    return "\n".join(lines)


def auc_figure(table):
    """analyse()'s table drawn: a panel per task, each strategy's mean AUC with its bootstrap 95% CI, and a dotted
    line at future's."""
    import matplotlib.pyplot as plt

    from maxher import COLOURS

    fig, axes = plt.subplots(1, len(table), figsize=(4 * len(table), 3.4), sharey=True, squeeze=False)
    for ax, (task, rows) in zip(axes[0], table.items()):
        for x, (name, r) in enumerate(rows.items()):
            low, high = r["auc_ci"]
            ax.errorbar(x, r["auc"], yerr=[[r["auc"] - low], [high - r["auc"]]], fmt="o", capsize=4,
                        color=COLOURS.get(name))
        ax.axhline(rows["future"]["auc"], color="gray", ls=":", lw=1)
        ax.set_xticks(range(len(rows)), list(rows), rotation=30, fontsize=10)
        ax.set_title(f"{task}: area under the success curve\n(mean, bootstrap 95% CI; dotted: future)", fontsize=10)
        ax.set_xlabel("strategy")
    axes[0, 0].set_ylabel("AUC (mean evaluation success)")
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------
# A study's command line: the CLI's standard (one line and exit 2 for bad input, before any training)
# ----------------------------------------------------------------------------
def study_parser(prog, description, seeds, seed0, out):
    """A study's parser with the flags every study has, each checked as the CLI checks it: --seeds, --seed0,
    --episodes, --jobs, --out and --from."""
    p = Parser(prog=prog, description=description)
    p.add_argument("--seeds", type=count_type(1), default=seeds, help="seeds per strategy (and task)")
    p.add_argument("--seed0", type=count_type(0), default=seed0, help="the first seed (the saved study's default)")
    p.add_argument("--episodes", type=count_type(1), default=None, help="episodes per run (default: Config's)")
    p.add_argument("--jobs", type=count_type(1), default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--out", default=out, help="writes OUT.json and OUT.md")
    p.add_argument("--from", dest="source", help="a saved OUT.json: recompute the tables, train nothing")
    return p


def open_study(p, args, needs=()):
    """The saved study of --from, or None; before any training, one line and exit 2 if --from cannot be read,
    --seeds asks for more runs than memory holds, or --out's files (its progress file among them) cannot be written."""
    if args.source:
        try:
            return load_saved(args.source, needs)
        except (OSError, ValueError) as err:
            p.error(f"--from {args.source}: {getattr(err, 'strerror', None) or err}")
    need, have = args.seeds * history_bytes(RunConfig(episodes=args.episodes)), available_memory()
    if have is not None and need > have:  # before a config is built: a billion of them would take minutes
        p.error(f"--seeds {args.seeds:,}: the runs' histories alone need at least {gib(need)} of memory (one run "
                f"per seed), but {gib(have)} are available")
    probe_writable(p, "--out", args.out)
    return None


def probe_writable(p, flag, path):
    """One line and exit 2, before any work, unless a file can be written at ``path`` (its folder made if need be):
    an unwritable --out or --figure is found before the runs, not after them."""
    try:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        atomic_write_text(path + ".probe", "")
        os.remove(path + ".probe")
    except OSError as err:
        p.error(f"{flag} {path}: its files cannot be written there ({err.strerror or err})")


def main(argv=None):
    p = study_parser("python -m studies.sweep", "Bellman-error goal variants against future, over many seeds.", 20,
                     1000, "studies/results/sweep")
    p.add_argument("--strategies", nargs="+", default=list(VARIANTS), choices=list(STRATEGIES),
                   help="must include future")
    p.add_argument("--tasks", nargs="+", default=["1D", "2D", "2D-hard"], choices=["1D", "2D", "2D-hard"])
    p.add_argument("--hard-tolerance", type=float, default=0.02, help="goal tolerance of 2D-hard")
    args = p.parse_args(argv)
    if "future" not in args.strategies:
        p.error("--strategies must include future, the baseline")
    try:
        RunConfig(dim=2, tolerance=args.hard_tolerance).make_env()  # the task 2D-hard: its config and its env
    except ValueError as err:
        p.error(f"--hard-tolerance {args.hard_tolerance}: {err}")
    saved = open_study(p, args, needs=("hard_tolerance",))
    if args.source:
        runs, seeds, args.hard_tolerance = saved["runs"], saved["seeds"], saved["hard_tolerance"]
        args.seed0 = saved.get("seed0", 1000)
    else:
        seeds = args.seeds
        groups = {task: study_configs(dataclasses.replace(base, episodes=args.episodes), args.strategies,
                                      range(args.seed0, args.seed0 + seeds))
                  for task, base in task_configs(args).items() if task in args.tasks}
        runs = train_groups(groups, args.jobs, run_numbers, progress_path(args.out))
    table = analyse(runs, np.random.default_rng(0))
    out = os.path.splitext(args.source)[0] if args.source else args.out
    saved = {"seeds": seeds, "hard_tolerance": args.hard_tolerance, "runs": runs, "table": table}
    if args.seed0 != 1000:  # not the default: say where the seeds start
        saved["seed0"] = args.seed0
    write_results(out, saved, markdown(table, seeds), trained=not args.source)

if __name__ == "__main__":
    sys.exit(tooling.run_command("python -m studies.sweep", main))
