"""Why did the paper see no advantage? One factor at a time, from this project's defaults towards the paper as printed.

    python -m studies.ablation --seeds 20       # train, then write studies/results/ablation.{json,md}
    python -m studies.ablation --from studies/results/ablation.json   # the tables from the saved numbers

On the 2D task, for none / final / future / max and seeds 5000, 5001, ... (never used for
tuning): the defaults, each printed-algorithm factor of ``maxher.PAPER`` alone, and all of
them (``--preset paper``).  Per setting and strategy: the median episodes to 90% on the
paper's 2D measure (success over the last 10 training episodes; a run that never gets there
counts as episodes + 1) with a bootstrap 95% CI, and the final training success.  Then the
paper's ordering -- `final` before `future`, Max HER last -- in two forms: whether the
medians show it, and the probability that *one* seed per method shows it (exactly, over every
combination of one run per strategy), which is what a comparison of single runs would see.
"""

import itertools
import os

import sys

import tooling

if __name__ == "__main__":
    tooling.front_door("python -m studies.ablation")  # before NumPy is imported: one BLAS thread, a stop is one line

import numpy as np

from maxher import PAPER
from studies.sweep import (bootstrap_ci, open_study, progress_path, study_configs, study_parser, train_groups,
                           write_results)
from tooling.config import RunConfig

STRATEGIES = ("none", "final", "future", "max")
DEFAULTS = {k: getattr(RunConfig(), k) for k in PAPER}
SETTINGS = {"defaults": {}, **{f"{k} = {v}": {k: v} for k, v in PAPER.items()}, "paper (all of them)": dict(PAPER),
            # the other way round: the preset with one printed choice undone, and with Sec. III's "an additional
            # time" read as k = 1 (added later with --add: the earlier rows keep their bootstrap draws)
            **{f"paper, but {k} = {DEFAULTS[k]}": {**PAPER, k: DEFAULTS[k]} for k in PAPER},
            "paper, and k = 1": {**PAPER, "k": 1}}
# |Q| far beyond the attainable range [-50, 100] of the paper's tasks: the critic has diverged (finite or not)
DIVERGED_Q = 1e3


def run_numbers(hist):
    e90 = hist["episodes_to_90_train"]
    grid = hist["q_snapshots"]["q"]
    return {"strategy": hist["config"]["strategy"], "seed": hist["config"]["seed"],
            "episodes_to_90": e90 if e90 is not None else len(hist["episode"]) + 1, "reached_90": e90 is not None,
            "final_train_success": float(np.mean(hist["train_success"][-10:])),
            "q_abs_max": float(np.max(np.abs(grid[-1]))) if len(grid) else None}  # Q(s, a=0, g=0) at the end


def single_run_ordering(e90):
    """P(final < future < max) when one run per strategy is compared, over every combination of runs."""
    combos = itertools.product(e90["final"], e90["future"], e90["max"])
    return float(np.mean([f < fu < m for f, fu, m in combos]))


def analyse(runs, rng):
    table = {}
    for setting, rs in runs.items():
        e90 = {s: [r["episodes_to_90"] for r in rs if r["strategy"] == s] for s in STRATEGIES}
        rows = {}
        for s in STRATEGIES:
            fin = [r["final_train_success"] for r in rs if r["strategy"] == s]
            rows[s] = {"median": float(np.median(e90[s])), "median_ci": bootstrap_ci(e90[s], np.median, rng),
                       "never": sum(not r["reached_90"] for r in rs if r["strategy"] == s), "runs": len(e90[s]),
                       "final": float(np.mean(fin))}
        med = {s: rows[s]["median"] for s in STRATEGIES}
        table[setting] = {"rows": rows, "paper_ordering_in_medians": bool(med["final"] < med["future"] < med["max"]),
                          "p_single_run_paper_ordering": single_run_ordering(e90)}
    return table


def markdown(table, seeds, seed0=5000, runs=None):
    lines = [f"2D task, {seeds} seeds per strategy ({seed0}-{seed0 + seeds - 1}); episodes to 90% success over the last "
             "10 training episodes, median [95% CI] (never / runs); final training success.", "",
             "| setting | " + " | ".join(STRATEGIES) + " | paper's ordering in the medians | P(one seed each shows it) |",
             "|---|" + "---|" * (len(STRATEGIES) + 2)]
    for setting, t in table.items():
        cells = []
        for s in STRATEGIES:
            r = t["rows"][s]
            cells.append(f"{r['median']:g} [{r['median_ci'][0]:g}, {r['median_ci'][1]:g}] "
                         f"({r['never']}/{r['runs']}), {r['final']:.2f}")
        lines.append(f"| {setting} | " + " | ".join(cells) + f" | {'yes' if t['paper_ordering_in_medians'] else 'no'}"
                     f" | {t['p_single_run_paper_ordering']:.3f} |")
    return "\n".join(lines) + "\n" + critic_lines(runs or {})


def critic_lines(runs):
    """Per setting that recorded it: the largest |Q| of the final critic over the Fig. 6 grid (s = [x, y], a = 0,
    g = 0), median [largest] over runs, and the runs beyond DIVERGED_Q, per strategy.  '' if none recorded it."""
    rows = {k: rs for k, rs in runs.items() if all(r.get("q_abs_max") is not None for r in rs)}
    if not rows:
        return ""
    lines = ["", f"The final critic, largest |Q(s, 0, 0)| over the Fig. 6 grid: median [largest] over runs (runs above "
             f"{DIVERGED_Q:g}, far outside Q's attainable range [-50, 100]).", "",
             "| setting | " + " | ".join(STRATEGIES) + " |", "|---|" + "---|" * len(STRATEGIES)]
    for setting, rs in rows.items():
        cells = []
        for s in STRATEGIES:
            q = [r["q_abs_max"] for r in rs if r["strategy"] == s]
            cells.append(f"{np.median(q):.3g} [{max(q):.3g}] ({sum(v > DIVERGED_Q for v in q)}/{len(q)})")
        lines.append(f"| {setting} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = study_parser("python -m studies.ablation", __doc__.splitlines()[0], 20, 5000, "studies/results/ablation")
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--add", nargs="+", default=[], metavar="SETTING", choices=list(SETTINGS),
                   help="with --from: train these settings on the saved seeds (replacing any saved runs of them) and "
                   "merge them, in SETTINGS order")
    args = p.parse_args(argv)
    if args.add and not args.source:
        p.error("--add needs --from")
    out = os.path.splitext(args.source)[0] if args.source else args.out
    saved = open_study(p, args)
    if args.source:
        runs, seeds, seed0 = saved["runs"], saved["seeds"], saved.get("seed0", 5000)
        if args.add:
            groups = {setting: study_configs(RunConfig(dim=2, episodes=args.episodes, **SETTINGS[setting]), STRATEGIES,
                                             range(seed0, seed0 + seeds)) for setting in args.add}
            runs.update(train_groups(groups, args.jobs, run_numbers, progress_path(out)))
            runs = {k: runs[k] for k in SETTINGS if k in runs}
    else:
        seeds, seed0 = args.seeds, args.seed0
        groups = {setting: study_configs(RunConfig(dim=2, episodes=args.episodes, **SETTINGS[setting]), STRATEGIES,
                                         range(seed0, seed0 + seeds)) for setting in args.settings}
        runs = train_groups(groups, args.jobs, run_numbers, progress_path(out))
    table = analyse(runs, np.random.default_rng(0))
    saved = {"seeds": seeds, "runs": runs, "table": table}
    if seed0 != 5000:  # not the default: say where the seeds start
        saved["seed0"] = seed0
    write_results(out, saved, markdown(table, seeds, seed0, runs), trained=not args.source or bool(args.add))

if __name__ == "__main__":
    sys.exit(tooling.run_command("python -m studies.ablation", main))
