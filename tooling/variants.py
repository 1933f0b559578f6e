"""Beyond the paper: variants of Bellman-error goal selection (studies/README.md, "Beyond the paper"), registered
into maxher.STRATEGIES when this module is imported (tooling/config.py imports it).

    max-soft      k goals per transition, P(goal) proportional to delta(goal)^alpha (RunConfig.alpha)
    max-future    per transition, the future candidate of largest squared Bellman error
    future+max    future's k goals, plus the episode once more with Max HER's goal
"""

import numpy as np

import maxher
from maxher import Strategy, max_her_scores, relabel_future, relabel_max, squared_bellman_errors


def relabel_max_soft(ep, ctx):
    """Max-soft: k goals per transition, each ag[j] with probability proportional to delta(ag[j])^alpha.

    Prioritized replay's idea applied to goals: alpha = 0 is `episode`, alpha -> infinity is Max HER.  No
    importance weights: the critic is conditioned on the goal, and in these deterministic tasks the choice of goals
    changes where it is accurate, not any (s, a, g)'s target (studies/README.md, "Beyond the paper").
    """
    _, delta = max_her_scores(ep, ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic, poll=ctx.poll)
    top = delta.max()
    p = (delta / top) ** ctx.cfg.alpha if top > 0 else np.ones(ep.T)  # scaled by the max: no overflow
    t = np.repeat(np.arange(ep.T), ctx.k)
    j = ctx.rng.choice(ep.T, size=len(t), p=p / p.sum()) + 1
    return t, ep.ag[j]


def relabel_max_future(ep, ctx):
    """Max-future: per transition, k future candidates drawn as `future` draws them, keeping the one of largest
    squared Bellman error for that transition (close to Hindsight Goal Ranking, Luu & Yoo 2019).  Unweighted.
    """
    t = np.repeat(np.arange(ep.T), ctx.k)
    j = ctx.rng.integers(t + 1, ep.T + 1)  # as in relabel_future: never looks backwards
    err = squared_bellman_errors(ep, t, ep.ag[j], ctx.agent, ctx.env, ctx.gamma, ctx.bounds, ctx.terminal, ctx.critic)
    best = j.reshape(ep.T, ctx.k)[np.arange(ep.T), err.reshape(ep.T, ctx.k).argmax(axis=1)]
    return np.arange(ep.T), ep.ag[best]


def relabel_future_max(ep, ctx):
    """Future + max: future's k goals per transition, plus the episode once more with Max HER's goal (coverage plus
    the goal the critic is most wrong about, as curriculum-guided HER trades proximity against diversity).
    """
    t1, g1 = relabel_future(ep, ctx)
    t2, g2 = relabel_max(ep, ctx)
    return np.concatenate([t1, t2]), np.concatenate([g1, g2])


USES_ALPHA = ("max-soft",)  # the strategies that read RunConfig.alpha (the command line refuses --alpha otherwise)
VARIANTS = {
    "max-soft": Strategy(relabel_max_soft, goals=lambda k: k, uses_k=True,
                         scored_pairs=maxher.STRATEGIES["max"].scored_pairs),
    "max-future": Strategy(relabel_max_future, goals=lambda k: 1, uses_k=True, scored_pairs=lambda T, k: T * k),
    "future+max": Strategy(relabel_future_max, goals=lambda k: k + 1, uses_k=True,
                           scored_pairs=maxher.STRATEGIES["max"].scored_pairs),
}
maxher.STRATEGIES.update(VARIANTS)  # after the paper's six: the registry's order is the tables' and figures'
maxher.COLOURS.update({"max-soft": "#000000", "max-future": "#56B4E9", "future+max": "#A08C00"})  # Okabe and Ito's
# (but future+max's yellow, #F0E442, darkened: on white it could hardly be seen)
maxher.DASHES.update({"max-soft": "-", "max-future": (0, (4, 1, 1, 1)), "future+max": (0, (2, 3))})
