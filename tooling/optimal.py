"""The right answer for the point tasks: the optimal Q*(s, a, g), computed two independent ways.

    q_star(env, s, a, g, gamma)     closed form, vectorised: (B, dim) each -> (B,)
    min_steps(env, s, g)            the fewest steps from s to within the tolerance of g
    value_iteration(env, n)         V* and the fewest steps on a grid, by dynamic programming
    evaluation_grid(env, ...)       a fixed grid of (s, a, g) points to measure a critic on

The tasks are deterministic: s' = clip(s + clip(a, -1, 1) dt) to the box, -1 per step,
+100 on the step that ends within the tolerance (which is terminal).  Each step moves every
coordinate by at most dt, so from s the fewest steps to the goal disc is

    m(s, g) = ceil(d(s, g) / dt),  d = the L-infinity distance from s to the disc ||x - g|| <= tol
(at a tie, where d / dt is a whole number, the rim is reached in real numbers, and the env's
float steps decide whether it is reached in floats: min_steps)

(the walls never help: the box is convex and holds g).  Reaching in m steps is worth
V*(s) = 100 gamma^(m-1) - (1 - gamma^(m-1)) / (1 - gamma), which falls as m grows, so the
optimal policy reaches as soon as it can, and

    Q*(s, a, g) = 100                      if s' is within the tolerance of g,
                = -1 + gamma V*(s', g)     otherwise.

The time limit does not enter: the critic has no time input and its target bootstraps
through a truncation (it is not terminal), so what it estimates is this infinite-horizon Q*.
"""

import numpy as np


def linf_distance_to_disc(s, g, tol):
    """min over ||x - g||_2 <= tol of ||s - x||_inf, for (B, dim) arrays: (B,).

    The L-inf ball of radius r around s reaches the disc once the Euclidean distance from g to
    that square is <= tol; that distance falls as r grows, so r is found by bisection (60
    halvings: exact to far below the float grid of the task).
    """
    gap = np.abs(np.asarray(s, dtype=np.float64) - np.asarray(g, dtype=np.float64))  # (B, dim)
    lo, hi = np.zeros(len(gap)), gap.max(axis=1)
    for _ in range(60):
        r = (lo + hi) / 2
        inside = np.sqrt((np.maximum(gap - r[:, None], 0.0) ** 2).sum(axis=1)) <= tol
        hi, lo = np.where(inside, r, hi), np.where(inside, lo, r)
    reached = np.sqrt((gap ** 2).sum(axis=1)) <= tol
    return np.where(reached, 0.0, hi)


def min_steps(env, s, g, floats=True):
    """The fewest steps from each s (B, dim) to within the tolerance of g (B, dim): (B,) integers >= 1.

    In real numbers m = ceil(d / dt), and where d / dt is a whole number n the n-th step lands on
    the rim of the disc, which counts as reached (``floats=False``: value_iteration's answer).  In
    the env's float arithmetic that landing is decided by rounding, so by default (``floats=True``,
    what the env does) a tie -- d / dt within float noise of n -- takes the n steps as the env
    takes them and asks the env whether they reach.  A start already within the tolerance still
    needs one step (the episode only ends on a step).
    """
    s, g = np.asarray(s, dtype=np.float64), np.asarray(g, dtype=np.float64)
    d = linf_distance_to_disc(s, g, env.tolerance)
    ratio = d / env.dt
    n = np.round(ratio)
    tie = (np.abs(ratio - n) <= 1e-9 * np.maximum(1.0, n)) & (n >= 1)
    m = np.where(tie, n, np.ceil(ratio))
    if floats and tie.any():  # n steps reach the rim in real numbers: do the env's float steps?
        m[tie] = np.where(reaches_in(env, s[tie], g[tie], d[tie], n[tie].astype(int)), n[tie], n[tie] + 1)
    return np.maximum(1, m).astype(int)


def reaches_in(env, s, g, d, n):
    """Whether n steps of s' = clip(s + a dt) from s, straight at the point of the disc nearest in the
    L-inf sense (p = s + clip(g - s, -d, d)), end within the tolerance, in the env's float arithmetic."""
    gap = g - s
    p = s + np.clip(gap, -d[:, None], d[:, None])
    binding = np.abs(gap) >= d[:, None]  # these coordinates must move at full speed every step
    a = np.where(binding, np.sign(gap), (p - s) / (n[:, None] * env.dt))
    pos = s.copy()
    for step in range(int(n.max())):
        moving = step < n
        pos[moving] = next_state(env, pos[moving], a[moving])
    return env.compute_terminated(pos, g, {})


def value_of_steps(m, gamma, goal_reward=100.0, step_reward=-1.0):
    """The return of reaching the goal in m steps: m - 1 steps of step_reward, then goal_reward."""
    m = np.asarray(m, dtype=np.float64)
    return step_reward * (1 - gamma ** (m - 1)) / (1 - gamma) + goal_reward * gamma ** (m - 1)


def next_state(env, s, a):
    """s' = clip(s + clip(a, -1, 1) dt) to the box, for (B, dim) arrays."""
    box = env.observation_space["observation"]
    return np.clip(s + np.clip(a, -1.0, 1.0) * env.dt, box.low, box.high)


def q_star(env, s, a, g, gamma, floats=True):
    """Q*(s, a, g) in closed form for (B, dim) arrays: (B,).  ``floats``: as in min_steps."""
    s2 = next_state(env, np.asarray(s, dtype=np.float64), np.asarray(a, dtype=np.float64))
    reached = env.compute_terminated(s2, g, {})
    m = min_steps(env, s2, g, floats)
    later = env.step_reward + gamma * value_of_steps(m, gamma, env.goal_reward, env.step_reward)  # Eq. (1) for Q*
    return np.where(reached, env.goal_reward, later)  # Q*(s, a) = r + gamma max_a' Q*(s', a'), Eq. (1)


def value_iteration(env, n, gamma, goal=None, sweeps=None):
    """V* and the fewest steps by dynamic programming on a grid, independent of the closed form.

    The box is cut into cells of side h = dt / n, the actions are the multiples of 1/n in
    [-1, 1] per coordinate, so every s' = s + a dt of a grid point is a grid point; the goal
    is the grid point nearest the centre unless given.  Returns (grid axis (K,), V (K,) or
    (K, K), steps likewise, goal).  On the grid the robot can only land on grid points, so its
    fewest steps can exceed the continuous m(s, g) (never undercut it).
    """
    box = env.observation_space["observation"]
    h = env.dt / n
    K = int(round((box.high[0] - box.low[0]) / h)) + 1
    axis = box.low[0] + h * np.arange(K)
    dim = env.dim
    goal = np.full(dim, axis[K // 2]) if goal is None else np.asarray(goal, dtype=np.float64)
    mesh = np.stack(np.meshgrid(*[axis] * dim, indexing="ij"), axis=-1).reshape(-1, dim)  # (K^dim, dim)
    at_goal = env.compute_terminated(mesh, np.broadcast_to(goal, mesh.shape), {})
    shifts = np.stack(np.meshgrid(*[np.arange(-n, n + 1)] * dim, indexing="ij"), axis=-1).reshape(-1, dim)
    index = np.stack(np.meshgrid(*[np.arange(K)] * dim, indexing="ij"), axis=-1).reshape(-1, dim)
    # successor of every (state, action): the grid index after the move, clipped at the walls
    succ = np.clip(index[:, None, :] + shifts[None, :, :], 0, K - 1)  # (K^dim, A, dim)
    flat_succ = np.ravel_multi_index(tuple(np.moveaxis(succ, -1, 0)), (K,) * dim)  # (K^dim, A)
    reach = at_goal[flat_succ]  # the move lands within the tolerance: +100, terminal
    steps = np.full(len(mesh), np.inf)
    steps_next = np.where(reach.any(axis=1), 1.0, np.inf)
    for _ in range(sweeps or 10 * K):  # Bellman backups of "fewest steps" until nothing changes
        steps, steps_next = steps_next, np.where(reach.any(axis=1), 1.0, 1.0 + steps_next[flat_succ].min(axis=1))
        if np.array_equal(steps, steps_next):
            break
    V = np.where(np.isfinite(steps), value_of_steps(np.where(np.isfinite(steps), steps, 1), gamma,
                                                      env.goal_reward, env.step_reward),
                 env.step_reward / (1 - gamma))
    shape = (K,) * dim
    return axis, V.reshape(shape), steps.reshape(shape), goal


def evaluation_grid(env, n_states, n_actions, n_goals):
    """A fixed grid of (s, a, g) points over the task: three (B, dim) arrays."""
    box = env.observation_space["observation"]
    dim = env.dim

    def points(lo, hi, k):
        axis = np.linspace(lo, hi, k)
        return np.stack(np.meshgrid(*[axis] * dim, indexing="ij"), axis=-1).reshape(-1, dim)

    s, a, g = points(box.low[0], box.high[0], n_states), points(-1.0, 1.0, n_actions), points(box.low[0] * 0.8,
                                                                                            box.high[0] * 0.8, n_goals)
    S, A, G = (np.repeat(s, len(a) * len(g), axis=0), np.tile(np.repeat(a, len(g), axis=0), (len(s), 1)),
               np.tile(g, (len(s) * len(a), 1)))
    return S, A, G
