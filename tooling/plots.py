"""Figures of runs: the paper's Fig. 1-4 over seeds, and the trajectories of a trained agent.

    COLOURS                                one colour per strategy, in every figure
    plot_curves(groups, title, dim)        {strategy: [history, ...]} -> Fig. 1-4, mean and band over seeds
    plot_trajectories(result, dim, walls)  noise-free evaluation episodes (python maxher.py --eval)
    save_figure(fig, path)                 PNG, written atomically
"""

import warnings

import numpy as np

from tooling import atomic_write
from tooling.runs import run_notes

# One colour per strategy in every figure of the project (notebook, READMEs, studies); others take the cycle.
COLOURS = {"none": "tab:gray", "final": "tab:blue", "future": "tab:orange", "episode": "tab:green",
           "random": "tab:brown", "max": "tab:red", "max-soft": "tab:purple", "max-future": "tab:pink",
           "future+max": "tab:olive"}

PANELS = (("eval_success", "success rate, 10 noise-free evaluation episodes", "success rate", 1, 1),
          ("eval_return", "average return, 10 evaluation episodes", "return", 2, 1),
          ("train_success_last10", "success rate, last 10 training episodes", "success rate", 3, 2),
          ("train_return_last10", "average return, last 10 training episodes", "return", 4, 2))
# (history key, title, y label, the paper's figure number, the task that figure is of): the paper
# shows the evaluation measure only for 1D (Fig. 1-2) and the training measure only for 2D (Fig. 3-4).


def plot_curves(groups, title="", dim=None):
    """Fig. 1-4 for {strategy: [history, ...]}: mean over seeds, band = +-1 std (clipped to the data's range).

    Runs of different lengths (one that diverged or was interrupted) are padded
    with NaN, so the mean at each episode is over the runs that got there; an x
    marks where a diverged run stopped.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for ax, (key, label, ylabel, figure, paper_dim) in zip(axes.ravel(), PANELS):
        tag = f" (the paper's Fig. {figure})" if dim == paper_dim else " (not in the paper for this task)"
        label = label + (tag if dim else "")
        for strategy, hists in groups.items():
            n = max(len(h[key]) for h in hists)
            if n == 0:
                continue
            ys = np.full((len(hists), n), np.nan)
            for row, h in zip(ys, hists):
                row[:len(h[key])] = h[key]
            x = np.arange(1, n + 1)
            with warnings.catch_warnings():  # all-NaN columns (before a full window) are fine
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)
                lo, hi = np.nanmin(ys), np.nanmax(ys)  # keep the band within the values the seeds took
            notes = run_notes(hists)
            line, = ax.plot(x, mean, color=COLOURS.get(strategy), lw=1.6,
                            label=f"{strategy} ({len(hists)} seeds{', ' + notes if notes else ''})")
            ax.fill_between(x, np.clip(mean - std, lo, hi), np.clip(mean + std, lo, hi),
                            color=line.get_color(), alpha=0.1, lw=0)  # light: overlapping bands stay apart
            for h in hists:
                if h["diverged"] and len(h[key]):
                    ax.plot(len(h[key]), h[key][-1], "x", color=line.get_color(), ms=8)
        ax.set_title(label, fontsize=9)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("training episode")
    if axes[0, 0].lines:
        axes[0, 0].legend(fontsize=8)
    marked = any(h["diverged"] for hists in groups.values() for h in hists)
    fig.suptitle(title + "  (line: mean over seeds; band: +-1 std" + ("; x: a run that diverged)" if marked else ")"),
                 fontsize=10)
    fig.tight_layout()
    return fig


def save_figure(fig, path):
    """Write a matplotlib figure as PNG, atomically."""
    import matplotlib.pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=90))
    plt.close(fig)


def task_label(cfg):
    """'1D', '2D' (the paper's tasks) or the Gymnasium env id."""
    return f"{cfg.dim}D" if cfg.env == "point" else cfg.env


def draw_walls(ax, walls):
    """A maze's wall cells (GoalEnvAdapter.walls()) as grey squares; the axes fitted to the maze."""
    import matplotlib.patches as patches

    centres, size = walls
    for x, y in centres:
        ax.add_patch(patches.Rectangle((x - size / 2, y - size / 2), size, size, color="0.8", lw=0))
    lo, hi = centres.min(axis=0) - size / 2, centres.max(axis=0) + size / 2
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal")


def plot_trajectories(result, dim, walls=None):
    """Noise-free evaluation episodes: 1D position against time; 2D paths to the goal (in a maze: among
    its ``walls``, see draw_walls)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    if walls is not None:
        draw_walls(ax, walls)
    for path, goal in zip(result["paths"], result["goals"]):
        if dim == 1:
            line, = ax.plot(np.arange(len(path)), path[:, 0])
            ax.axhline(goal[0], color=line.get_color(), ls=":", lw=1)
        else:
            line, = ax.plot(path[:, 0], path[:, 1])
            ax.plot(*path[0], "o", color=line.get_color(), ms=4)
            ax.plot(*goal, "*", color=line.get_color(), ms=10)
    if dim == 1:
        ax.set(xlabel="step", ylabel="position", title="position against time (dotted: goal)")
    else:
        ax.set(xlabel="x", ylabel="y", title="paths from start (o) to goal (*)")
        if walls is None:
            ax.set(xlim=(-1.5, 1.5), ylim=(-1.5, 1.5), aspect="equal")
    fig.tight_layout()
    return fig



def median_run(hists):
    """The run whose final evaluation success (mean of its last 10 episodes) is its group's median: a typical run."""
    order = np.argsort([np.mean(h["eval_success"][-10:]) for h in hists], kind="stable")
    return hists[order[len(hists) // 2]]


def landscape_grid(groups, dim, episodes, strategies):
    """Fig. 5 (1D) or Fig. 6 (2D) from each strategy's median run: a row per strategy, a column per episode.

    2D: Q(s = [x, y], a = 0, g = 0), as the paper draws it.  1D: Q(s, a, g = 0) - Q(s, 0, 0), the effect of
    the action alone; Q itself changes with s far more than with a (one step moves s by 0.1 on a line 10
    long), so at its own colour scale the paper's Fig. 5 shows only vertical bands.
    """
    import matplotlib.pyplot as plt

    rows = [median_run(groups[s]) for s in strategies]
    fig, axes = plt.subplots(len(rows), len(episodes), figsize=(2.6 * len(episodes), 2.1 * len(rows)),
                             sharex=True, sharey=True, squeeze=False)
    for row, hist in zip(axes, rows):
        snaps = hist["q_snapshots"]
        xs, ys = snaps["axes"]
        for ax, e in zip(row, episodes):
            k = int(np.argmin(np.abs(snaps["episode"] - e)))
            q = snaps["q"][k]
            if dim == 1:  # rows are actions: subtract the row of a = 0
                q = q - q[np.argmin(np.abs(ys))][None, :]
            style = dict(cmap="RdBu_r", vmin=-3, vmax=3) if dim == 1 else dict(cmap="viridis", vmin=-50, vmax=100)
            image = ax.imshow(q, origin="lower", extent=(xs[0], xs[-1], ys[0], ys[-1]), aspect="auto", **style)
            ax.set_title(f"{hist['config']['strategy']} (seed {hist['config']['seed']}), ep. {snaps['episode'][k]}",
                         fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("s" if dim == 1 else "x")
    for ax in axes[:, 0]:
        ax.set_ylabel("a" if dim == 1 else "y")
    fig.suptitle("Fig. 5 redrawn: Q(s, a, g=0) - Q(s, 0, 0), the action's effect" if dim == 1
                 else "Fig. 6: Q(s=[x, y], a=0, g=0)")
    fig.tight_layout()
    fig.colorbar(image, ax=axes, shrink=0.6, label="Q(s, a, 0) - Q(s, 0, 0)" if dim == 1
                 else "Q (colour range -50 to 100, the attainable range)")
    return fig


def palette_png(fig, dpi=None):
    """A figure as PNG bytes with at most 256 colours (Pillow's quantiser): for a line plot the same picture
    at about a third of the size of matplotlib's RGBA PNG."""
    import io

    from PIL import Image

    raw = io.BytesIO()
    fig.savefig(raw, format="png", dpi=dpi, bbox_inches="tight")
    out = io.BytesIO()
    Image.open(raw).convert("RGB").quantize(colors=256).save(out, format="PNG", optimize=True)
    return out.getvalue()


def small_pngs_in_this_notebook():
    """Show every matplotlib figure of the running IPython kernel as a palette PNG (palette_png): a notebook's
    saved figures then take a third of the space, so it stays small to commit and review."""
    import matplotlib.pyplot as plt
    from IPython import get_ipython
    from matplotlib.figure import Figure

    plt.close(plt.figure())  # load the inline backend now: it registers its own PNG formatter when it loads
    get_ipython().display_formatter.formatters["image/png"].for_type(Figure, palette_png)
