"""The paper's critic claims against ground truth: how far is each critic from Q*, and each policy from optimal?

    python -m studies.groundtruth --seeds 20       # train, then write studies/results/groundtruth.{json,md}
    python -m studies.groundtruth --from studies/results/groundtruth.json   # tables and figure from the saved numbers
    python -m studies.groundtruth --collapse RUN_DIR   # why 1D runs collapse: their final networks
    python -m studies.groundtruth --remedies       # the field's remedies, on the tuning seeds 100-105

Each run turns on RunConfig.ground_truth (tooling/config.py), the opt-in measurement of the critic against Q*.

For every strategy, on the 1D and 2D tasks, over seeds 2000, 2001, ... (never used for
tuning), every run records at its Q-snapshot episodes (every 10 and the first and last):

  * the RMS of Q(s, a, g) - Q*(s, a, g) over a fixed grid of (s, a, g) (optimal.evaluation_grid);
  * the same over the (s, mu(s, g), g) its 10 noise-free evaluation episodes visit;
  * its optimality gap: steps taken beyond the fewest possible, in the evaluation episodes
    that reach their goal.

Q* is the closed form of optimal.py, which a test checks against value iteration.  The
tables give, per strategy, the mean over seeds with a bootstrap 95% CI at a few episodes, and
the area under each curve (its mean over the snapshots), with the difference against `max`.
"""

import glob
import os

import sys

import tooling

if __name__ == "__main__":
    tooling.front_door("python -m studies.groundtruth")  # before NumPy is imported: one BLAS thread, a stop is one line

import numpy as np

from maxher import COLOURS, DASHES, STRATEGIES, legend_below
from nets import atomic_write
from studies.sweep import (bootstrap_ci, bootstrap_diff_ci, open_study, paired_by_seed, probe_writable, progress_path,
                           study_configs, study_parser, train_groups, write_results)
from tooling.runs import run_many
from tooling.config import RunConfig

MEASURES = (("critic_rms_grid", "RMS of Q - Q* over a fixed (s, a, g) grid"),
            ("critic_rms_visited", "RMS of Q - Q* over the states the policy visits"),
            ("optimality_gap", "steps beyond the fewest, successful evaluation episodes"))


def run_numbers(hist):
    """What one run contributes: its snapshot episodes and the three measures at each."""
    snaps = hist["q_snapshots"]
    out = {"strategy": hist["config"]["strategy"], "seed": hist["config"]["seed"],
           "episode": snaps["episode"].tolist(), "diverged": hist["diverged"]}
    for key, _ in MEASURES:
        out[key] = [None if not np.isfinite(v) else float(v) for v in snaps[key]]
    return out


def curves(runs, key):
    """{strategy: (episodes, (seeds, episodes) array with NaN where undefined, the seed of each of its rows)}."""
    out = {}
    for r in runs:
        out.setdefault(r["strategy"], []).append(r)
    table = {}
    for strategy, rs in out.items():
        episodes = rs[0]["episode"]
        rs = [r for r in rs if r["episode"] == episodes]
        values = np.array([[np.nan if v is None else v for v in r[key]] for r in rs])
        table[strategy] = (np.array(episodes), values, [r["seed"] for r in rs])
    return {s: table[s] for s in STRATEGIES if s in table}


def analyse(runs_by_task, at, rng):
    """Per task, measure and strategy: mean [95% CI] at the episodes ``at``, and the area under the curve
    (mean over snapshots, NaN-aware) with its CI and the CI of its difference against `max`."""
    out = {}
    for task, runs in runs_by_task.items():
        out[task] = {}
        for key, _ in MEASURES:
            rows = {}
            table = curves(runs, key)
            for strategy, (episodes, values, seeds) in table.items():
                row = {"seeds": len(values)}
                for e in at[task]:
                    col = values[:, list(episodes).index(e)] if e in episodes else np.array([])
                    col = col[np.isfinite(col)]
                    row[f"at_{e}"] = (float(col.mean()), bootstrap_ci(col, np.mean, rng)) if len(col) > 1 else None
                with np.errstate(invalid="ignore"):
                    area = np.nanmean(values, axis=1)
                areas = [{"seed": seed, "area": a} for seed, a in zip(seeds, area) if np.isfinite(a)]
                area = np.array([a["area"] for a in areas])
                row["area"] = (float(area.mean()), bootstrap_ci(area, np.mean, rng)) if len(area) > 1 else None
                rows[strategy] = (row, areas)
            base = rows.get("max")
            result = {}
            for strategy, (row, areas) in rows.items():
                pairs = paired_by_seed(areas, base[1], "area") if base is not None else ([], [])
                if strategy != "max" and len(pairs[0]) > 1:  # the same seeds: paired by seed
                    row["area_minus_max"] = (float(np.mean(pairs[0]) - np.mean(pairs[1])),
                                             bootstrap_diff_ci(*pairs, np.mean, rng, paired=True))
                result[strategy] = row
            out[task][key] = result
    return out


def fmt(cell):
    if cell is None:
        return "–"
    mean, (lo, hi) = cell
    return f"{mean:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown(table, at, seeds):
    lines = []
    for task, measures in table.items():
        for key, label in MEASURES:
            rows = measures[key]
            cols = [f"episode {e}" for e in at[task]]
            head = ["strategy", *cols, "mean over training", "minus `max`'s"]
            lines += [f"**{task}, {label}** (mean over {seeds} seeds [95% CI])", "",
                      "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            for strategy, row in rows.items():
                diff = row.get("area_minus_max")
                d = "–" if diff is None else f"{diff[0]:+.2f} [{diff[1][0]:+.2f}, {diff[1][1]:+.2f}]"
                cells = [strategy, *(fmt(row[f"at_{e}"]) for e in at[task]), fmt(row["area"]), d]
                lines.append("| " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


SHOWN = ("none", "final", "future", "episode", "max", "max-soft")  # the figure's strategies, and the summary's


def figure(runs_by_task, rng, path=None):
    """One row per task, one panel per measure: mean over seeds and a bootstrap 95% band.
    Written to ``path`` (PNG) if given, else returned."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(runs_by_task), 3, figsize=(13, 3.6 * len(runs_by_task)), squeeze=False)
    for row, (task, runs) in zip(axes, runs_by_task.items()):
        for ax, (key, label) in zip(row, MEASURES):
            for strategy, (episodes, values, _) in curves(runs, key).items():
                if strategy not in SHOWN:
                    continue
                mean = np.array([np.nanmean(c) if np.isfinite(c).any() else np.nan for c in values.T])
                band = np.array([bootstrap_ci(c[np.isfinite(c)], np.mean, rng, n_boot=2000)
                                 if np.isfinite(c).sum() > 1 else (np.nan, np.nan) for c in values.T])
                line, = ax.plot(episodes, mean, color=COLOURS.get(strategy), ls=DASHES.get(strategy, "-"),
                                label=strategy)
                ax.fill_between(episodes, band[:, 0], band[:, 1], color=line.get_color(), alpha=0.2, lw=0)
            ax.set(title=f"{task}: {label}", xlabel="training episode",
                   ylabel="steps" if key == "optimality_gap" else "RMS error")
            ax.title.set_fontsize(10)
            ax.grid(alpha=0.3)
    fig.suptitle("Critics against Q*, policies against the optimum (line: mean over seeds; band: bootstrap 95% CI)",
                 fontsize=11)
    legend_below(fig, axes[0, 0], per_row=6)  # one legend for every panel, off the data
    if path is None:
        return fig
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))
    plt.close(fig)


def summary(table, strategies=SHOWN):
    """The notebook's reading of a saved table, as text: per task, each strategy's RMS(Q - Q*) on the grid (mean over
    training, 95% CI) and its difference from max's; then, in 2D, the policies' steps beyond the fewest at the end."""
    lines = []
    for task in ("1D", "2D"):
        lines.append(f"{task}: RMS(Q - Q*) on the grid, mean over training [95% CI], minus max's")
        for s in strategies:
            row = table[task]["critic_rms_grid"][s]
            (mean, (lo, hi)), diff = row["area"], row.get("area_minus_max")
            extra = f"   {diff[0]:+.1f} [{diff[1][0]:+.1f}, {diff[1][1]:+.1f}]" if diff else ""
            lines.append(f"   {s:8s} {mean:6.1f} [{lo:.1f}, {hi:.1f}]{extra}")
    last = AT["2D"][-1]
    lines.append(f"2D: steps beyond the fewest at episode {last} (evaluation episodes that reach the goal), mean [95% CI]")
    for s in strategies[1:]:
        mean, (lo, hi) = table["2D"]["optimality_gap"][s][f"at_{last}"]
        lines.append(f"   {s:8s} {mean:.2f} [{lo:.2f}, {hi:.2f}]")
    return "\n".join(lines)


AT = {"1D": [10, 30, 100], "2D": [50, 100, 300]}


def collapse_report(folder):
    """For every 1D run of a run folder: final evaluation success and what its final networks do, as
    lines of text; then the means over the healthy runs (final success >= 0.9) and the collapsed ones (< 0.6).

    Over s in [-5, 5] x g in [-4, 4]: the share of states where the actor's pre-tanh output is
    beyond +-2.5 (tanh' < 0.03: saturated), where its action points towards the goal, where the
    critic's dQ/da at that action points towards the goal, and the critic's RMS error against Q*.
    """
    from envs import PointGoalEnv
    from maxher import policy, q_value
    from nets import MLP
    from tooling.optimal import q_star
    from tooling.runs import load_history

    env = PointGoalEnv(dim=1)
    s, g = np.linspace(-5, 5, 101)[:, None], np.linspace(-4, 4, 33)[:, None]
    S, G = np.repeat(s, len(g), axis=0), np.tile(g, (len(s), 1))
    toward_goal = np.sign(G[:, 0] - S[:, 0])
    rows = []
    for summary in sorted(glob.glob(os.path.join(folder, "*", "seed*", "summary.json"))):
        run = os.path.dirname(summary)
        hist = load_history(run)
        if hist["config"]["dim"] != 1:
            continue
        h = hist["config"]["hidden"]
        actor = MLP([2, h, 1], out_activation="tanh").load(os.path.join(run, "actor.npz"))
        critic = MLP([3, h, 1]).load(os.path.join(run, "critic.npz"))
        hidden = np.maximum(np.concatenate([S, G], axis=1) @ actor.params["W1"] + actor.params["b1"], 0.0)
        z = hidden @ actor.params["W2"] + actor.params["b2"]  # the actor's pre-tanh output
        a = policy(actor, S, G)[0]
        hc = np.concatenate([S, a, G], axis=1) @ critic.params["W1"] + critic.params["b1"]
        dq_da = ((hc > 0) * critic.params["W1"][1]) @ critic.params["W2"][:, 0]  # dQ/da through the ReLU layer
        q = q_value(critic, S, a, G)[0]
        rows.append((hist["config"]["strategy"], hist["config"]["seed"], float(np.mean(hist["eval_success"][-10:])),
                     float(np.mean(np.abs(z) > 2.5)), float(np.mean(np.sign(a[:, 0]) == toward_goal)),
                     float(np.mean(np.sign(dq_da) == toward_goal)),
                     float(np.sqrt(np.mean((q - q_star(env, S, a, G, hist["config"]["gamma"])) ** 2)))))
    if not rows:
        raise ValueError(f"no finished 1D run in {folder} (a run folder holds STRATEGY/seedN/summary.json)")
    lines = ["strategy    seed  final eval  saturated  actor towards goal  critic's dQ/da towards goal  RMS Q - Q*"]
    lines += [f"{r[0]:10s} {r[1]:5d}  {r[2]:10.2f}  {r[3]:9.2f}  {r[4]:18.2f}  {r[5]:27.2f}  {r[6]:10.1f}" for r in rows]
    for name, group in (("healthy (final eval >= 0.9)", [r for r in rows if r[2] >= 0.9]),
                        ("collapsed (final eval < 0.6)", [r for r in rows if r[2] < 0.6])):
        if group:
            m = np.array([r[3:] for r in group]).mean(axis=0)
            lines.append(f"{name}, {len(group)} runs: saturated {m[0]:.2f}, actor towards goal {m[1]:.2f}, "
                         f"critic's dQ/da towards goal {m[2]:.2f}, RMS Q - Q* {m[3]:.1f}")
    return "\n".join(lines)


REMEDIES = {  # the field's remedies for a DDPG actor stuck at tanh = +-1, each against the defaults
    "defaults": {}, "action_l2 0.3": dict(action_l2=0.3), "action_l2 1 (baselines' value)": dict(action_l2=1.0),
    "critic lr 1e-2": dict(lr_critic=1e-2), "action_l2 1, critic lr 1e-2": dict(action_l2=1.0, lr_critic=1e-2),
    "eps_min 0.1": dict(eps_min=0.1), "eps_min 0.2": dict(eps_min=0.2),
    "hidden 8 (not the paper's size: for reference only)": dict(hidden=8),
}


def remedies_report(seeds, jobs):
    """Final evaluation success and runs that sustain 90%, per remedy and strategy, on the 1D task."""
    strategies = ("none", "final", "future", "max")
    lines = ["| setting | " + " | ".join(strategies) + " |", "|---|" + "---|" * len(strategies)]
    for name, change in REMEDIES.items():
        configs = study_configs(RunConfig(dim=1, snapshot_every=0, **change), strategies, seeds)
        hists = run_many(configs, jobs)
        cells = []
        for s in strategies:
            hs = [h for h in hists if h["config"]["strategy"] == s]
            kept = sum(h["episodes_to_sustained_90_eval"] is not None for h in hs)
            cells.append(f"{np.mean([np.mean(h['eval_success'][-10:]) for h in hs]):.2f}, {kept}/{len(hs)}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    return "\n".join(lines)


def main(argv=None):
    p = study_parser("python -m studies.groundtruth", __doc__.splitlines()[0], 20, None, "studies/results/groundtruth")
    p.add_argument("--strategies", nargs="+", default=list(STRATEGIES), choices=list(STRATEGIES))
    p.add_argument("--tasks", nargs="+", default=["1D", "2D"], choices=["1D", "2D"])
    p.add_argument("--figure", default="docs/groundtruth.png")
    p.add_argument("--collapse", metavar="RUN_DIR", help="report what the final networks of a 1D run folder do")
    p.add_argument("--remedies", action="store_true", help="try the field's remedies on 6 1D seeds (the tuning seeds "
                   "100-105 unless --seed0)")
    args = p.parse_args(argv)
    if args.collapse:
        try:
            print(collapse_report(args.collapse))
        except (OSError, ValueError) as err:  # no such folder, no 1D run in it, or a run's files unreadable
            p.error(f"--collapse {args.collapse}: {getattr(err, 'strerror', None) or err}")
        return
    if args.remedies:
        first = 100 if args.seed0 is None else args.seed0
        print(f"final evaluation success (mean over seeds {first}-{first + 5}), runs that sustain 90%")
        remedies_report(range(first, first + 6), args.jobs)
        return
    saved = open_study(p, args)
    if args.figure:
        probe_writable(p, "--figure", args.figure)
    if args.source:
        runs, seeds, first = saved["runs"], saved["seeds"], saved.get("seed0", 2000)
    else:
        seeds = args.seeds
        first = 2000 if args.seed0 is None else args.seed0
        base = {task: RunConfig(dim=1 if task == "1D" else 2, episodes=args.episodes, ground_truth=True) for task in args.tasks}
        groups = {task: study_configs(base[task], args.strategies, range(first, first + seeds)) for task in args.tasks}
        runs = train_groups(groups, args.jobs, run_numbers, progress_path(args.out))
    at = {task: [e for e in AT[task] if e in runs[task][0]["episode"]] for task in runs}
    table = analyse(runs, at, np.random.default_rng(0))
    out = os.path.splitext(args.source)[0] if args.source else args.out
    saved = {"seeds": seeds, "runs": runs, "table": table}
    if first != 2000:  # not the default: say where the seeds start
        saved["seed0"] = first
    write_results(out, saved, markdown(table, at, seeds), trained=not args.source)
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        figure(runs, np.random.default_rng(0), args.figure)

if __name__ == "__main__":
    sys.exit(tooling.run_command("python -m studies.groundtruth", main))
