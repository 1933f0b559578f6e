"""What studies/beyond_the_paper.ipynb calls to watch Max HER at work (section 8 of the study).

    probe_max_her(dim, seeds, ...)    which goals Max HER picks, and how stale its scores get
    figure(probe)                     the probe's records drawn: a row per task

None of it is the algorithm: it registers a strategy that does what max does and records as it goes.
"""

import dataclasses

import numpy as np

from maxher import COLOURS, STRATEGIES, Config, max_her_scores, train


def probe_max_her(dim, seeds, episodes):
    """Train Max HER on each seed and record, for every episode, which goal it picked and how stale its scores
    get: the pick's time j/T in its episode and its kind (first, middle, wall, last state), its distance to the
    true goal and to the start, whether the episode reached its goal, and, from the second episode on, the
    Spearman rho between the previous episode's scores and the same episode scored again by the newer critic,
    and whether the arg max stayed.  The runs are the study's own (the probe only reads)."""
    from studies.sweep import spearman

    records = []
    for seed in seeds:
        previous = {}

        def relabel_max_probe(ep, ctx):
            g_new, delta = max_her_scores(ep, ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic)
            j = int(np.argmax(delta)) + 1
            box = ctx.env.observation_space["achieved_goal"]
            kind = ("first" if j == 1 else "last" if j == ep.T else
                    "wall" if np.any(np.isin(ep.ag[j], [box.low[0], box.high[0]])) else "middle")
            rec = {"seed": seed, "time": j / ep.T, "kind": kind, "to goal": float(np.linalg.norm(ep.ag[j] - ep.goal)),
                   "from start": float(np.linalg.norm(ep.ag[j] - ep.ag[0])),
                   "reached": bool(ctx.env.compute_terminated(ep.ag[-1], ep.goal, {}))}
            if previous:  # the previous episode, scored again by today's critic
                _, again = max_her_scores(previous["ep"], ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal,
                                          ctx.critic)
                rec["rho"] = spearman(previous["delta"], again)
                rec["same pick"] = int(np.argmax(again)) == int(np.argmax(previous["delta"]))
            previous.update(ep=ep, delta=delta)
            records.append(rec)
            return np.arange(ep.T), np.repeat(g_new[None], ep.T, axis=0)

        STRATEGIES["max-probe"] = dataclasses.replace(STRATEGIES["max"], relabel=relabel_max_probe)
        try:
            train(Config(dim=dim, strategy="max-probe", seed=seed, episodes=episodes, n_eval=0))
        finally:
            del STRATEGIES["max-probe"]
    return records


def figure(probe):
    """{dim: probe_max_her's records} drawn, a row per task: when the picked goal was reached in its episode (episodes
    that reached their goal, and those that missed it), the mean Spearman rho over the seeds by episode, and where the
    picks lie (distance from the start against distance to the true goal, a dot per episode)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(probe), 3, figsize=(13, 3.3 * len(probe)), squeeze=False)
    for row, (d, recs) in zip(axes, probe.items()):
        for reached, style in ((True, dict(alpha=0.6, label="goal reached")),
                               (False, dict(histtype="step", lw=1.8, color=COLOURS["future"], label="goal missed"))):
            row[0].hist([r["time"] for r in recs if r["reached"] == reached], bins=20, range=(0, 1),
                        **{"color": COLOURS["max"], **style})
        seeds = len({r["seed"] for r in recs})
        rho = np.reshape([r.get("rho", np.nan) for r in recs], (seeds, -1))[:, 1:]  # episode 1 has no predecessor
        # rho is undefined (NaN) after a one-step episode (a single candidate scored again: no ranking): the mean is
        # over the seeds that have it
        defined = np.isfinite(rho).sum(axis=0)
        mean = np.where(defined > 0, np.nansum(rho, axis=0) / np.maximum(defined, 1), np.nan)
        row[1].plot(np.arange(2, rho.shape[1] + 2), mean, color=COLOURS["max"])
        row[2].scatter([r["from start"] for r in recs], [r["to goal"] for r in recs], s=5, color=COLOURS["max"],
                       alpha=0.4)
        row[0].set(ylabel="episodes", title=f"{d}D: when Max HER's goal was reached")
        row[0].legend(fontsize=10)
        row[1].set(ylabel=f"Spearman rho (mean of the {seeds} seeds' defined)",
                   title=f"{d}D: stability of the delta ranking, one episode later")
        row[2].set(ylabel="distance to the true goal", title=f"{d}D: where the picks lie (a dot per episode)")
    axes[-1, 0].set_xlabel("time of the chosen goal in its episode (j / T)")
    axes[-1, 1].set_xlabel("training episode")
    axes[-1, 2].set_xlabel("distance of the pick from the start")
    fig.tight_layout()
    return fig
