"""Figures beyond the core's (maxher.py: COLOURS, plot_curves, save_figure; the notebook's own).

    plot_trajectories(result, dim, walls)  noise-free evaluation episodes (python maxher.py --eval)
    draw_walls(ax, walls)                  a maze's walls
    palette_png, small_pngs_in_this_notebook   figures as 256-colour PNGs in a notebook
"""

import numpy as np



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
