"""Speed and memory of maxher, measured (not tested).

    python -m studies.benchmark          # prints a table, writes studies/results/benchmark.json
    python -m studies.benchmark --quick  # fewer repeats, for a smoke run

Every timing is ``time.perf_counter`` over repeated runs after a warm-up; the
table reports medians.  What is measured:

1. training throughput (environment steps per second, each with its one
   optimisation step), 1D and 2D, for ``future`` and ``max``;
2. Max HER goal selection per episode: the batched scorer against a plain double
   loop over candidates and transitions, for T = 25, 50, 100, 200;
3. Max HER's share of a run's wall time, against ``future``'s;
4. a seed sweep's wall time with 1 worker and with 2;
5. peak memory of a default run and of Max HER scoring at the largest T;
6. the optimisations kept in the code, each against its plain form: reused
   gradient buffers (backward's ``out=``), as a share of a training step; and
   MLP.forward's in-place bias and activation, on Max HER at the maze's T and on
   a 2D optimisation step;
7. if PyTorch is importable: the same training loop with PyTorch networks
   (CPU, one thread, same sizes and batch) as a baseline.  Never a dependency;
8. Max HER per episode at PointMaze's T = 300 with the maze's networks: in
   batches of maxher.MAX_HER_ROWS pairs (as train does) against all 90,000 pairs
   in one batch, time and peak memory; on the real maze's rewards if the optional
   extras are installed, else on a NumPy copy of them;
9. with the extras: what the maze defaults cost, an optimisation step with the
   maze's networks (2 x 64, batch 128) against OpenAI baselines' size (3 x 256,
   batch 256), and one evaluation against a training episode.

``--against [REV]`` measures only issue 21's targets: the README's commands here
against commit REV (default 6cfff53), each pair run alternately, back to back, and
with the extras a maze Max HER run against a future run, then and now; written to
studies/results/against.json.
"""

import json
import multiprocessing
import os
import platform
import statistics
import sys
import time
import tracemalloc

import tooling

if __name__ == "__main__":
    tooling.front_door("python -m studies.benchmark")  # before NumPy is imported: one BLAS thread, a stop is one line

import numpy as np

import maxher
from maxher import Agent, Episode, Parser, max_her_scores, policy, q_value, train
from nets import atomic_write_text
from studies.sweep import probe_writable
from tooling import gymgoal, json_text, recipe
from tooling.checks import checked_train, make_env
from tooling.config import RunConfig
from tooling.runs import run_many


def median_time(fn, repeats, warmup=1):
    """Median wall time of fn() over ``repeats`` calls, after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def throughput(cfg, repeats):
    """Environment steps per second of train(cfg) (evaluation off: it is not training)."""
    steps = []

    def run():
        steps.append(train(cfg)["train_length"].sum())

    seconds = median_time(run, repeats)
    return float(np.median(steps)) / seconds


# ----------------------------------------------------------------------------
# Max HER: batched scorer against the plain double loop
# ----------------------------------------------------------------------------
def random_episode(T, rng, dim=2):
    pos = np.clip(np.cumsum(rng.uniform(-0.1, 0.1, size=(T + 1, dim)), axis=0), -1.5, 1.5)
    return Episode(pos, pos.copy(), rng.uniform(-1, 1, size=(T, dim)), rng.uniform(-1.5, 1.5, dim))


def max_her_double_loop(ep, agent, env, gamma, bounds):
    """Max HER scored one (candidate, transition) pair at a time: what the batch replaces."""
    delta = np.zeros(ep.T)
    for i in range(ep.T):
        g = ep.ag[i + 1][None]
        for t in range(ep.T):
            r = env.compute_reward(ep.ag[t + 1], g[0], {})
            done = float(env.compute_terminated(ep.ag[t + 1], g[0], {}))
            y = maxher.bellman_target(agent, np.array([r]), ep.obs[t + 1][None], g, np.array([done]),
                                      gamma, bounds)
            q, _ = q_value(agent.critic, ep.obs[t][None], ep.actions[t][None], g)
            delta[i] += (q[0] - y[0]) ** 2
    return ep.ag[1 + np.argmax(delta)], delta


def max_her_rows(lengths, repeats):
    cfg = RunConfig(dim=2).resolved()
    env = make_env(cfg)
    agent = Agent(2, 2, 2, cfg, np.random.default_rng(0))
    bounds = maxher.target_bounds(cfg, env.reward_range)
    rows = []
    for T in lengths:
        ep = random_episode(T, np.random.default_rng(T))
        batched = median_time(lambda: max_her_scores(ep, agent, env, cfg.gamma, bounds), repeats)
        loop_repeats = max(1, repeats // 3) if T <= 100 else 1
        loop = median_time(lambda: max_her_double_loop(ep, agent, env, cfg.gamma, bounds), loop_repeats, 0)
        same = np.allclose(max_her_scores(ep, agent, env, cfg.gamma, bounds)[1],
                           max_her_double_loop(ep, agent, env, cfg.gamma, bounds)[1], rtol=1e-10)
        rows.append({"T": T, "batched_ms": 1e3 * batched, "double_loop_ms": 1e3 * loop,
                     "speedup": loop / batched, "batched_us_per_pair": 1e6 * batched / T ** 2,
                     "agree": bool(same)})
    return rows


# ----------------------------------------------------------------------------
# PyTorch baseline: the same loop with torch networks, written plainly
# ----------------------------------------------------------------------------
def torch_throughput(cfg, repeats):
    """Steps per second of the training loop with PyTorch networks, or None without torch."""
    try:
        import torch
    except ImportError:
        return None
    torch.set_num_threads(1)
    cfg = cfg.resolved()

    def run():
        env = make_env(cfg)
        rng = np.random.default_rng(cfg.seed)
        torch.manual_seed(cfg.seed)
        d, h = cfg.dim, cfg.hidden
        actor = torch.nn.Sequential(torch.nn.Linear(2 * d, h), torch.nn.ReLU(), torch.nn.Linear(h, d),
                                    torch.nn.Tanh()).double()
        critic = torch.nn.Sequential(torch.nn.Linear(3 * d, h), torch.nn.ReLU(),
                                     torch.nn.Linear(h, 1)).double()
        actor_targ, critic_targ = [torch.nn.Sequential(*[type(m)(*([m.in_features, m.out_features]
                                   if isinstance(m, torch.nn.Linear) else [])) for m in net]).double()
                                   for net in (actor, critic)]
        actor_targ.load_state_dict(actor.state_dict())
        critic_targ.load_state_dict(critic.state_dict())
        opt_a = torch.optim.Adam(actor.parameters(), lr=cfg.lr_actor)
        opt_q = torch.optim.Adam(critic.parameters(), lr=cfg.lr_critic)
        buf = maxher.ReplayBuffer(d, d, d, cfg.buffer_size)
        lo, hi = maxher.target_bounds(cfg, env.reward_range)
        eps, steps = cfg.eps_start, 0
        obs, _ = env.reset(seed=cfg.seed)
        for episode in range(cfg.episodes):
            obs = obs if episode == 0 else env.reset()[0]
            o, g = obs["observation"], obs["desired_goal"]
            ep_obs, ep_ag, ep_act, done = [o], [obs["achieved_goal"]], [], False
            while not done:
                if rng.random() < eps:
                    a = env.action_space.sample(rng)
                else:
                    with torch.no_grad():
                        a = actor(torch.as_tensor(np.concatenate([o, g]))).numpy()
                obs, r, term, trunc, _ = env.step(a)
                buf.add(maxher.Batch.one(o, a, r, obs["observation"], g, term))
                ep_obs.append(obs["observation"]), ep_ag.append(obs["achieved_goal"]), ep_act.append(a)
                if buf.n >= cfg.batch_size:
                    bo, ba, br, bo2, bg, bd = (torch.as_tensor(x) for x in buf.sample(cfg.batch_size, rng))
                    with torch.no_grad():
                        a2 = actor_targ(torch.cat([bo2, bg], 1))
                        y = br + cfg.gamma * (1 - bd) * critic_targ(torch.cat([bo2, a2, bg], 1))[:, 0]
                        y = y.clamp(lo, hi)
                    loss_q = ((critic(torch.cat([bo, ba, bg], 1))[:, 0] - y) ** 2).mean()
                    opt_q.zero_grad()
                    loss_q.backward()
                    opt_q.step()
                    loss_pi = -critic(torch.cat([bo, actor(torch.cat([bo, bg], 1)), bg], 1)).mean()
                    opt_a.zero_grad()
                    loss_pi.backward()
                    opt_a.step()
                    with torch.no_grad():
                        for net, targ in ((critic, critic_targ), (actor, actor_targ)):
                            for p, pt in zip(net.parameters(), targ.parameters()):
                                pt.mul_(1 - cfg.tau).add_(cfg.tau * p)
                eps = max(cfg.eps_min, eps * cfg.eps_decay)
                o, done, steps = obs["observation"], term or trunc, steps + 1
            ep = Episode(np.array(ep_obs), np.array(ep_ag), np.array(ep_act), g)
            t, goals = maxher.relabel_future(ep, maxher.RelabelContext(rng=rng, k=cfg.k))
            buf.add(maxher.relabelled_transitions(ep, t, goals, env))
        return steps

    counts = []
    seconds = median_time(lambda: counts.append(run()), repeats)
    return float(np.median(counts)) / seconds


# ----------------------------------------------------------------------------
# One optimisation step at Fetch's scale: NumPy float64 / float32 against PyTorch float32 / float64
# ----------------------------------------------------------------------------
FETCH_DIMS = (10, 4, 3)  # FetchReach's observation, action and goal sizes


def fetch_step_batch(rng, n):
    """A minibatch of FetchReach's sizes (float64, as the replay buffer holds it) and some input statistics."""
    o_dim, a_dim, g_dim = FETCH_DIMS
    return maxher.Batch(rng.normal(size=(n, o_dim)), rng.uniform(-1, 1, (n, a_dim)), np.where(rng.random(n) < 0.8, -1.0, 0.0),
                        rng.normal(size=(n, o_dim)), rng.normal(size=(n, g_dim)), np.zeros(n))


def numpy_fetch_step(dtype, rng):
    """step(): one critic update, one actor update and the target update (Eq. 4-7) on one minibatch, with the Fetch
    recipe's agent (3 x 256, batch 256, normalised inputs, action_l2) in ``dtype``."""
    cfg = RunConfig(env="FetchReach-v4", strategy="future", dtype=dtype).resolved()
    agent = recipe.agent_of(cfg, FETCH_DIMS, np.random.default_rng(0))
    recipe.observe(agent, rng.normal(size=(1000, FETCH_DIMS[0])), rng.normal(size=(1000, FETCH_DIMS[2])))
    batch, bounds = fetch_step_batch(rng, cfg.batch_size), maxher.target_bounds(cfg, (-1.0, 0.0))

    def step():
        maxher.optimise(agent, batch, cfg, bounds, loss_pi=recipe.actor_loss(cfg.action_l2), targets=recipe.skip_targets)
        maxher.update_targets(agent, cfg)
    return step


def torch_fetch_step(dtype, rng):
    """The same step with PyTorch networks (one thread), written as a PyTorch user would; None without torch."""
    try:
        import torch
    except ImportError:
        return None
    torch.set_num_threads(1)
    cfg = RunConfig(env="FetchReach-v4", strategy="future").resolved()
    o_dim, a_dim, g_dim = FETCH_DIMS
    tdtype = {"float32": torch.float32, "float64": torch.float64}[dtype]

    def mlp(n_in, n_out, tanh):
        layers, n = [], n_in
        for _ in range(cfg.depth):
            layers += [torch.nn.Linear(n, cfg.hidden), torch.nn.ReLU()]
            n = cfg.hidden
        layers += [torch.nn.Linear(n, n_out)] + ([torch.nn.Tanh()] if tanh else [])
        return torch.nn.Sequential(*layers).to(tdtype)

    actor, critic = mlp(o_dim + g_dim, a_dim, True), mlp(o_dim + a_dim + g_dim, 1, False)
    actor_t, critic_t = mlp(o_dim + g_dim, a_dim, True), mlp(o_dim + a_dim + g_dim, 1, False)
    actor_t.load_state_dict(actor.state_dict()), critic_t.load_state_dict(critic.state_dict())
    opt_a = torch.optim.Adam(actor.parameters(), lr=cfg.lr_actor)
    opt_q = torch.optim.Adam(critic.parameters(), lr=cfg.lr_critic)
    stats = [(torch.as_tensor(rng.normal(size=d), dtype=tdtype), torch.as_tensor(rng.uniform(0.5, 2, d), dtype=tdtype))
             for d in (o_dim, g_dim)]
    norm = lambda x, m_s: ((x.clamp(-200, 200) - m_s[0]) / m_s[1]).clamp(-cfg.norm_clip, cfg.norm_clip)  # noqa: E731
    bo, ba, br, bo2, bg, bd = (torch.as_tensor(x, dtype=tdtype) for x in fetch_step_batch(rng, cfg.batch_size))
    lo, hi = maxher.target_bounds(cfg, (-1.0, 0.0))

    def step():
        o, o2, g = norm(bo, stats[0]), norm(bo2, stats[0]), norm(bg, stats[1])
        with torch.no_grad():
            y = br + cfg.gamma * (1 - bd) * critic_t(torch.cat([o2, actor_t(torch.cat([o2, g], 1)), g], 1))[:, 0]
            y = y.clamp(lo, hi)
        loss_q = ((critic(torch.cat([o, ba, g], 1))[:, 0] - y) ** 2).mean()
        opt_q.zero_grad()
        loss_q.backward()
        opt_q.step()
        a = actor(torch.cat([o, g], 1))
        loss_pi = -critic(torch.cat([o, a, g], 1)).mean() + cfg.action_l2 * (a ** 2).mean()
        opt_a.zero_grad()
        loss_pi.backward()
        opt_a.step()
        with torch.no_grad():
            for net, targ in ((critic, critic_t), (actor, actor_t)):
                for p, pt in zip(net.parameters(), targ.parameters()):
                    pt.mul_(1 - cfg.tau).add_(cfg.tau * p)
    return step


def fetch_step_against_torch(rounds=7, steps=40):
    """Milliseconds per optimisation step at Fetch's scale, NumPy float64 and float32 and (if importable) PyTorch
    float32 and float64, timed in interleaved rounds (each round runs every variant ``steps`` times, in turn), so
    that a busy spell hits all of them alike: the median over the rounds, and each round's float32 ratio."""
    rng = np.random.default_rng(0)
    variants = {"numpy float64": numpy_fetch_step("float64", rng), "numpy float32": numpy_fetch_step("float32", rng),
                "torch float32": torch_fetch_step("float32", rng), "torch float64": torch_fetch_step("float64", rng)}
    variants = {name: step for name, step in variants.items() if step is not None}
    times = {name: [] for name in variants}
    for name, step in variants.items():  # warm-up: allocation, BLAS's first calls
        for _ in range(5):
            step()
    for _ in range(rounds):
        for name, step in variants.items():
            start = time.perf_counter()
            for _ in range(steps):
                step()
            times[name].append(1e3 * (time.perf_counter() - start) / steps)
    out = {"ms_per_step": {name: statistics.median(t) for name, t in times.items()}, "rounds": times,
           "steps_per_round": steps, "torch": None}
    if "torch float32" in times:
        import torch
        out["torch"] = torch.__version__
        out["numpy32_over_torch32_by_round"] = [a / b for a, b in zip(times["numpy float32"], times["torch float32"])]
        out["numpy32_over_torch32"] = statistics.median(out["numpy32_over_torch32_by_round"])
    return out


def print_fetch_step(r):
    print("one optimisation step at Fetch's scale (3 x 256, batch 256, one thread; critic, actor and targets), "
          "median ms over interleaved rounds: " + ", ".join(f"{k} {v:.1f}" for k, v in r["ms_per_step"].items()))
    if r["torch"] is None:
        print("PyTorch is not installed here: no ratio (install its CPU wheel in a scratch venv and run this there)")
    else:
        by_round = ", ".join(f"{x:.2f}" for x in r["numpy32_over_torch32_by_round"])
        print(f"NumPy float32 over PyTorch {r['torch']} float32: {r['numpy32_over_torch32']:.2f}x the time "
              f"(rounds: {by_round}); below 1 is faster")


def gradient_buffer_gain(cfg, repeats):
    """Time of one optimisation step with the reused gradient buffers (as train does) and with
    fresh arrays (backward without out=), and the saving as a share of a whole training step."""
    cfg = cfg.resolved()
    rng = np.random.default_rng(0)
    agent = Agent(cfg.dim, cfg.dim, cfg.dim, cfg, rng)
    bounds = maxher.target_bounds(cfg, make_env(cfg).reward_range)
    batch = maxher.Batch(rng.uniform(-1, 1, (cfg.batch_size, cfg.dim)), rng.uniform(-1, 1, (cfg.batch_size, cfg.dim)),
                         np.full(cfg.batch_size, -1.0), rng.uniform(-1, 1, (cfg.batch_size, cfg.dim)),
                         rng.uniform(-1, 1, (cfg.batch_size, cfg.dim)), np.zeros(cfg.batch_size))

    def fresh():  # optimise() with every gradient in a new array: the plain form
        loss_q, grads_q = maxher.compute_loss_q(agent, batch, cfg.gamma, bounds)
        agent.critic_opt.step(grads_q)
        loss_pi, grads_pi = maxher.compute_loss_pi(agent, batch.o, batch.g)
        agent.actor_opt.step(grads_pi)
        maxher.soft_update(agent.critic_targ, agent.critic, cfg.tau)
        maxher.soft_update(agent.actor_targ, agent.actor, cfg.tau)

    n = 2000
    reused = median_time(lambda: [maxher.optimise(agent, batch, cfg, bounds) for _ in range(n)], repeats) / n
    plain = median_time(lambda: [fresh() for _ in range(n)], repeats) / n
    return {"reused_us": 1e6 * reused, "fresh_us": 1e6 * plain}


def plain_forward(self, x):
    """MLP.forward with a new array for every result, ``z = h @ W + b`` as Eq.-style code reads."""
    h, cache = x, [x]
    for i, (W, b) in enumerate(self.params.layers, start=1):
        z = h @ W + b
        h = np.maximum(z, 0.0) if i < self.n_layers else (np.tanh(z) if self.out_activation == "tanh" else z)
        cache.append(h)
    return h, cache


def in_place_forward_gain(repeats):
    """MLP.forward (bias and activation written in place) against plain_forward: Max HER's scoring of one maze
    episode (T = 300, the maze's networks) and a 2D optimisation step, in ms; and whether they agree bit for bit."""
    import nets

    cfg = RunConfig(env="PointMaze_UMaze-v3").resolved()
    rng = np.random.default_rng(0)
    T = 300
    ep = Episode(rng.uniform(-1.5, 1.5, (T + 1, 4)), rng.uniform(-1.5, 1.5, (T + 1, 2)), rng.uniform(-1, 1, (T, 2)),
                 rng.uniform(-1.5, 1.5, 2))
    agent, env = Agent(4, 2, 2, cfg, rng), MazeRewards()
    bounds = maxher.target_bounds(cfg, gymgoal.continuing_range((0.0, 1.0), cfg.gamma))
    point = RunConfig(dim=2).resolved()
    step_agent = Agent(2, 2, 2, point, np.random.default_rng(0))
    batch = maxher.Batch(*(rng.uniform(-1, 1, (point.batch_size, 2)) for _ in range(2)), np.full(point.batch_size, -1.0),
                         *(rng.uniform(-1, 1, (point.batch_size, 2)) for _ in range(2)), np.zeros(point.batch_size))
    step_bounds = maxher.target_bounds(point, (-1.0, 100.0))
    out, deltas = {}, {}
    for name, forward in (("in_place", nets.MLP.forward), ("plain", plain_forward)):
        original, nets.MLP.forward = nets.MLP.forward, forward
        try:
            deltas[name] = max_her_scores(ep, agent, env, cfg.gamma, bounds)[1]
            out[f"maze_scoring_ms_{name}"] = 1e3 * median_time(lambda: max_her_scores(ep, agent, env, cfg.gamma,
                                                                                      bounds), repeats)
            out[f"step_us_{name}"] = 1e6 * median_time(lambda: [maxher.optimise(step_agent, batch, point, step_bounds)
                                                                for _ in range(500)], repeats) / 500
        finally:
            nets.MLP.forward = original
    out["identical"] = bool(np.array_equal(deltas["in_place"], deltas["plain"]))
    return out


def scoring_share(cfg):
    """Fraction of a Max HER run's wall time spent inside max_her_scores."""
    spent = []
    original = maxher.max_her_scores

    def timed(*args, **kwargs):
        start = time.perf_counter()
        out = original(*args, **kwargs)
        spent.append(time.perf_counter() - start)
        return out

    maxher.max_her_scores = timed
    try:
        start = time.perf_counter()
        train(cfg)
        total = time.perf_counter() - start
    finally:
        maxher.max_her_scores = original
    return sum(spent) / total


class MazeRewards:
    """PointMaze's sparse reward (1 within 0.45 of the goal) and continuing task, without MuJoCo."""

    def compute_reward(self, achieved_goal, desired_goal, info):
        return (np.linalg.norm(achieved_goal - desired_goal, axis=-1) <= 0.45).astype(np.float64)

    def compute_terminated(self, achieved_goal, desired_goal, info):
        return np.zeros(achieved_goal.shape[:-1], dtype=bool)


def maze_scoring(repeats):
    """Max HER's scoring of one T = 300 episode with the maze's networks, in batches and whole."""
    cfg = RunConfig(env="PointMaze_UMaze-v3").resolved()
    try:
        env, rewards = make_env(cfg), "PointMaze_UMaze-v3"
    except ValueError:  # no extras: the same rewards in NumPy
        env, rewards = MazeRewards(), "a NumPy copy of PointMaze's (extras not installed)"
    rng = np.random.default_rng(0)
    T = 300
    ep = Episode(rng.uniform(-1.5, 1.5, (T + 1, 4)), rng.uniform(-1.5, 1.5, (T + 1, 2)), rng.uniform(-1, 1, (T, 2)),
                 rng.uniform(-1.5, 1.5, 2))
    agent = Agent(4, 2, 2, cfg, rng)
    bounds = maxher.target_bounds(cfg, gymgoal.continuing_range((0.0, 1.0), cfg.gamma))  # PointMaze's sparse reward
    out = {"T": T, "rewards": rewards, "rows_per_batch": maxher.MAX_HER_ROWS}
    for name, rows in (("batches", maxher.MAX_HER_ROWS), ("whole", T * T)):
        score = lambda: max_her_scores(ep, agent, env, cfg.gamma, bounds, rows=rows)  # noqa: E731
        out[f"{name}_ms"] = 1e3 * median_time(score, repeats)
        out[f"{name}_peak_mb"] = peak_memory_mb(score)
    out["ms_by_batch_rows"] = {rows: 1e3 * median_time(lambda: max_her_scores(ep, agent, env, cfg.gamma, bounds,
                                                                              rows=rows), repeats)
                               for rows in (2048, 4096, 6144, 9000, 16384)}  # why MAX_HER_ROWS is 6,144
    return out


def maze_costs(repeats):
    """The maze defaults' costs (README, "Maze defaults"), or None without the extras."""
    try:
        make_env(RunConfig(env="PointMaze_UMaze-v3"))
    except ValueError:
        return None

    def step_s(hidden, depth, batch):
        cfg = RunConfig(env="PointMaze_UMaze-v3", hidden=hidden, depth=depth, batch_size=batch).resolved()
        rng = np.random.default_rng(0)
        agent = Agent(4, 2, 2, cfg, rng)
        b = maxher.Batch(rng.normal(size=(batch, 4)), rng.uniform(-1, 1, (batch, 2)), np.zeros(batch),
                         rng.normal(size=(batch, 4)), rng.normal(size=(batch, 2)), np.zeros(batch))
        bounds = maxher.target_bounds(cfg, gymgoal.continuing_range((0.0, 1.0), cfg.gamma))
        return median_time(lambda: [maxher.optimise(agent, b, cfg, bounds) for _ in range(50)], repeats) / 50

    cfg = RunConfig(env="PointMaze_UMaze-v3").resolved()
    envs = [make_env(cfg) for _ in range(cfg.n_eval)]
    actor = Agent(4, 2, 2, cfg, np.random.default_rng(0)).actor
    evaluation = median_time(lambda: gymgoal.rollouts(lambda o, g: policy(actor, o, g)[0], envs, np.arange(cfg.n_eval)),
                             repeats)
    run = checked_train(RunConfig(env="PointMaze_UMaze-v3", strategy="future", episodes=10, n_eval=0, seed=100))
    episode = run["wall_time"][-1] / 10
    return {"step_ms_2x64_batch128": 1e3 * step_s(64, 2, 128), "step_ms_3x256_batch256": 1e3 * step_s(256, 3, 256),
            "evaluation_s": evaluation, "future_episode_s": episode,
            "evaluation_share": evaluation / (cfg.eval_every * episode + evaluation)}


def fetch_costs(repeats):
    """At Fetch's scale (T = 50, 3 x 256 networks, batch 256, FetchReach's dimensions and reward, no MuJoCo): Max HER's
    scoring of one episode against the 20 optimisation steps every strategy takes after it (issue 20)."""
    cfg = RunConfig(env="FetchReach-v4", strategy="max").resolved()
    rng = np.random.default_rng(0)
    T, obs, act, goal = 50, 10, 4, 3
    ep = Episode(rng.normal(size=(T + 1, obs)), rng.normal(size=(T + 1, goal)), rng.uniform(-1, 1, (T, act)),
                 rng.normal(size=goal))
    agent = recipe.agent_of(cfg, (obs, act, goal), rng)
    env = FetchRewards()
    bounds = maxher.target_bounds(cfg, (-1.0, 0.0))
    batch = maxher.Batch(rng.normal(size=(256, obs)), rng.uniform(-1, 1, (256, act)), -np.ones(256),
                         rng.normal(size=(256, obs)), rng.normal(size=(256, goal)), np.zeros(256))
    scoring = median_time(lambda: max_her_scores(ep, agent, env, cfg.gamma, bounds), repeats * 4)
    step = median_time(lambda: maxher.optimise(agent, batch, cfg, bounds, loss_pi=recipe.actor_loss(cfg.action_l2),
                                               targets=recipe.skip_targets), repeats * 4)
    return {"T": T, "scoring_ms": 1e3 * scoring, "step_ms": 1e3 * step, "updates_per_episode": cfg.updates,
            "scoring_over_updates": scoring / (cfg.updates * step)}


class FetchRewards:
    """Fetch's sparse reward (-1 until within 0.05 of the goal, then 0), never terminal, without MuJoCo."""

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -(np.linalg.norm(achieved_goal - desired_goal, axis=-1) > 0.05).astype(np.float64)

    def compute_terminated(self, achieved_goal, desired_goal, info):
        return np.zeros(achieved_goal.shape[:-1], dtype=bool)


# ----------------------------------------------------------------------------
# Issue 21's targets: the documented commands against an earlier commit, back to back
# ----------------------------------------------------------------------------
BASELINE = "6cfff53"  # the commit issue 21 measured from
COMMANDS = [  # (name, maxher.py flags, at most this share of the baseline's wall time)
    ("2D, every strategy, 10 seeds", ["--dim", "2", "--strategy", "all", "--seeds", "10"], 0.65),
    ("2D, one default run", ["--dim", "2"], 0.65),
    ("1D, every strategy, 10 seeds", ["--dim", "1", "--strategy", "all", "--seeds", "10"], 0.75),
    ("1D, one default run", ["--dim", "1"], 0.75),
]


def command_seconds(tree, flags, out):
    """Wall time of ``python maxher.py FLAGS`` run in the checkout ``tree`` (a collapsed 1D seed exits 1: fine)."""
    import subprocess
    import sys

    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "maxher.py", *flags, "--out", out, "--quiet"], cwd=tree,
                          capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if proc.returncode not in (0, 1) or "results: " not in proc.stdout:
        raise RuntimeError(f"{tree}: maxher.py {' '.join(flags)} failed: {proc.stderr.strip()[-300:]}")
    return seconds


def against(rev, repeats, commands=COMMANDS):
    """Each command's median wall time here and in ``rev`` (a clean export of that commit), run alternately, back
    to back, so that the machine's load falls on both alike; and their ratio against its target."""
    import subprocess
    import tempfile

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = []
    with tempfile.TemporaryDirectory(prefix="maxher-against-") as tmp:
        then = os.path.join(tmp, rev)
        os.mkdir(then)
        archive = subprocess.run(["git", "archive", rev], cwd=here, capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", then], input=archive, check=True)
        for name, flags, target in commands:
            times = {"then": [], "now": []}
            for r in range(repeats if "--seeds" not in flags else max(1, repeats // 3)):
                for key, tree in (("then", then), ("now", here)):
                    times[key].append(command_seconds(tree, flags, os.path.join(tmp, f"{key}-{r}")))
            ratio = statistics.median(times["now"]) / statistics.median(times["then"])
            rows.append({"command": "python maxher.py " + " ".join(flags), "name": name,
                         "then_s": statistics.median(times["then"]), "now_s": statistics.median(times["now"]),
                         "ratio": ratio, "target": target, "met": ratio <= target, "runs_each": len(times["now"])})
        maze = maze_max_against_future(then, here, tmp)
    return {"baseline": rev, "rows": rows, "maze": maze}


def dask_against_pool(runs=8):
    """A sweep of ``runs`` default 2D future runs from the command line: a local pool and a Dask LocalCluster
    (--dask local), with 1 and 2 workers each; the overhead per run is (Dask - pool) / runs.  None without distributed."""
    import importlib.util
    import tempfile

    if importlib.util.find_spec("distributed") is None:
        return None
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    flags = ["--dim", "2", "--strategy", "future", "--seeds", str(runs), "--no-plot"]
    out = {}
    with tempfile.TemporaryDirectory(prefix="maxher-dask-") as tmp:
        for jobs in (1, 2):
            for name, extra in (("pool", []), ("dask", ["--dask", "local"])):
                out[f"{name}_{jobs}_workers_s"] = command_seconds(here, flags + ["--jobs", str(jobs), *extra],
                                                                  os.path.join(tmp, f"{name}{jobs}"))
    out.update(runs=runs, dask_2_over_1=out["dask_2_workers_s"] / out["dask_1_workers_s"],
               overhead_per_run={j: (out[f"dask_{j}_workers_s"] - out[f"pool_{j}_workers_s"]) / runs for j in (1, 2)})
    return out


def maze_max_against_future(then, now, tmp, episodes=100, target=1.3, repeats=3):
    """A maze Max HER run's wall time over a future run's (the same seed and episodes), then and now, each the median
    of ``repeats`` runs made in turn; None without the extras.  Per episode the costs do not change along a run (300
    steps each), so 100 episodes stand for 300."""
    try:
        make_env(RunConfig(env="PointMaze_UMaze-v3"))
    except ValueError:
        return None
    flags = ["--env", "PointMaze_UMaze-v3", "--episodes", str(episodes), "--seed", "100", "--no-plot"]
    runs = {}
    for r in range(repeats):
        for key, tree in (("then", then), ("now", now)):
            for strategy in ("future", "max"):
                runs.setdefault((key, strategy), []).append(command_seconds(
                    tree, flags + ["--strategy", strategy], os.path.join(tmp, f"maze-{key}-{r}")))
    seconds = {k: statistics.median(v) for k, v in runs.items()}
    ratio = {key: seconds[key, "max"] / seconds[key, "future"] for key in ("then", "now")}
    return {"episodes": episodes, "runs_each": repeats, "seconds": {f"{k} {s}": v for (k, s), v in seconds.items()},
            "all_seconds": {f"{k} {s}": v for (k, s), v in runs.items()},
            "max_over_future_then": ratio["then"], "max_over_future_now": ratio["now"], "target": target,
            "met": ratio["now"] <= target}


def print_against(a):
    print(f"the documented commands against {a['baseline']} (median wall time, run alternately, back to back)")
    for row in a["rows"]:
        print(f"  {row['name']:30s} {row['then_s']:7.1f} s then, {row['now_s']:7.1f} s now: {row['ratio']:.2f}x "
              f"(target at most {row['target']:.2f}x: {'met' if row['met'] else 'NOT MET'}; "
              f"{row['runs_each']} run{'s' if row['runs_each'] > 1 else ''} each)")
    z = a["maze"]
    if z is None:
        print("  maze Max HER against future: the optional extras are not installed, skipped")
    else:
        print(f"  maze (UMaze, {z['episodes']} episodes, median of {z.get('runs_each', 1)} runs each): a max run takes "
              f"{z['max_over_future_then']:.2f}x a future run "
              f"then, {z['max_over_future_now']:.2f}x now (target at most {z['target']:.2f}x: "
              f"{'met' if z['met'] else 'NOT MET'}); " + ", ".join(f"{k} {v:.0f} s" for k, v in z["seconds"].items()))


# ----------------------------------------------------------------------------
def peak_memory_mb(fn):
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2 ** 20


def main(argv=None):
    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats and episodes (a smoke run)")
    p.add_argument("--out", default="studies/results/benchmark.json", help="where to write the results as JSON")
    p.add_argument("--against", metavar="REV", nargs="?", const=BASELINE,
                   help=f"only time the documented commands here against commit REV (default {BASELINE}, issue 21's "
                        "baseline), back to back; written to studies/results/against.json")
    p.add_argument("--maze-only", action="store_true",
                   help="with --against: time only the maze's max over future again, keeping the other rows saved")
    p.add_argument("--fetch-step", action="store_true", help="only time one optimisation step at Fetch's scale, NumPy "
                   "float64 and float32 against PyTorch's (if importable), back to back; written to "
                   "studies/results/fetch_step.json")
    p.add_argument("--dask", action="store_true", help="only time a sweep on a Dask LocalCluster against the local "
                   "pool, 1 and 2 workers (needs distributed); written to studies/results/dask.json")
    args = p.parse_args(argv)
    probe_writable(p, "--out", args.out)  # the results' folder, before minutes of timing
    reps = 2 if args.quick else 5
    if args.fetch_step:
        result = fetch_step_against_torch(rounds=3 if args.quick else 9)
        result["machine"] = {"python": platform.python_version(), "numpy": np.__version__,
                             "processor": platform.processor() or platform.machine(), "cores": os.cpu_count()}
        print_fetch_step(result)
        out = os.path.join(os.path.dirname(args.out), "fetch_step.json")
        atomic_write_text(out, json_text(result))
        print(f"written: {out}")
        return
    if args.dask:
        result = dask_against_pool()
        if result is None:
            p.error("--dask needs distributed: pip install -r requirements-extra.txt")
        print(", ".join(f"{k} {v:.1f} s" for k, v in result.items() if k.endswith("_s")) +
              f"; Dask 2 workers over 1: {result['dask_2_over_1']:.2f}; overhead per run against the pool: " +
              ", ".join(f"{v:+.2f} s with {j}" for j, v in result["overhead_per_run"].items()))
        out = os.path.join(os.path.dirname(args.out), "dask.json")
        atomic_write_text(out, json_text(result))
        print(f"written: {out}")
        return
    if args.maze_only and not args.against:
        p.error("--maze-only times only the maze's row of --against: give --against too")
    if args.against:
        import subprocess

        out = os.path.join(os.path.dirname(args.out), "against.json")
        known = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{args.against}^{{commit}}"],
                               cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), capture_output=True)
        if known.returncode:
            p.error(f"--against {args.against}: not a commit of this repository")
        if args.maze_only and not os.path.exists(out):
            p.error(f"--maze-only keeps the other rows of {out}, which does not exist: run --against alone first")
        if args.maze_only:
            try:
                with open(out, "rb") as f:
                    result = json.loads(f.read().decode("utf-8"))
                if not isinstance(result, dict):
                    raise TypeError(f"a JSON {type(result).__name__}, not an object")
            except (OSError, ValueError, TypeError) as err:  # not UTF-8, not JSON, not the rows of --against
                p.error(f"--maze-only keeps the other rows of {out}, which cannot be read ({err})")
            result["maze"] = against(args.against, 1, commands=())["maze"]
        else:
            result = against(args.against, 1 if args.quick else 3)
        print_against(result)
        atomic_write_text(out, json_text(result))
        print(f"\nwritten: {out}")
        return
    episodes = 10 if args.quick else 40
    result = {"machine": {"python": platform.python_version(), "numpy": np.__version__,
                          "processor": platform.processor() or platform.machine(),
                          "cores": os.cpu_count()}}

    rows = {}
    for dim in (1, 2):
        for strategy in ("future", "max"):
            cfg = RunConfig(dim=dim, strategy=strategy, episodes=episodes, n_eval=0, snapshot_every=0)
            rows[f"{dim}D {strategy}"] = throughput(cfg, reps)
    result["throughput_steps_per_s"] = rows
    torch_rows = {}
    for dim in (1, 2):
        sps = torch_throughput(RunConfig(dim=dim, strategy="future", episodes=episodes), max(1, reps // 2))
        torch_rows[f"{dim}D future"] = sps
    result["torch_steps_per_s"] = torch_rows

    result["max_her_scoring"] = max_her_rows((25, 50, 100, 200), reps * 4)
    result["gradient_buffers"] = {}
    for d in (1, 2):
        gain = gradient_buffer_gain(RunConfig(dim=d), reps)
        gain["share_of_step"] = (gain["fresh_us"] - gain["reused_us"]) * 1e-6 * rows[f"{d}D future"]
        result["gradient_buffers"][f"{d}D"] = gain

    # Max HER against future on runs of the same length: time per environment step.
    result["max_vs_future_slowdown"] = {f"{d}D": rows[f"{d}D future"] / rows[f"{d}D max"] - 1 for d in (1, 2)}
    cfg = RunConfig(dim=2, strategy="max", episodes=episodes, n_eval=0, snapshot_every=0)
    result["max_her_scoring_share_2d"] = scoring_share(cfg)

    sweep = [RunConfig(dim=2, strategy="future", episodes=episodes, seed=s, n_eval=0) for s in range(8)]
    one = median_time(lambda: run_many(sweep, jobs=1), max(1, reps // 2))
    two = median_time(lambda: run_many(sweep, jobs=2), max(1, reps // 2))
    result["sweep_seconds"] = {"jobs=1": one, "jobs=2": two, "speedup": one / two}

    result["peak_memory_mb"] = {
        "default 1D max run": peak_memory_mb(lambda: train(RunConfig(dim=1, strategy="max"))),
        "Max HER scoring, T=200": peak_memory_mb(lambda: max_her_scores(
            random_episode(200, np.random.default_rng(0)), Agent(2, 2, 2, RunConfig(dim=2).resolved(),
                                                                 np.random.default_rng(0)),
            make_env(RunConfig(dim=2)), 0.98, (-50.0, 100.0))),
    }
    result["max_her_at_maze_T"] = maze_scoring(reps)
    result["in_place_forward"] = in_place_forward_gain(reps)
    result["maze_costs"] = maze_costs(reps)
    result["fetch_costs"] = fetch_costs(reps)
    print_table(result)
    atomic_write_text(args.out, json_text(result))
    print(f"\nwritten: {args.out}")


def print_table(r):
    m = r["machine"]
    print(f"machine: {m['processor']}, {m['cores']} cores, Python {m['python']}, NumPy {m['numpy']}\n")
    print("training throughput (env steps/s, one optimisation step each)")
    for key, sps in r["throughput_steps_per_s"].items():
        torch_sps = r["torch_steps_per_s"].get(key)
        vs = f"   PyTorch {torch_sps:7.0f}   ratio {sps / torch_sps:5.1f}x" if torch_sps else (
            "   PyTorch: not installed, skipped" if key.endswith("future") else "")
        print(f"  {key:10s} {sps:8.0f} ({1e6 / sps:5.0f} us/step){vs}")
    print("\nMax HER goal selection per episode (T x T critic evaluations)")
    print(f"  {'T':>4s} {'batched ms':>11s} {'loop ms':>10s} {'speed-up':>9s} {'us/pair':>8s}")
    for row in r["max_her_scoring"]:
        print(f"  {row['T']:4d} {row['batched_ms']:11.2f} {row['double_loop_ms']:10.1f} "
              f"{row['speedup']:8.0f}x {row['batched_us_per_pair']:8.3f}" + ("" if row["agree"] else "  DISAGREE"))
    print("\nreused gradient buffers (backward's out=) against fresh arrays, per optimisation step")
    for key, row in r["gradient_buffers"].items():
        print(f"  {key}: {row['reused_us']:.1f} us against {row['fresh_us']:.1f} us, "
              f"{100 * row['share_of_step']:.1f}% of a training step saved")
    s = r["max_vs_future_slowdown"]
    print("\nMax HER against future, time per step: " + ", ".join(f"{k} {100 * v:+.1f}%" for k, v in s.items())
          + f"; share of a 2D Max HER run spent scoring goals: {100 * r['max_her_scoring_share_2d']:.1f}%")
    w = r["sweep_seconds"]
    print(f"seed sweep (8 runs of 2D future): 1 worker {w['jobs=1']:.2f} s, 2 workers {w['jobs=2']:.2f} s, "
          f"speed-up {w['speedup']:.2f}x")
    print("peak memory (tracemalloc): " + ", ".join(f"{k} {v:.1f} MB" for k, v in r["peak_memory_mb"].items()))
    z = r["max_her_at_maze_T"]
    print(f"\nMax HER at T = {z['T']} (PointMaze; maze networks; rewards: {z['rewards']}): in batches of "
          f"{z['rows_per_batch']} pairs {z['batches_ms']:.0f} ms and {z['batches_peak_mb']:.0f} MB peak per episode; "
          f"one batch of {z['T'] ** 2} pairs {z['whole_ms']:.0f} ms and {z['whole_peak_mb']:.0f} MB; by pairs per batch: "
          + ", ".join(f"{rows} {ms:.0f} ms" for rows, ms in z["ms_by_batch_rows"].items()))
    f = r["in_place_forward"]
    print(f"in-place forward against plain (z = h @ W + b): Max HER at the maze's T {f['maze_scoring_ms_in_place']:.0f} "
          f"against {f['maze_scoring_ms_plain']:.0f} ms per episode, a 2D optimisation step {f['step_us_in_place']:.0f} "
          f"against {f['step_us_plain']:.0f} us; " + ("bit for bit the same" if f["identical"] else "NOT THE SAME NUMBERS"))
    c = r["maze_costs"]
    if c is None:
        print("maze step costs: the optional extras are not installed, skipped")
    else:
        print(f"maze step costs: an optimisation step {c['step_ms_2x64_batch128']:.2f} ms with 2 x 64 and batch 128, "
              f"{c['step_ms_3x256_batch256']:.1f} ms with baselines' 3 x 256 and batch 256; one evaluation "
              f"{c['evaluation_s']:.3f} s against {c['future_episode_s']:.3f} s for a future training episode: "
              f"{100 * c['evaluation_share']:.1f}% of a run")
    f = r["fetch_costs"]
    print(f"Fetch's scale (T = {f['T']}, 3 x 256, batch 256): Max HER's scoring {f['scoring_ms']:.0f} ms per episode "
          f"against {f['updates_per_episode']} optimisation steps of {f['step_ms']:.1f} ms: "
          f"{100 * f['scoring_over_updates']:.0f}% on top of the updates")


if __name__ == "__main__":
    multiprocessing.freeze_support()
    sys.exit(tooling.run_command("python -m studies.benchmark", main))
