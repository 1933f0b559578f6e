"""On a real benchmark: none / final / future / max / max-soft on Gymnasium-Robotics' PointMaze.

    pip install -r requirements-extra.txt
    python -m studies.maze --seeds 10     # train; write studies/results/maze.{json,md}, maze_goals.npz,
                                          # docs/maze_curves.png and docs/maze_goals.png
    python -m studies.maze --from studies/results/maze.json   # the tables and both figures again, no training
    python -m studies.maze --from studies/results/maze.json --record-goals   # and the goal figure's one run again
    python -m studies.maze --from studies/results/maze.json --add episode    # train max-soft's alpha = 0 control too
    python -m studies.maze --env PointMaze_Medium-v3 --strategies future max --episodes 200 --no-goals \
        --out studies/results/maze_medium    # the larger maze: maze_medium.*, docs/maze_medium_curves.png

Seeds 3000, 3001, ... (--seed0; never used for tuning; the maze defaults were checked on seed 100 only).
Per strategy, the statistics of sweep.py: episodes to 90% evaluation success (median, bootstrap
95% CI; a run that never gets there counts as episodes + 1), final success and AUC (means with
bootstrap CIs), Mann-Whitney p and the AUC difference against `future`, and max-soft against
`episode` when both ran.  Also the wall time per run.  The goal figure replays the first seed's
Max HER run in this process, recording each episode's chosen goal: the same numbers as the
study's run of that seed (the recorder only reads).
"""

import dataclasses
import os

import sys

import tooling

if __name__ == "__main__":
    tooling.front_door("python -m studies.maze")  # before NumPy is imported: one BLAS thread, a stop is one line

import numpy as np

import maxher
from maxher import COLOURS, DASHES, save_figure
from nets import atomic_write
from studies.sweep import (analyse, bootstrap_ci, load_saved, markdown, open_study, probe_writable, progress_path,
                           run_numbers, study_configs, study_parser, train_groups, write_results)
from tooling.checks import check_env, checked_train, make_env
from tooling.plots import draw_walls
from tooling.config import RunConfig

STRATEGIES = ("none", "final", "future", "max", "max-soft")
FIRST_SEED = 3000


def steps_to(hist, level, measure="eval_success"):
    """Environment steps of training when evaluation success (``measure``) first reached ``level``; None if never."""
    reached = np.flatnonzero(hist[measure] >= level)
    return float(np.cumsum(hist["train_length"])[reached[0]]) if len(reached) else None


def numbers(hist):
    """sweep.run_numbers, plus what the maze's and Fetch's tables and curves need: eval_success is the task's
    measure (maxher.METRICS; Fetch: success at the last step), eval_success_any the goal reached at any step."""
    out = run_numbers(hist)
    out.update(wall_time=float(hist["wall_time"][-1]) if len(hist["wall_time"]) else 0.0,
               eval_success=hist["eval_success"].tolist(), steps_to_90=steps_to(hist, 0.9),
               steps_to_95=steps_to(hist, 0.95), eval_success_any=hist["eval_success_any"].tolist(),
               steps_to_90_any=steps_to(hist, 0.9, "eval_success_any"), dtype=hist["config"]["dtype"])
    return out


def measure_line(env_id, runs):
    """Which success the tables and curves report for ``env_id``'s ``runs``: a Fetch env's success_at is "last"
    (tooling/gymgoal.py, maxher.METRICS), every other's "any"; runs saved before the last-step measure was
    recorded (they have no eval_success_any) measured any step.  Read from the id: --from builds no env."""
    if RunConfig(env=env_id).task == "fetch" and all("eval_success_any" in r for r in runs):
        return ("Success is `info[\"is_success\"]` at the last step of each of the 10 noise-free evaluation "
                "episodes, the field's measure (OpenAI baselines, Stable-Baselines3).")
    return "Success is the goal reached at some step of each of the 10 noise-free evaluation episodes."


def cost_lines(runs):
    """Wall time per run, by strategy: mean and range, in seconds."""
    lines = ["| strategy | wall time per run, mean [min-max] |", "|---|---|"]
    for s in dict.fromkeys(r["strategy"] for r in runs):
        t = [r["wall_time"] for r in runs if r["strategy"] == s]
        lines.append(f"| {s} | {np.mean(t):.0f} s [{min(t):.0f}-{max(t):.0f}] |")
    return lines


def steps_lines(runs):
    """Environment steps to 90% and 95% evaluation success, by strategy: median [min-max] over the seeds (a run that
    never got there counts as never, and "never" stands where it makes the median), and how many never did."""
    lines = ["| strategy | steps to 90% eval success, median [min-max] | steps to 95%, median [min-max] | never 95% |",
             "|---|---|---|---|"]

    def cell(values):
        v = np.array([np.inf if x is None else x for x in values])
        med, lo, hi = np.median(v), v.min(), v.max()
        show = lambda x: "never" if not np.isfinite(x) else f"{x:,.0f}"  # noqa: E731
        return f"{show(med)} [{show(lo)}-{show(hi)}]"

    for s in dict.fromkeys(r["strategy"] for r in runs):
        rs = [r for r in runs if r["strategy"] == s]
        never = sum(r["steps_to_95"] is None for r in rs)
        lines.append(f"| {s} | {cell([r['steps_to_90'] for r in rs])} | {cell([r['steps_to_95'] for r in rs])} | "
                     f"{never}/{len(rs)} |")
    return lines


def any_step_curve(run):
    """A run's evaluation success with the goal reached at any step: eval_success_any, or eval_success in runs saved
    before the last-step measure was recorded (which measured any step)."""
    return run.get("eval_success_any", run["eval_success"])


def against_lines(runs, other, label, rng):
    """AUC under the any-step measure (the one both studies recorded) of each strategy, here and in ``other`` (a saved
    study of the same env), over the seeds both ran: the mean of the per-seed differences (here - other) and its
    bootstrap 95% CI, resampling the seeds (the runs are paired by seed)."""
    theirs = {(r["strategy"], r["seed"]): r for r in other}
    lines = [f"AUC with success at any step, here against {label}, paired by seed:", "",
             f"| strategy | seeds | AUC here, mean | AUC {label}, mean | difference, mean [95% CI] |", "|---|---|---|---|---|"]
    for s in dict.fromkeys(r["strategy"] for r in runs):
        pairs = [(np.mean(any_step_curve(r)), np.mean(any_step_curve(theirs[s, r["seed"]])))
                 for r in runs if r["strategy"] == s and (s, r["seed"]) in theirs]
        if not pairs:
            continue
        here, there = np.array(pairs).T
        lo, hi = bootstrap_ci(here - there, np.mean, rng)
        lines.append(f"| {s} | {len(pairs)} | {here.mean():.3f} | {there.mean():.3f} | "
                     f"{np.mean(here - there):+.3f} [{lo:+.3f}, {hi:+.3f}] |")
    return lines


def plot_maze_curves(runs, title, last_step=False):
    """Evaluation success against training episode: mean over seeds, band = +-1 std.  ``last_step``: the runs'
    eval_success is is_success at the last step (Fetch's measure, measure_line), which the title says."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    for s in dict.fromkeys(r["strategy"] for r in runs):
        ys = np.array([r["eval_success"] for r in runs if r["strategy"] == s])
        x = np.arange(1, ys.shape[1] + 1)
        mean, std = ys.mean(axis=0), ys.std(axis=0)
        line, = ax.plot(x, mean, color=COLOURS.get(s), ls=DASHES.get(s, "-"), lw=1.8, label=f"{s} ({len(ys)} seeds)")
        ax.fill_between(x, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=line.get_color(),
                        alpha=0.15, lw=0)
    measure = "is_success at the last step" if last_step else "the goal reached"
    ax.set(xlabel="training episode", ylabel="success rate",
           title=f"{title}: noise-free evaluation success ({measure}; the latest evaluation at each episode)\n"
                 "(line: mean over seeds; band: +-1 std)")
    ax.title.set_fontsize(10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)  # beside the axes, off the data
    fig.tight_layout()
    return fig


def record_max_her_goals(cfg, env_factory=None):
    """Train ``cfg`` (strategy max) in this process, keeping each episode's achieved goals, desired
    goal, Max HER's chosen goal and its delta over the candidates.  Returns (records, history)."""
    records = []

    def spying(ep, ctx):
        g_new, delta = maxher.max_her_scores(ep, ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic)
        records.append({"ag": ep.ag, "goal": ep.goal, "chosen": g_new, "delta": delta})
        return maxher.relabel_max(ep, ctx)  # the same call as the study's run: the scores are recomputed

    maxher.STRATEGIES["max (recorded)"] = dataclasses.replace(maxher.STRATEGIES["max"], relabel=spying)
    try:
        hist = checked_train(dataclasses.replace(cfg, strategy="max (recorded)"), env_factory=env_factory)
    finally:
        del maxher.STRATEGIES["max (recorded)"]
    return records, hist


def plot_max_her_goals(records, walls, title, episodes=(1, 20, 100, 300)):
    """One panel per episode: the achieved path coloured by Max HER's delta, the desired goal and the chosen one."""
    import matplotlib.pyplot as plt

    episodes = [e for e in episodes if e <= len(records)]
    fig, axes = plt.subplots(1, len(episodes), figsize=(3.3 * len(episodes), 3.6))
    for ax, e in zip(np.atleast_1d(axes), episodes):
        r = records[e - 1]
        draw_walls(ax, walls)
        top = np.argsort(r["delta"])  # the largest delta drawn last, on top, where a path crosses itself
        path = r["ag"][1:][top]
        dots = ax.scatter(path[:, 0], path[:, 1], c=r["delta"][top], s=6, cmap="viridis")
        ax.plot(*r["ag"][0], "o", color="k", ms=5, label="start")
        ax.plot(*r["goal"], "*", color="tab:red", ms=13, label="desired goal g")
        ax.plot(*r["chosen"], "X", color="tab:orange", mec="k", ms=10, label="Max HER's g_new")
        fig.colorbar(dots, ax=ax, fraction=0.046, pad=0.03, label="delta(g^) of Eq. (10)")
        ax.set_title(f"episode {e}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{title}: the states an episode achieved, coloured by Max HER's delta; X marks the goal "
                 "it relabels the episode with", fontsize=9)
    fig.tight_layout()
    return fig


def goal_summary(records, radius=0.45):
    """Where Max HER's goal sits in its episode (j / T for g_new = ag[j]) and how often it is within
    ``radius`` (PointMaze's goal radius) of the desired goal: one line."""
    when = np.array([(np.argmax(r["delta"]) + 1) / len(r["delta"]) for r in records])
    near = np.mean([np.linalg.norm(r["chosen"] - r["goal"]) <= radius for r in records])
    return (f"Max HER's goals over the {len(records)} episodes of the recorded run: at j/T = {when.mean():.2f} on average, "
            f"{np.mean(when <= 0.1):.0%} in the first tenth of the episode and {np.mean(when > 0.9):.0%} in the last; "
            f"{near:.0%} within {radius} of the desired goal.")


def save_goals(records, path):
    """The recorded episodes as one .npz (episodes padded with NaN to the longest)."""
    n = max(len(r["ag"]) for r in records)
    pad = lambda x, m: np.concatenate([x, np.full((m - len(x),) + x.shape[1:], np.nan)])  # noqa: E731
    arrays = {"ag": np.stack([pad(r["ag"], n) for r in records]), "delta": np.stack([pad(r["delta"], n - 1) for r in records]),
              "goal": np.stack([r["goal"] for r in records]), "chosen": np.stack([r["chosen"] for r in records]),
              "length": np.array([len(r["delta"]) for r in records])}
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def load_goals(path):
    """What save_goals wrote, as records again."""
    with np.load(path) as z:
        return [{"ag": z["ag"][i, :T + 1], "delta": z["delta"][i, :T], "goal": z["goal"][i], "chosen": z["chosen"][i]}
                for i, T in enumerate(z["length"])]


def main(argv=None):
    p = study_parser("python -m studies.maze", "Goal strategies on Gymnasium-Robotics' PointMaze, over seeds.", 10,
                     FIRST_SEED, "studies/results/maze")
    p.add_argument("--env", default="PointMaze_UMaze-v3")
    p.add_argument("--strategies", nargs="+", default=list(STRATEGIES), choices=list(maxher.STRATEGIES),
                   help="must include future")
    p.add_argument("--figures", help="writes FIGURES_curves.png and FIGURES_goals.png (default: docs/ and OUT's name)")
    p.add_argument("--no-goals", action="store_true", help="skip the goal figure (one more Max HER run)")
    p.add_argument("--record-goals", action="store_true", help="with --from: record the goal figure's run anyway")
    p.add_argument("--add", nargs="+", default=[], metavar="STRATEGY", choices=list(maxher.STRATEGIES),
                   help="with --from: train these strategies too, on the saved seeds and episodes, and merge them")
    p.add_argument("--against", metavar="OTHER", help="with --from: compare each strategy's AUC (success at any step) "
                   "with a saved OTHER.json of the same env, paired by seed; kept in OUT.json, so later --from repeat it")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    if "future" not in args.strategies:
        p.error("--strategies must include future, the baseline")
    if (args.add or args.against) and not args.source:
        p.error(("--add" if args.add else "--against") + " needs --from")
    out = os.path.splitext(args.source)[0] if args.source else args.out
    saved = open_study(p, args, needs=("env",))
    probe_writable(p, "--figures", (args.figures or os.path.join("docs", os.path.basename(out))) + "_curves.png")
    if args.source:
        runs, seeds, env_id, seed0 = saved["runs"], saved["seeds"], saved["env"], saved.get("seed0", FIRST_SEED)
        base = RunConfig(env=env_id, episodes=max(r["episodes"] for r in runs))  # the saved study's episodes
        new = [s for s in args.add if s not in {r["strategy"] for r in runs}]  # trained here: the rest is rebuilt
        if new:  # the same seeds and episodes as the saved runs; listed in registry order
            configs = study_configs(base, new, range(seed0, seed0 + seeds))
            runs += train_groups({env_id: configs}, args.jobs, numbers, progress_path(out))[env_id]
            runs.sort(key=lambda r: list(maxher.STRATEGIES).index(r["strategy"]))
    else:
        seeds, env_id, seed0 = args.seeds, args.env, args.seed0
        base = RunConfig(env=env_id, episodes=args.episodes)
        try:
            check_env(make_env(base))  # a goal env of Gymnasium's API, before five runs fail one by one
        except ValueError as err:  # the extras are missing, the id is unknown, or it is not a goal env
            p.error(f"--env {env_id}: {err}" if not str(err).startswith(env_id) else str(err))
        configs = study_configs(base, args.strategies, range(seed0, seed0 + seeds))
        runs = train_groups({env_id: configs}, args.jobs, numbers, progress_path(out))[env_id]
    table = analyse({env_id: runs}, np.random.default_rng(0))
    text = measure_line(env_id, runs) + "\n\n" + markdown(table, seeds) + "\n" + \
        "\n".join(cost_lines(runs)) + "\n"
    if all("steps_to_95" in r for r in runs):  # studies saved before these were recorded lack them
        text += "\n" + "\n".join(steps_lines(runs)) + "\n"
    against = args.against or (saved.get("against") if args.source else None)
    if against:
        try:
            other = load_saved(against)
        except (OSError, ValueError) as err:
            p.error(f"--against {against}: {getattr(err, 'strerror', None) or err}")
        if other["env"] != env_id:
            p.error(f"--against {against}: its env is {other['env']}, this study's {env_id}")
        text += "\n" + "\n".join(against_lines(runs, other["runs"], os.path.splitext(os.path.basename(against))[0],
                                              np.random.default_rng(0))) + "\n"
    figures = args.figures or os.path.join("docs", os.path.basename(out))
    os.makedirs(os.path.dirname(figures) or ".", exist_ok=True)
    saved = {"env": env_id, "seeds": seeds, "runs": runs, "table": table}
    if seed0 != FIRST_SEED:
        saved["seed0"] = seed0
    if against:
        saved["against"] = against
    trained = not args.source or bool(new)
    write_results(out, saved, text, trained)  # before the goal figure's run: nothing trained is lost if it is stopped
    save_figure(plot_maze_curves(runs, env_id, last_step="last step" in measure_line(env_id, runs)),
                figures + "_curves.png")
    goals = out + "_goals.npz"  # Max HER's goals in the first seed's run
    if (not args.source or args.record_goals) and "max" in args.strategies and not args.no_goals:
        records, _ = record_max_her_goals(dataclasses.replace(base, strategy="max", seed=seed0))
        save_goals(records, goals)
    if os.path.exists(goals) and not args.no_goals:
        records, walls = load_goals(goals), make_env(RunConfig(env=env_id)).walls()
        save_figure(plot_max_her_goals(records, walls, env_id), figures + "_goals.png")
        write_results(out, saved, text + "\n" + goal_summary(records) + "\n", trained)


if __name__ == "__main__":
    sys.exit(tooling.run_command("python -m studies.maze", main))
