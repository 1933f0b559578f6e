"""The teacher's catalogue of answers to the exercises, used by test_classroom.py to prove every check sound.

For each exercise (the grade_id of its solution cell): other *correct* answers, written
differently from the reference solution in the teacher's notebook (each must get full
points), and the *wrong* answers students are likely to give, each with a fragment of the
"not yet" message its check must print.  This file is the teacher's, like the notebook's
solutions and hidden tests: it is not handed out.
"""

RIGHT = {
    "ex1_solution": ["""
r_hat = np.array([-1, -1, 100])
done_hat = np.array([False, False, True])
y = r_hat + 0.5 * (1 - done_hat) * 200
delta = float(((200 - y) ** 2).sum())
"""],
    "ex2_solution": ["""
def my_target(r, q_next, gamma, terminated, truncated):
    return np.where(terminated, r, r + gamma * q_next)   # truncated plays no part: it still bootstraps
"""],
    "ex3_solution": ["""
def my_soft_update_test(update):
    src, tgt = MLP([1, 2]), MLP([1, 2])
    src.params["W1"] = [[4.0, -2.0]]
    src.params["b1"] = [1.0, 0.0]
    tgt.params["W1"] = [[0.0, 2.0]]
    tgt.params["b1"] = [1.0, 10.0]
    update(tgt, src, 0.25)                       # by hand: 0.25 * src + 0.75 * tgt
    assert np.allclose(tgt.params["W1"], [[1.0, 1.0]]) and np.allclose(tgt.params["b1"], [1.0, 7.5])
    assert np.allclose(src.params["W1"], [[4.0, -2.0]]) and np.allclose(src.params["b1"], [1.0, 0.0])
"""],
    "ex4_solution": ["""
import math
eps_episode_35 = 0.999 ** 35
eps_step_35 = 0.05
episodes_to_floor = next(n for n in range(10 ** 5) if 0.999 ** n <= 0.05)
history = train(Config(dim=1, strategy="none", episodes=35, eps_schedule="episode", n_eval=0, snapshot_every=0))
measured = float(history["epsilon"][34])
"""],
    "ex5_solution": ["""
def my_sigmoid_layer_backward(dy, x, W, b):
    y = 1.0 / (1.0 + np.exp(-np.einsum("bi,io->bo", x, W) - b))
    dz = dy * y - dy * y * y
    return np.einsum("bo,io->bi", dz, W), np.einsum("bi,bo->io", x, dz), np.add.reduce(dz, axis=0)
"""],
    "ex6_solution": ["""
class MyDenseEnv(PointGoalEnv):
    def compute_reward(self, achieved_goal, desired_goal, info):
        gap = np.asarray(achieved_goal, dtype=float) - desired_goal
        return -np.sqrt(np.sum(gap * gap, axis=-1))
"""],
    "ex7_solution": ["""
import types
def my_online_max_her(ep, agent, env, gamma, bounds):
    online = types.SimpleNamespace(actor=agent.actor, critic=agent.critic,
                                   actor_targ=agent.actor, critic_targ=agent.critic)
    return max_her_scores(ep, online, env, gamma, bounds)
""", """
def my_online_max_her(ep, agent, env, gamma, bounds):       # written out, without max_her_scores
    T = ep.T
    delta = np.zeros(T)
    for i in range(T):
        g = np.repeat(ep.ag[i + 1][None], T, axis=0)
        new = relabelled_transitions(ep, np.arange(T), g, env)
        a2, _ = policy(agent.actor, new.o2, g)
        q2, _ = q_value(agent.critic, new.o2, a2, g)
        y = np.clip(new.r + gamma * (1 - new.done) * q2, *bounds)
        q, _ = q_value(agent.critic, new.o, new.a, g)
        delta[i] = np.sum((q - y) ** 2)
    return ep.ag[1 + np.argmax(delta)], delta
"""],
    "ex8_solution": ["""
WINDOW = 5
def relabel_window(ep, ctx):
    t, j = [], []
    for step in range(ep.T):
        for _ in range(ctx.k):
            t.append(step)
            j.append(ctx.rng.integers(step + 1, min(step + WINDOW, ep.T) + 1))
    return np.array(t), ep.ag[np.array(j)]
"""],
    "ex9_solution": ["""
STRATEGIES["window"] = Strategy(relabel_window, goals=lambda k: k, uses_k=True)
seeds = range(100, 104)
auc, histories = {}, []
for strategy in ("future", "window"):
    runs = run_seeds([Config(dim=1, strategy=strategy, episodes=40, seed=s, snapshot_every=0) for s in seeds], jobs=2)
    auc[strategy] = [np.mean(h["eval_success"]) for h in runs]
    histories += runs
diff_ci = tuple(bootstrap_diff_ci(auc["window"], auc["future"], np.mean, np.random.default_rng(0), paired=True))
"""],
}

# The run Exercise 4 asks for, and the same with one episode less or more (for the off-by-one answers).
H35, H34, H36 = (f"history = train(Config(dim=1, strategy='none', episodes={n}, eps_schedule='episode', n_eval=0, "
                 "snapshot_every=0))\n" for n in (35, 34, 36))
RUNS = ("STRATEGIES['window'] = Strategy(relabel_window, goals=lambda k: k, uses_k=True)\n"
        "histories = run_seeds([Config(dim=1, strategy=s, episodes=40, seed=100 + i, snapshot_every=0)\n"
        "                      for s in ('future', 'window') for i in range(4)], jobs=2)\n")
AUC = "auc = {s: [float(np.mean(h['eval_success'])) for h in histories if h['config']['strategy'] == s] for s in ('future', 'window')}\n"
CI = "diff_ci = bootstrap_diff_ci(auc['window'], auc['future'], np.mean, np.random.default_rng(0), paired=True)\n"

WRONG = {  # (answer, a fragment of the message it must get)
    "ex1_solution": [
        ("r_hat = [-1, -1, 100]\ndone_hat = [0, 0, 1]\ny = [99, 99, 100]\ndelta = (101 ** 2 + 101 ** 2 + 100 ** 2) / 3",
         "delta must sum the *squared* errors"),                                          # a mean, not a sum
        ("r_hat = [-1, -1, 100]\ndone_hat = [0, 0, 0]\ny = [99, 99, 200]\ndelta = 2 * 101 ** 2",
         "done_hat: which transitions reach the candidate"),                             # forgot done^
        ("r_hat = [-1, -1, -1]\ndone_hat = [0, 0, 1]\ny = [99, 99, -1]\ndelta = 2 * 101 ** 2 + 201 ** 2",
         "r_hat: the reward must be recomputed for the candidate"),                       # kept the true goal's reward
        ("r_hat = [-1, -1, 100]\ndone_hat = [0, 0, 1]\ny = [99, 99, 100]\ndelta = 101 + 101 + 100",
         "delta must sum the *squared* errors"),                                          # forgot to square
        ("r_hat = [100, 100, -1]\ndone_hat = [1, 1, 0]\ny = [100, 100, 99]\ndelta = 2 * 100 ** 2 + 101 ** 2",
         "done_hat: which transitions reach the candidate"),                             # scored ag[2] instead
        ("r_hat = [-1, -1, 100]\ndone_hat = [0, 0, 1]\ny = [99, 99, 200]\ndelta = 2 * 101 ** 2",
         "y must be r_hat + gamma (1 - done_hat) Q'"),                                     # bootstrapped past the goal
        ("raise NotImplementedError()", "name 'r_hat' is not defined (write your answer in the cell above"),
    ],
    # Exercise 2's visible check sets both flags on its fourth transition but judges only the other three: the
    # "truncation overrides terminal" mistake is the one the hidden check is for, and a visible check on it would
    # hand out the answer to the one part of the exercise that needs thinking about what done means.
    "ex2_solution": [
        ("def my_target(r, q_next, gamma, terminated, truncated):\n    return np.where(truncated, r, r + gamma * q_next)",
         "a terminal transition (the goal was reached) must not bootstrap"),             # the wrong flag
        ("def my_target(r, q_next, gamma, terminated, truncated):\n"
         "    return r + gamma * (1 - (terminated | truncated)) * q_next",
         "a time-limit cut-off (truncated) is not terminal"),                             # truncation as terminal
        ("def my_target(r, q_next, gamma, terminated, truncated):\n    return r + gamma * q_next",
         "a terminal transition (the goal was reached) must not bootstrap"),             # no (1 - done): erratum 5
        ("def my_target(r, q_next, gamma, terminated, truncated):\n"
         "    return r + gamma * q_next if not terminated else r",
         "your code raised ValueError"),                                                 # Python `not` on an array
        ("def my_target(r, q_next, gamma, terminated, truncated):\n"
         "    r[terminated] -= gamma * q_next[terminated]\n    r += gamma * q_next\n    return r",
         "my_target must not change its inputs"),                                        # mutates r
        ("def my_target(r, q_next, gamma, terminated, truncated):\n    return float(np.mean(r + gamma * q_next))",
         "y must have shape (4,)"),
    ],
    "ex3_solution": [
        ("def my_soft_update_test(update):\n    assert update is soft_update, 'not the project\\'s update'",
         "your test rejects a correct soft update written differently"),                  # tests which function
        ("def my_soft_update_test(update):\n"
         "    s, t = MLP([2, 3, 1], rng=np.random.default_rng(0)), MLP([2, 3, 1], rng=np.random.default_rng(1))\n"
         "    s0, t0 = s.params.flat.copy(), t.params.flat.copy()\n    update(t, s, 0.1)\n"
         "    assert np.array_equal(t.params.flat, 0.1 * s0 + 0.9 * t0) and np.array_equal(s.params.flat, s0)",
         "your test rejects a correct soft update written differently"),                  # exact float equality
        ("def my_soft_update_test(update):\n"
         "    a, b = MLP([2, 3, 1]), MLP([2, 3, 1])\n    update(a, b, 0.1)\n"
         "    assert a.params.flat.shape == b.params.flat.shape",
         "your test accepts the paper's printed line"),                                  # only checks shapes
        ("def my_soft_update_test(update):\n"
         "    s, t = MLP([2, 3, 1], rng=np.random.default_rng(0)), MLP([2, 3, 1], rng=np.random.default_rng(1))\n"
         "    s0, t0 = s.params.flat.copy(), t.params.flat.copy()\n    update(t, s, 0.25)\n"
         "    assert np.allclose(t.params.flat, 0.75 * s0 + 0.25 * t0)",
         "your test rejects the correct soft update"),                                   # tau on the wrong side
        ("def my_soft_update_test(update):\n"
         "    s, t = MLP([2, 3, 1], rng=np.random.default_rng(0)), MLP([2, 3, 1], rng=np.random.default_rng(1))\n"
         "    s0, t0 = s.params.flat.copy(), t.params.flat.copy()\n    update(t, s, 0.25)\n"
         "    assert not np.allclose(t.params.flat, s0)",
         "your test accepts an update with tau and 1 - tau swapped"),                     # too weak
        ("def my_soft_update_test(update):\n"
         "    s, t = MLP([2, 3, 1], rng=np.random.default_rng(0)), MLP([2, 3, 1], rng=np.random.default_rng(1))\n"
         "    s0, t0 = s.params.flat.copy(), t.params.flat.copy()\n    update(t, s, 0.25)\n"
         "    assert np.allclose(t.params.flat, 0.25 * s0 + 0.75 * t0)",
         "your test accepts an update that also changes the source network"),             # never looks at the source
    ],
    "ex4_solution": [
        (H34 + "eps_episode_35 = 0.999 ** 34\neps_step_35 = 0.05\nepisodes_to_floor = 2995\nmeasured = history['epsilon'][-1]",
         "eps_episode_35 is off"),                                                        # off by one, and measured so
        (H36 + "eps_episode_35 = 0.999 ** 36\neps_step_35 = 0.05\nepisodes_to_floor = 2995\nmeasured = history['epsilon'][-1]",
         "eps_episode_35 is off"),                                                        # off by one the other way
        (H35 + "eps_episode_35 = 0.999 ** 35\neps_step_35 = 0.999 ** 3500\nepisodes_to_floor = 2995\n"
         "measured = history['epsilon'][-1]",
         "epsilon never leaves [0.05, 1]"),                                               # forgot the floor
        (H35 + "eps_episode_35 = 0.999 ** 35\neps_step_35 = 0.05\n"
         "episodes_to_floor = np.log(0.05) / np.log(0.999)\nmeasured = history['epsilon'][-1]",
         "episodes_to_floor must be the smallest whole n"),                               # not a whole number
        (H35 + "eps_episode_35 = 0.999 ** 35\neps_step_35 = 0.05\n"
         "episodes_to_floor = int(np.log(0.05) / np.log(0.999))\nmeasured = history['epsilon'][-1]",
         "round up, not down"),                                                           # int(), not the ceiling
        ("eps_episode_35 = 0.999 ** 35\neps_step_35 = 0.05\nepisodes_to_floor = 2995\n"
         "history = train(Config(dim=1, strategy='none', episodes=35, n_eval=0, snapshot_every=0))\n"
         "measured = history['epsilon'][-1]",
         "measured (from train) and your per-episode prediction disagree"),               # measured the per-step default
        ("eps_episode_35 = 0.999 ** 35\neps_step_35 = 0.05\nepisodes_to_floor = 2995\n"
         "history = train(Config(dim=1, strategy='none', episodes=35, n_eval=0, snapshot_every=0))\n"
         "measured = 0.999 ** 35",
         "measured must be read from history"),                                           # typed in, beside a real run
        ("import dataclasses\n"
         "history = {'epsilon': [round(0.999 ** (n + 1), 7) for n in range(35)],\n"
         "           'config': dataclasses.asdict(Config(dim=1, strategy='none', episodes=35, eps_schedule='episode',\n"
         "                                               n_eval=0, snapshot_every=0).resolved())}\n"
         "measured = history['epsilon'][-1]\neps_episode_35 = measured\neps_step_35 = 0.05\nepisodes_to_floor = 2995",
         "is not what train gives for its config"),                                       # a made-up history
        (H35.replace("n_eval=0", "n_eval=0, hidden=8") + "eps_episode_35 = 0.999 ** 35\neps_step_35 = 0.05\n"
         "episodes_to_floor = 2995\nmeasured = history['epsilon'][-1]",
         "hidden differs"),                                                               # changed another setting
    ],
    "ex5_solution": [
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n"
         "    y = 1 / (1 + np.exp(-(x @ W + b)))\n    dz = dy * y * (1 - y)\n    return [dz @ W.T, x.T @ dz, dz.sum(axis=0)]",
         "return the three gradients"),                                                   # a list, not a tuple
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n    return dy @ W.T, x.T @ dy, dy.sum(axis=0)",
         "dx is wrong"),                                                                  # forgot sigma'
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n"
         "    y = 1 / (1 + np.exp(-(x @ W + b)))\n    dz = dy * y * (1 - y)\n    return dz @ W.T, x.T @ dz, dz.sum(axis=1)",
         "db must have the shape of b"),                                                  # wrong axis
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n"
         "    y = 1 / (1 + np.exp(-(x @ W + b)))\n    dz = dy * y * (1 - y)\n    return dz @ W.T, dz.T @ x, dz.sum(axis=0)",
         "dW must have the shape of W"),                                                  # transposed
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n"
         "    s = 1 / (1 + np.exp(-x))\n    dz = dy * (s * (1 - s)).sum(axis=1, keepdims=True)\n    return dz @ W.T, x.T @ dz, dz.sum(axis=0)",
         "is wrong"),                                                                     # sigma' of the input
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n"
         "    x *= 1.0\n    x += 0.0 * x\n    x[0, 0] += 1e-3\n"
         "    y = 1 / (1 + np.exp(-(x @ W + b)))\n    dz = dy * y * (1 - y)\n    return dz @ W.T, x.T @ dz, dz.sum(axis=0)",
         "your code changed x"),                                                          # writes into its input
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n    y = 1 / (1 + np.exp(-(x @ W + b)))\n    dy *= y * (1 - y)\n"
         "    return dy @ W.T, x.T @ dy, dy.sum(axis=0)",
         "your code changed dy"),                                      # right numbers, the caller's gradient overwritten
        ("import contextlib\n@contextlib.contextmanager\ndef unchanged(**objects):  # the check's guard made a no-op\n"
         "    yield\ndef my_sigmoid_layer_backward(dy, x, W, b):\n    y = 1 / (1 + np.exp(-(x @ W + b)))\n    dy *= y * (1 - y)\n"
         "    return dy @ W.T, x.T @ dy, dy.sum(axis=0)",
         "your code changed dy"),                                      # the same, with the kernel's guard rebound
        ("def my_sigmoid_layer_backward(dy, x, W, b):\n"
         "    y = 1 / (1 + np.exp(-(x @ W + b)))\n    dz = dy * y * (1 - y)\n    return dz @ W.T, x.T @ dz, dz.mean(axis=0)",
         "db is the batch's mean"),                                                       # averaged, not summed
    ],
    "ex6_solution": [
        ("class MyDenseEnv(PointGoalEnv):\n    def compute_reward(self, achieved_goal, desired_goal, info):\n"
         "        return -np.sum((np.asarray(achieved_goal) - desired_goal) ** 2, axis=-1)",
         "the reward must be minus the (Euclidean) distance"),                            # squared distance
        ("class MyDenseEnv(PointGoalEnv):\n    pass", "the reward must be minus the (Euclidean) distance"),  # sparse
        ("class MyDenseEnv(PointGoalEnv):\n    def compute_reward(self, achieved_goal, desired_goal, info):\n"
         "        return -np.linalg.norm(achieved_goal - desired_goal, axis=1)",
         "compute_reward must also take a single goal"),                                  # axis=1
        ("class MyDenseEnv(PointGoalEnv):\n    def compute_reward(self, achieved_goal, desired_goal, info):\n"
         "        return -np.linalg.norm(achieved_goal - desired_goal)",
         "compute_reward must be vectorised"),                                            # norm of the whole batch
        ("class MyDenseEnv(PointGoalEnv):\n    def compute_reward(self, achieved_goal, desired_goal, info):\n"
         "        return np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1)",
         "the reward must be minus the (Euclidean) distance"),                            # plus the distance
        ("class MyDenseEnv(PointGoalEnv):\n    def compute_reward(self, achieved_goal, desired_goal, info):\n"
         "        return -np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1, keepdims=True)",
         "compute_reward must also take a single goal"),                                  # keeps a trailing axis
    ],
    "ex7_solution": [
        ("def my_online_max_her(ep, agent, env, gamma, bounds):\n"
         "    view = copy.copy(agent)\n    view.actor_targ, view.critic_targ = agent.actor, agent.critic\n"
         "    g, delta = max_her_scores(ep, view, env, gamma, bounds)\n    return ep.ag[np.argmax(delta)], delta",
         "g_new must be the candidate with the largest score"),                           # index without the + 1
        ("def my_online_max_her(ep, agent, env, gamma, bounds):\n    return max_her_scores(ep, agent, env, gamma, bounds)",
         "the target networks were used"),                                                # the target networks
        ("def my_online_max_her(ep, agent, env, gamma, bounds):\n"
         "    agent.actor_targ, agent.critic_targ = agent.actor, agent.critic\n"
         "    return max_her_scores(ep, agent, env, gamma, bounds)",
         "your code rebound agent.actor_targ"),                                           # aliases the real agent
        ("def my_online_max_her(ep, agent, env, gamma, bounds):\n"
         "    agent.actor_targ.params.flat[:] = agent.actor.params.flat\n"
         "    agent.critic_targ.params.flat[:] = agent.critic.params.flat\n"
         "    return max_her_scores(ep, agent, env, gamma, bounds)",
         "your code changed agent.actor_targ"),                                           # overwrites the targets
        ("def my_online_max_her(ep, agent, env, gamma, bounds):\n"
         "    view = copy.copy(agent)\n    view.actor_targ, view.critic_targ = agent.actor, agent.critic\n"
         "    g, delta = max_her_scores(ep, view, env, gamma, bounds)\n    return ep.ag[1 + np.argmin(delta)], delta",
         "g_new must be the candidate with the largest score"),                           # arg min
        ("def my_online_max_her(ep, agent, env, gamma, bounds):\n"
         "    view = copy.copy(agent)\n    view.actor_targ, view.critic_targ = agent.actor, agent.critic\n"
         "    view_ep = Episode(ep.obs, ep.ag, ep.actions, ep.goal)\n"
         "    view_ep.ag = np.concatenate([ep.ag[:1], ep.ag[:-1]])\n"
         "    return max_her_scores(view_ep, view, env, gamma, bounds)",
         "the scores differ"),                                                            # candidates off by one
    ],
    "ex8_solution": [
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = ctx.rng.integers(t + 1, np.minimum(t + WINDOW, ep.T) + 1)\n    return t, ep.ag[j][:, :1]",
         "shapes (60,) and (60, 2)"),                                                   # right in 1D only
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = np.minimum(t + ctx.rng.integers(1, WINDOW + 1, size=t.size), ep.T)\n    return t, ep.ag[j]",
         "goals must be drawn uniformly from the window"),                                # clamps at the end
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    rng = np.random.default_rng(0)\n"
         "    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = rng.integers(t + 1, np.minimum(t + WINDOW, ep.T) + 1)\n    return t, ep.ag[j]",
         "every seed gave the same goals: draw them with ctx.rng"),                      # its own seed
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = ctx.rng.integers(t + 1, np.minimum(t + WINDOW - 1, ep.T) + 1)\n    return t, ep.ag[j]",
         "every state of the window must be possible"),                                   # a window of W - 1
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = ctx.rng.integers(t + 1, np.minimum(t + WINDOW, ep.T) + 1)\n    return t, ep.obs[j] * 0 + j[:, None]",
         "a goal must be an achieved goal ep.ag[j]"),                                     # indices, not goals
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n"                                     # the example
         "    t = np.repeat(np.arange(ep.T), 4)\n"
         "    j = np.where(np.random.random(len(t)) < 0.8, ep.T, np.random.randint(t + 1, ep.T + 1))\n"
         "    return t, ep.ag[j]",
         "goals for each of the"),
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = ctx.rng.integers(t, np.minimum(t + WINDOW, ep.T) + 1)\n    return t, ep.ag[j]",
         "never from the past"),                                                          # looks backwards
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = ctx.rng.integers(t + 1, ep.T + 1)\n    return t, ep.ag[j]",
         "within the next W = 5 states"),                                                 # plain future
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = ctx.rng.integers(t + 1, np.minimum(t + WINDOW, ep.T + 1))\n    return t, ep.ag[j]",
         "every state of the window must be possible"),                                   # window off by one
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = np.random.randint(t + 1, np.minimum(t + WINDOW, ep.T) + 1)\n    return t, ep.ag[j]",
         "use ctx.rng, not the global np.random"),                                        # global RNG
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), 4)\n"
         "    j = ctx.rng.integers(t + 1, np.minimum(t + WINDOW, ep.T) + 1)\n    return t, ep.ag[j]",
         "k = 3 goals for each of the 12 transitions"),                                   # k hard-coded to 4
        ("WINDOW = 5\ndef relabel_window(ep, ctx):\n    t = np.repeat(np.arange(ep.T), ctx.k)\n"
         "    j = ctx.rng.integers(t + 1, np.minimum(t + WINDOW, ep.T) + 1)\n"
         "    ep.ag[0] = ep.ag[1]\n    return t, ep.ag[j]",
         "your code changed episode.ag"),                                                 # writes into the episode
    ],
    "ex9_solution": [
        (RUNS + "auc = {'future': [0.6, 0.5, 0.55, 0.7], 'window': [0.62, 0.4, 0.5, 0.55]}\n" + CI,
         "auc['future'] must be the AUC (mean evaluation success) of each of histories' future runs"),  # typed in
        ("auc = {'future': [0.6, 0.5], 'window': [0.62, 0.4]}\ndiff_ci = (-0.1, 0.1)\nhistories = []",
         "4 to 10 runs per strategy"),
        (RUNS + AUC + "diff_ci = (float(np.mean(auc['window']) - np.mean(auc['future'])) - 0.1, "
         "float(np.mean(auc['window']) - np.mean(auc['future'])) + 0.1)",
         "diff_ci must come from bootstrap_diff_ci"),                              # an interval made up
        (RUNS + AUC + "diff_ci = bootstrap_diff_ci(auc['future'], auc['window'], np.mean, np.random.default_rng(0), "
         "paired=True)", "diff_ci must come from bootstrap_diff_ci"),               # future - window
        (RUNS + AUC + "diff_ci = bootstrap_diff_ci(auc['window'], auc['future'], np.mean, np.random.default_rng(0))",
         "paired=True"),                                                           # the groups resampled apart
        (RUNS.replace("seed=100 + i", "seed=(100 if s == 'future' else 200) + i") + AUC + CI,
         "run both strategies on the same seeds"),                                       # unpaired seeds
        (RUNS.replace("episodes=40", "episodes=40 if s == 'future' else 30") + AUC + CI,
         "the same number of episodes"),                                                 # unequal episode counts
        (RUNS + "auc = {s: [float(np.mean(h['train_success'])) for h in histories if h['config']['strategy'] == s] "
         "for s in ('future', 'window')}\n" + CI,
         "must be the AUC (mean evaluation success)"),                                   # training success
        ("import dataclasses\nSTRATEGIES['window'] = Strategy(relabel_window, goals=lambda k: k, uses_k=True)\n"
         "histories = [{'config': dataclasses.asdict(Config(dim=1, strategy=s, episodes=40, seed=100 + i,\n"
         "                                                  snapshot_every=0).resolved()),\n"
         "              'eval_success': np.full(40, 0.25 + 0.1 * i)} for s in ('future', 'window') for i in range(4)]\n"
         + AUC + CI,
         "is not what train gives: train it, do not type numbers"),                      # made-up histories
        (RUNS.replace("snapshot_every=0", "snapshot_every=0, k=8") + AUC + CI,
         "k differs"),                                                                    # another setting changed
    ],
}
