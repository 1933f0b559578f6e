"""FetchPush, read from the run folders of python maxher.py: the table and curves of studies/README.md, "FetchPush".

    python -m studies.fetch_push /work/runs/push_tune4/*/ /work/runs/push_heldout/*/ \
        --out studies/results/fetch_push_runs --figure docs/fetch_push_curves.png

Each folder is one that ``python maxher.py --env FetchPush-v4 ...`` made, finished or stopped (a stopped run is read
up to its last saved episode, and marked so; ``python maxher.py --resume FOLDER`` goes on with it).  Per run: the
recipe (updates per episode, batch size, tau), its role (seeds 4000-4002 are held out: no tuning run has seen them),
steps to 50% and to 90% success, final success, AUC and wall time.

Success is the field's: info["is_success"] at the last step of each of the 10 noise-free evaluation episodes, every
50th training episode (``--eval-every 50``: 10 x 50 steps per 50 x 50 of training, 20% of the training steps, and
far less of the time, since evaluation takes no optimisation step).  One evaluation of 10 episodes moves in steps of
0.1, so the table smooths over 5: "final" is the mean of the last 5 evaluations (the issue's measure), and "steps to
X%" the training steps at the first evaluation where the mean of the last 5 reaches X.  AUC is the mean of all the
evaluations.  Wall time is training time, summed over a stopped run's parts (maxher.Recorder.load_state).
"""

import os
import sys

import tooling

if __name__ == "__main__":
    tooling.front_door("python -m studies.fetch_push")  # before NumPy is imported: one BLAS thread, a stop is one line

import numpy as np

from maxher import COLOURS, Parser, evaluation_due, save_figure
from nets import atomic_write_text
from tooling import json_text
from studies.sweep import probe_writable
from tooling.cli import UsageError, load_plan
from tooling.config import RunConfig
from tooling.runs import load_saved

HELD_OUT = (4000, 4001, 4002)  # the report's seeds; tuning ran on seed 0
WINDOW = 5  # evaluations averaged for "final" and "steps to X%"


def evaluations(hist):
    """(training steps at each evaluation, its success): the history repeats an evaluation until the next one."""
    cfg = hist["config"]
    episodes = len(hist["episode"])
    due = [m for m in range(1, episodes + 1) if evaluation_due(m, cfg["eval_every"], cfg["episodes"])]
    steps = np.cumsum(hist["train_length"])
    return steps[np.array(due) - 1], hist["eval_success"][np.array(due) - 1]


def smoothed(success):
    """The mean of the last WINDOW evaluations at each evaluation from the WINDOW-th on: what "final" and "steps to
    X%" read, and what the figure draws."""
    return np.array([success[i - WINDOW + 1:i + 1].mean() for i in range(WINDOW - 1, len(success))])


def steps_to(steps, success, level):
    """Training steps at the first evaluation where the mean of the last WINDOW evaluations reaches ``level``."""
    hits = np.flatnonzero(smoothed(success) >= level)
    return float(steps[WINDOW - 1 + hits[0]]) if len(hits) else None


def run_row(hist):
    """One run's numbers for the table and the JSON."""
    cfg = hist["config"]
    steps, success = evaluations(hist)
    return {"strategy": cfg["strategy"], "seed": cfg["seed"], "role": "held out" if cfg["seed"] in HELD_OUT else "tuning",
            "recipe": {k: cfg[k] for k in ("updates", "batch_size", "tau")}, "finished": len(hist["episode"]) == cfg["episodes"],
            "episodes": len(hist["episode"]), "budget_steps": cfg["episodes"] * 50, "steps": float(np.sum(hist["train_length"])),
            "steps_to_50": steps_to(steps, success, 0.5), "steps_to_90": steps_to(steps, success, 0.9),
            "final": float(success[-WINDOW:].mean()), "auc": float(success.mean()),
            "wall_time": float(hist["wall_time"][-1]), "eval_steps": steps.tolist(), "eval_success": success.tolist()}


def recipe_name(recipe):
    return f"updates {recipe['updates']}, batch {recipe['batch_size']:,}, tau {recipe['tau']:g}"


def markdown(rows):
    lines = ["| run | recipe | steps so far | steps to 50% | steps to 90% | final (last 5) | AUC | wall time |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        status = "" if r["finished"] else f" (stopped; of {r['budget_steps']:,})"
        shown = lambda v: ("never" if r["finished"] else "not yet") if v is None else f"{v:,.0f}"  # noqa: E731
        lines.append(f"| {r['strategy']} seed {r['seed']} ({r['role']}) | {recipe_name(r['recipe'])} | {r['steps']:,.0f}"
                     f"{status} | {shown(r['steps_to_50'])} | {shown(r['steps_to_90'])} | {r['final']:.2f} | "
                     f"{r['auc']:.3f} | {r['wall_time'] / 60:.0f} min |")
    return "\n".join(lines) + "\n"


def strategies(rows, baseline="future"):
    """The held-out runs by strategy, on the seeds where every strategy's run has finished (paired): seeds, how
    many ended at 0.9 or more (the target), mean final and AUC, and each seed's AUC minus ``baseline``'s."""
    held = [r for r in rows if r["role"] == "held out" and r["finished"]]
    names = list(dict.fromkeys(r["strategy"] for r in held))
    seeds = sorted(set.intersection(*({r["seed"] for r in held if r["strategy"] == s} for s in names))) if names else []
    by = {(r["strategy"], r["seed"]): r for r in held}
    out = []
    for s in names:
        runs = [by[s, k] for k in seeds]
        out.append({"strategy": s, "seeds": seeds, "at_target": sum(r["final"] >= 0.9 for r in runs),
                    "final": float(np.mean([r["final"] for r in runs])) if runs else None,
                    "auc": float(np.mean([r["auc"] for r in runs])) if runs else None,
                    "auc_minus_baseline": [r["auc"] - by[baseline, r["seed"]]["auc"] for r in runs]
                    if baseline in names and seeds else None})
    return out


def strategies_markdown(summary, baseline="future"):
    if not summary or not summary[0]["seeds"]:
        return ""
    seeds = ", ".join(map(str, summary[0]["seeds"]))
    lines = [f"| strategy, seeds {seeds} (finished by all) | at 0.9 or more | mean final | mean AUC | AUC minus "
             f"{baseline}'s, per seed |", "|---|---|---|---|---|"]
    for r in summary:
        diffs = "" if r["auc_minus_baseline"] is None else ", ".join(f"{d:+.3f}" for d in r["auc_minus_baseline"])
        lines.append(f"| {r['strategy']} | {r['at_target']} of {len(r['seeds'])} | {r['final']:.2f} | {r['auc']:.3f} | "
                     f"{diffs} |")
    return "\n".join(lines) + "\n"


def figure(rows):
    """Evaluation success against training steps, smoothed over WINDOW evaluations: a panel for the tuning runs (a
    colour per recipe), then one per strategy of the held-out runs (its colour, a line style per seed)."""
    import matplotlib.pyplot as plt

    panels = [("tuning", None)] if any(r["role"] == "tuning" for r in rows) else []
    panels += [("held out", s) for s in dict.fromkeys(r["strategy"] for r in rows if r["role"] == "held out")]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False, sharey=True)
    for ax, (role, strategy) in zip(axes[0], panels):
        runs = [r for r in rows if r["role"] == role and strategy in (None, r["strategy"])]
        for i, r in enumerate(runs):
            smooth = smoothed(np.array(r["eval_success"]))
            style = ({"label": f"seed {r['seed']}: {recipe_name(r['recipe'])}"} if role == "tuning" else
                     {"label": f"seed {r['seed']}", "color": COLOURS.get(strategy), "ls": ("-", "--", ":")[i % 3]})
            ax.plot(np.array(r["eval_steps"])[WINDOW - 1:], smooth, lw=1.6, **style)
        ax.axhline(0.9, color="gray", ls=":", lw=1)
        ax.set(title=f"{role} runs" + (f": {strategy}" if strategy else "") + f"\n(success at the last step, mean of "
               f"the last {WINDOW} evaluations)", xlabel="training environment steps", ylim=(-0.02, 1.02))
        ax.title.set_fontsize(10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9, loc="upper left")
    axes[0, 0].set_ylabel("FetchPush-v4: success rate, 10 noise-free episodes")
    fig.tight_layout()
    return fig


def main(argv=None):
    p = Parser(prog="python -m studies.fetch_push", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", help="run folders of python maxher.py --env FetchPush-v4")
    p.add_argument("--out", default="studies/results/fetch_push_runs", help="writes OUT.json and OUT.md")
    p.add_argument("--figure", default="docs/fetch_push_curves.png")
    args = p.parse_args(argv)
    probe_writable(p, "--out", args.out)
    if args.figure:
        probe_writable(p, "--figure", args.figure)
    rows = []
    for folder in args.folders:
        try:  # a plan of maxher.py: a dict listing each run once, each a valid RunConfig
            plan, configs = load_plan(folder, prefix=folder)
        except UsageError as err:
            p.error(str(err))
        if not str(plan.get("env", "")).startswith("Fetch"):
            p.error(f"{folder} holds runs of {plan.get('env')!r}, not of a Fetch env (50 steps an episode)")
        for cfg in configs:
            where = os.path.join(folder, cfg.strategy, f"seed{cfg.seed}")
            hist = load_saved(where)
            if hist is None or not len(hist["episode"]):  # not run yet, or its files missing or cut short
                continue
            try:
                RunConfig(**hist["config"])  # a run's config.json edited by hand (eval_every 0, say)
            except (TypeError, ValueError) as err:
                p.error(f"{os.path.join(where, 'config.json')}: {err}")
            rows.append(run_row(hist))
    if not rows:
        p.error("no run in " + ", ".join(args.folders) + " has a readable history (history.npz, config.json, "
                "summary.json) with an episode")
    rows.sort(key=lambda r: (r["role"] != "tuning", r["strategy"], r["seed"]))
    summary = strategies(rows)
    table = markdown(rows) + ("\n" + strategies_markdown(summary) if len(summary) > 1 else "")
    atomic_write_text(args.out + ".json", json_text({"runs": rows, "strategies": summary}))
    atomic_write_text(args.out + ".md", table)
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        save_figure(figure(rows), args.figure)
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(tooling.run_command("python -m studies.fetch_push", main))
