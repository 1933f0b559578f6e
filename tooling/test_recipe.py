"""Tests of tooling/recipe.py: OpenAI baselines' recipe, which maxher.train() calls at Algorithm 1's points, and the
float32 networks it trains (nets.MLP's dtype), each piece against an independent answer."""

import dataclasses
import re

import numpy as np
import pytest

import maxher
from envs import Box, PointGoalEnv
from maxher import Agent, Batch, Episode, policy, q_value, train
from nets import MLP, Adam, numerical_grad, rel_error, soft_update
from tooling import recipe
from tooling.config import MAX_UPDATES, RunConfig as Config
from tooling.recipe import Baselines, NoisyEpsilonGreedy, RunningNorm, agent_of, relabel_minibatch_future


def normwise_error(a, b):
    """||a - b|| / ||b||: how far a is from b as a whole, which stays meaningful where single entries cancel to ~0."""
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / np.linalg.norm(np.ravel(b)))


# float32's unit roundoff is 2^-24 ~ 6e-8.  A layer's product sums at most a few dozen rounded terms, each about
# that far off, and a backward pass chains a few layers (measured: about 1.2e-7, 2 u).  The bound 2e-5 is 300 u:
# loose enough for any BLAS's order of summation, and 10,000 times below what a wrong formula gives (~0.1 or more).
FLOAT32_GRADIENT_TOLERANCE = 2e-5


@pytest.mark.parametrize("out_activation", [None, "tanh"])
def test_float32_backward_matches_float64_finite_differences(out_activation):
    """Catches a float32 backward pass that is wrong (a missing mask, a dtype cast in the wrong place), or that
    silently runs in float64: its gradients against float64 centred differences of the same network, whose
    parameters are the float32 ones exactly."""
    rng = np.random.default_rng(5)
    net32 = MLP([4, 9, 9, 3], out_activation=out_activation, rng=rng, dtype=np.float32)
    net64 = MLP([4, 9, 9, 3], out_activation=out_activation, rng=rng)
    net64.params.flat[:] = net32.params.flat  # float32 numbers, held in float64
    x, w = rng.normal(size=(6, 4)), rng.normal(size=(6, 3))
    y, cache = net32.forward(x)
    grads, dx = net32.backward(w, cache)
    assert y.dtype == grads.flat.dtype == dx.dtype == np.float32 and all(c.dtype == np.float32 for c in cache)
    loss = lambda: np.sum(w * net64.forward(x)[0])  # noqa: E731
    for name in net64.params:
        assert normwise_error(grads[name], numerical_grad(loss, net64.params[name])) < FLOAT32_GRADIENT_TOLERANCE, name
    assert normwise_error(dx, numerical_grad(loss, x)) < FLOAT32_GRADIENT_TOLERANCE
    wrong = net32.backward(w * 0 + 1, cache)[0]  # the gradient of another loss: the check can tell
    assert normwise_error(wrong.flat, net32.backward(w, cache)[0].flat) > 0.1


def test_float32_adam_and_soft_update_follow_the_float64_ones():
    """Catches float32 Adam moments that drift from float64 Adam (a lost bias correction, an eps in the wrong dtype)
    or that are promoted to float64: 200 steps on the same float32 gradients, and Eq. (7) on the result."""
    rng = np.random.default_rng(6)
    nets32 = [MLP([3, 5, 2], rng=np.random.default_rng(1), dtype=np.float32) for _ in range(2)]
    nets64 = [MLP([3, 5, 2], rng=np.random.default_rng(1)) for _ in range(2)]
    for a, b in zip(nets64, nets32):
        a.params.flat[:] = b.params.flat
    opt32, opt64 = Adam(nets32[0].params, lr=1e-2), Adam(nets64[0].params, lr=1e-2)
    g32, g64 = nets32[0].params.zeros_like(), nets64[0].params.zeros_like()
    for _ in range(200):
        g32.flat[:] = rng.normal(size=g32.flat.shape)
        g64.flat[:] = g32.flat
        opt32.step(g32), opt64.step(g64)
    assert opt32.m.dtype == opt32.v.dtype == nets32[0].params.flat.dtype == np.float32
    moved = nets64[0].params.flat - nets64[1].params.flat  # 200 steps of about lr each
    assert normwise_error(nets32[0].params.flat - nets32[1].params.flat, moved) < 1e-4
    soft_update(nets32[1], nets32[0], 0.05), soft_update(nets64[1], nets64[0], 0.05)
    assert nets32[1].params.flat.dtype == np.float32
    assert normwise_error(nets32[1].params.flat, nets64[1].params.flat) < 1e-6


def test_float32_runs_train_in_float32_and_float64_stays_the_default():
    """Catches Config.dtype not reaching the networks, their optimisers or gradient buffers, and a default that is
    not float64 on the paper's tasks."""
    assert Config(dim=1).resolved().dtype == Config(dim=2).resolved().dtype == "float64"
    agent = train(Config(dim=1, strategy="future", episodes=3, dtype="float32", seed=1))["agent"]  # the recipe's
    for net, opt, grads in ((agent.actor, agent.actor_opt, agent.actor_grads),
                            (agent.critic, agent.critic_opt, agent.critic_grads)):
        assert {net.params.flat.dtype, opt.m.dtype, opt.v.dtype, grads.flat.dtype} == {np.dtype(np.float32)}
    with pytest.raises(ValueError, match="dtype must be 'float64' or 'float32', got 'float16'"):
        Config(dtype="float16")


def test_running_norm_is_numpys_mean_and_std_of_everything_seen():
    """Catches running statistics that drift from the data's mean and (population) std when fed in uneven
    chunks, a std without its floor, and a normalisation or clip applied in the wrong order."""
    rng = np.random.default_rng(0)
    data = np.column_stack([rng.normal(3.0, 2.0, 1000), rng.uniform(-1, 1, 1000), np.full(1000, 7.0),
                            rng.normal(0, 500.0, 1000)])
    norm = RunningNorm(4, clip=5.0)
    assert np.array_equal(norm(np.array([[1.0, -7.0, 0.5, 300.0]])), [[1.0, -5.0, 0.5, 5.0]])  # before any update
    for chunk in np.split(data, [1, 30, 400, 401]):
        norm.update(chunk)
    seen = np.clip(data, -200, 200)  # baselines clips the raw input to +-200 first
    assert np.allclose(norm.mean, seen.mean(axis=0), rtol=1e-12, atol=1e-12)
    assert np.allclose(norm.std[:2], seen.std(axis=0)[:2], rtol=1e-9)
    assert norm.std[2] == 0.01  # a constant input: the floor eps, not 0
    x = rng.normal(3.0, 2.0, (50, 4))
    expected = np.clip((np.clip(x, -200, 200) - seen.mean(axis=0)) / np.maximum(seen.std(axis=0), 0.01), -5, 5)
    assert np.allclose(norm(x), expected, rtol=1e-9, atol=1e-12)


def normalised_agent(rng):
    """A 2D agent with normalised inputs whose statistics are far from 0 and 1."""
    agent = agent_of(Config(dim=2, hidden=6, normalise=True), (2, 2, 2), rng)
    recipe.observe(agent, rng.normal(4.0, 3.0, (200, 2)), rng.normal(-2.0, 0.5, (200, 2)))
    return agent


def test_normalised_networks_keep_their_gradients_and_share_statistics_with_their_targets():
    """Catches normalisation that breaks the hand-written gradients (Eq. 6, and dQ/da, which must stay the
    derivative with respect to the raw action), a target network with statistics of its own, or an action
    that gets normalised too."""
    rng = np.random.default_rng(1)
    agent = normalised_agent(rng)
    o, g, a = rng.normal(4.0, 3.0, (7, 2)), rng.normal(-2.0, 0.5, (7, 2)), rng.uniform(-1, 1, (7, 2))

    def minus_j():
        act, _ = policy(agent.actor, o, g)
        return -np.mean(q_value(agent.critic, o, act, g)[0])

    loss, grads = maxher.compute_loss_pi(agent, o, g)
    for name in agent.actor.params:
        assert rel_error(grads[name], numerical_grad(minus_j, agent.actor.params[name])) < 1e-6, name
    q, cache = q_value(agent.critic, o, a, g)
    _, dx = agent.critic.backward(np.ones((7, 1)), cache, param_grads=False)
    dq_da = numerical_grad(lambda: q_value(agent.critic, o, a, g)[0].sum(), a)
    assert rel_error(dx[:, 2:4], dq_da) < 1e-6
    assert agent.critic_targ.inputs is agent.critic.inputs and agent.actor_targ.inputs.parts[0][0] is agent.obs_norm
    plain = MLP(agent.critic.sizes)
    plain.params.flat[:] = agent.critic.params.flat
    z = np.column_stack([agent.obs_norm(o), a, agent.goal_norm(g)])  # the action passes as it is
    assert np.allclose(plain.forward(z)[0][:, 0], q, rtol=1e-12, atol=1e-12)


def test_a_normalised_network_saves_and_loads_its_statistics(tmp_path):
    """Catches --eval of a normalised run with the statistics lost (every action wrong), or a plain file taken
    for a normalised network without a word."""
    rng = np.random.default_rng(2)
    agent = normalised_agent(rng)
    agent.actor.save(tmp_path / "actor.npz")
    other = agent_of(Config(dim=2, hidden=6, normalise=True), (2, 2, 2), np.random.default_rng(9))
    other.actor.load(tmp_path / "actor.npz")
    o, g = rng.normal(4.0, 3.0, (5, 2)), rng.normal(-2.0, 0.5, (5, 2))
    assert np.array_equal(policy(other.actor, o, g)[0], policy(agent.actor, o, g)[0])
    with pytest.raises(ValueError, match=r"actor.npz holds parameters .*norm0_sum.*, but this network"):
        Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng).actor.load(tmp_path / "actor.npz")  # plain: refused
    Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng).actor.save(tmp_path / "plain.npz")
    with pytest.raises(ValueError, match="holds no input statistics"):
        other.actor.load(tmp_path / "plain.npz")


def test_action_noise_is_gaussian_around_the_actor_and_stays_in_the_box():
    """Catches noise of the wrong scale (baselines: noise_eps times the half-width), noise that is not centred
    on the actor's action, an action pushed outside the box, and noise 0 that still draws from the generator."""
    class Fixed:
        def __init__(self, mu):
            self.mu = np.array(mu)

        def act(self, o, g):
            return self.mu.copy()

    box = Box(np.array([-2.0, -1.0]), np.array([2.0, 1.0]))  # half-widths 2 and 1
    cfg = Config(dim=2, eps_start=0.0, eps_min=0.0, action_noise=0.2).resolved()
    explore = NoisyEpsilonGreedy(cfg, box, np.random.default_rng(0))
    draws = np.array([explore.action(Fixed([0.5, 0.0]), None, None) for _ in range(20_000)])
    assert np.allclose(draws.mean(axis=0), [0.5, 0.0], atol=5 * 0.4 / np.sqrt(20_000))
    assert np.allclose(draws.std(axis=0), [0.4, 0.2], rtol=0.03)  # 0.2 x half-width, per coordinate
    edge = np.array([explore.action(Fixed([1.9, 0.95]), None, None) for _ in range(2_000)])
    assert edge.max(axis=0).tolist() == [2.0, 1.0] and (edge <= box.high).all()
    quiet = NoisyEpsilonGreedy(dataclasses.replace(cfg, action_noise=0.0), box, np.random.default_rng(0))
    assert quiet.action(Fixed([0.5, 0.0]), None, None).tolist() == [0.5, 0.0]
    reference = np.random.default_rng(0)
    reference.random()  # the one draw of the epsilon test
    assert quiet.rng.random() == reference.random()  # and nothing else was drawn


def test_fetch_takes_baselines_recipe_and_the_other_tasks_leave_it_off():
    """Catches a Fetch run without OpenAI baselines' choices (baselines/her/experiment/config.py, DEFAULT_PARAMS),
    the recipe leaking into the paper's tasks or the maze, and replay_k forced on a strategy it cannot serve."""
    baselines = dict(hidden=256, depth=3, batch_size=256, lr_actor=1e-3, lr_critic=1e-3, tau=0.05, gamma=0.98,
                     action_l2=1.0, action_noise=0.2, eps_start=0.3, eps_min=0.3, normalise=True, norm_clip=5.0,
                     replay_k=4)  # polyak 0.95 is tau 0.05; random_eps 0.3 is eps held at 0.3; gamma 1 - 1/T, T = 50
    fetch = Config(env="FetchReach-v4", strategy="future").resolved()
    assert {k: getattr(fetch, k) for k in baselines} == baselines
    assert (fetch.updates, fetch.target_update) == (20, "episode")  # 40 steps per cycle of 2 episodes, then Eq. (7)
    assert Config(env="FetchPush-v4", strategy="max").resolved().replay_k == 0  # max stores its goals
    for plain in (Config(dim=1), Config(dim=2), Config(env="PointMaze_UMaze-v3", strategy="future")):
        p = plain.resolved()
        assert (p.normalise, p.action_noise, p.action_l2, p.updates, p.replay_k, p.eps_start) == (False, 0, 0, 0, 0, 1)
    for bad, message in ((dict(env="FetchReach-v4", strategy="max", replay_k=4), "needs strategy 'future'"),
                         (dict(strategy="future", replay_k=4), "replay_k needs updates > 0"),
                         (dict(strategy="future", replay_k=-1, updates=1), "replay_k must be non-negative")):
        with pytest.raises(ValueError, match=re.escape(message)):
            Config(**bad)


def test_the_recipe_fields_are_checked():
    """Catches a recipe option that accepts a value training cannot use."""
    for bad, message in ((dict(action_noise=-0.1), "action_noise must lie in [0, 10]"),
                         (dict(action_noise=1e308), "action_noise must lie in [0, 10]"),  # it overflowed
                         (dict(action_l2=-1.0), "action_l2 must lie in [0, 1000]"),
                         (dict(norm_clip=0.0), "norm_clip must be positive"),
                         (dict(updates=-1), "updates must lie in [0, 10,000]"),
                         (dict(updates=10 ** 11), "updates must lie in [0, 10,000]"),  # a typo: 95 years
                         (dict(target_update="cycle"), "target_update must be 'step' or 'episode'")):
        with pytest.raises(ValueError, match=re.escape(message)):
            Config(**bad)
    Config(updates=MAX_UPDATES, action_noise=10.0, action_l2=1e3)  # the bounds themselves are allowed


@pytest.mark.parametrize("updates, target_update", [(0, "step"), (5, "step"), (5, "episode"), (0, "episode")])
def test_optimisation_and_target_updates_follow_the_schedule(monkeypatch, updates, target_update):
    """Catches a schedule that still optimises every step, runs the wrong number of updates after an episode,
    or moves the target networks more or less often than asked."""
    calls = []
    for name in ("optimise", "update_targets"):
        real = getattr(maxher, name)
        monkeypatch.setattr(maxher, name, lambda *a, _real=real, _name=name, **k: calls.append(_name) or _real(*a, **k))
    cfg = Config(dim=1, strategy="final", episodes=4, batch_size=4, n_eval=0, updates=updates,
                 target_update=target_update)
    hist = maxher.train(cfg)  # a RunConfig names its recipe: train() calls it
    expected, stored, episodes_optimised = 0, 0, 0  # the schedule worked out from the episodes' lengths
    for length in hist["train_length"].astype(int):
        before = expected
        for _ in range(length):
            stored += 1
            expected += 1 if not updates and stored >= 4 else 0  # one step per env step once R holds a batch
        stored += length  # "final": one relabelled transition per transition
        expected += updates if stored >= 4 else 0
        episodes_optimised += expected > before
    assert calls.count("optimise") == expected > 0
    assert calls.count("update_targets") == (expected if target_update == "step" else episodes_optimised)


def test_minibatch_future_draws_each_later_goal_of_its_own_episode_uniformly():
    """Catches baselines' replay_k relabelling with the wrong probability, a goal from another episode or from the
    transition's past, a ring that loses the rest of an episode when it wraps, and r / done left as stored."""
    env = PointGoalEnv(1, tolerance=0.05)
    cfg = Config(dim=1, strategy="future", updates=1, replay_k=4, buffer_size=8, batch_size=8).resolved()
    buffer = maxher.ReplayBuffer(1, 1, 1, 8)
    rng = np.random.default_rng(0)
    schedule = Baselines(cfg, Agent(1, 1, 1, cfg, rng), buffer, maxher.EpsilonGreedy(cfg, env.action_space, rng), env,
                         rng, (-np.inf, np.inf), maxher.never)  # its arrays beside R
    episodes = {"A": [0.0, 1.0, 2.0, 3.0], "B": [10.0, 11.0, 12.0, 13.0, 14.0]}  # ag[0..T] of two episodes
    stored = []  # A fills slots 0-2, B 3-6, then A2 (A + 100) slots 7, 0, 1: over A's first two, round the ring
    for name in ("A", "B", "A2"):
        ag = np.array(episodes[name[0]]) + (100.0 if name == "A2" else 0.0)
        T = len(ag) - 1
        for t in range(T):  # the stored goal 50 is nobody's achieved goal: reward -1, not terminal
            buffer.add(Batch.one(ag[t:t + 1], np.zeros(1), -1.0, ag[t + 1:t + 2], np.array([50.0]), False))
        schedule.store(Episode(ag[:, None], ag[:, None], np.zeros((T, 1)), np.array([50.0])), None)  # no update
        stored += [(ag[t], sorted(ag[t + 1:])) for t in range(T)]
    later = {o: goals for o, goals in stored[-buffer.n:]}  # what survives in the ring of 8: the goals after each t
    assert len(later) == 8 and 0.0 not in later and 1.0 not in later and 2.0 in later  # A's last one survives
    rng = np.random.default_rng(0)
    slots = [rng.integers(0, buffer.n, size=256) for _ in range(80)]
    draws = [relabel_minibatch_future(buffer.rows(i), i, schedule.ag2, schedule.left, 0.8, env, rng) for i in slots]
    o, g, r, done = (np.concatenate([getattr(b, f) for b in draws]) for f in ("o", "g", "r", "done"))
    o, g = o[:, 0], g[:, 0]
    relabelled = g != 50.0
    n = len(o)
    assert abs(relabelled.mean() - 0.8) < 5 * np.sqrt(0.8 * 0.2 / n)  # 1 - 1 / (1 + 4)
    assert (r[~relabelled] == -1.0).all() and (done[~relabelled] == 0.0).all()  # the others as stored
    for start, goals in later.items():
        mine = relabelled & (o == start)
        assert set(g[mine]) <= set(goals)  # later in its own episode, never its past or another episode
        counts = np.array([(g[mine] == x).sum() for x in goals])
        expected = mine.sum() / len(goals)
        assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected) + 1), (start, counts)  # uniform over them
        reached = mine & (g == goals[0])  # the goal is the very next state: reached, so terminal and paid 100
        assert reached.any() and (r[reached] == 100.0).all() and (done[reached] == 1.0).all()
        assert (r[mine & (g != goals[0])] == -1.0).all() and (done[mine & (g != goals[0])] == 0.0).all()


def test_replay_k_stores_no_relabelled_copies_and_draws_at_every_minibatch(monkeypatch):
    """Catches replay_k storing future's k copies as well as drawing goals at minibatch time (twice the
    relabelling), and minibatches that never go through the minibatch-time relabelling."""
    added, drawn = [], []
    real_add, real_relabel = maxher.ReplayBuffer.add, recipe.relabel_minibatch_future
    monkeypatch.setattr(maxher.ReplayBuffer, "add", lambda self, b: added.append(len(b.r)) or real_add(self, b))
    monkeypatch.setattr(recipe, "relabel_minibatch_future", lambda *a: drawn.append(len(a[1])) or real_relabel(*a))
    hist = maxher.train(Config(dim=1, strategy="future", episodes=3, batch_size=8, n_eval=0, updates=3, replay_k=4))
    assert sum(added) == hist["train_length"].sum() and set(added) == {1}  # only the env's own transitions
    assert drawn == [8] * 9  # 3 updates after each of 3 episodes, each a minibatch of 8
    assert Config(dim=1, strategy="future").resolved().replay_k == 0  # the paper's tasks store future's goals


def test_a_stop_reaches_the_updates_after_an_episode():
    """Catches a stop that waits for every one of OpenAI baselines' per-episode updates (a typo of --updates
    could make them hours): the stop is polled before each."""
    calls = []

    def stop_after_three():
        calls.append(1)
        return len(calls) > 3 + 3 * 5  # 5 steps of the first episode polled, then three updates

    class Five(PointGoalEnv):
        def __init__(self):
            super().__init__(dim=1, max_steps=5)

    hist = train(Config(dim=1, strategy="final", episodes=2, updates=MAX_UPDATES, batch_size=4, n_eval=0, seed=0),
                 env_factory=Five, should_stop=stop_after_three)
    assert hist["interrupted"] and len(hist["episode"]) == 0


def test_a_config_names_the_recipe_only_where_it_asks_for_it_and_the_recipe_off_is_alg_1_number_for_number():
    """Catches maxher.train(RunConfig(...)) training a recipe field without the recipe (silently Alg. 1), the recipe
    taken where nothing asks for it, and Baselines that, with every option off, draws or optimises differently."""
    for asked in (dict(updates=2), dict(strategy="future", updates=2, replay_k=4), dict(normalise=True),
                  dict(target_update="episode"), dict(action_l2=0.5), dict(action_noise=0.1), dict(dtype="float32")):
        assert Config(dim=1, **asked).recipe is Baselines, asked
    assert Config(dim=1).recipe is None and maxher.Config(dim=1).recipe is None
    cfg = Config(dim=2, strategy="future", episodes=3, seed=7)
    plain, recipe_off = train(cfg), train(cfg, recipe=Baselines)
    for key in maxher.METRICS:
        if key != "wall_time":
            assert np.array_equal(plain[key], recipe_off[key], equal_nan=True), key
    assert np.array_equal(plain["agent"].critic.params.flat, recipe_off["agent"].critic.params.flat)
    core = maxher.train(maxher.Config(dim=2, strategy="future", episodes=3, seed=7))  # the six files' own
    assert np.array_equal(plain["agent"].critic.params.flat, core["agent"].critic.params.flat)


@pytest.mark.parametrize("action_l2", [0.0, 0.7])
def test_the_actor_loss_with_the_action_penalty_matches_finite_differences(action_l2):
    """Catches a wrong gradient of baselines' action_l2 penalty, an actor update that writes into the critic, and a
    penalty of 0 that is not Eq. (6) to the bit."""
    rng = np.random.default_rng(1)
    agent = Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng)
    o, g = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))

    def minus_j():  # -J, plus the penalty
        a, _ = policy(agent.actor, o, g)
        return -np.mean(q_value(agent.critic, o, a, g)[0]) + action_l2 * np.mean(a ** 2)

    loss, grads = recipe.actor_loss(action_l2)(agent, o, g)
    assert loss == pytest.approx(minus_j(), abs=1e-12)
    critic_before = agent.critic.params.flat.copy()
    for name in agent.actor.params:
        assert rel_error(grads[name], numerical_grad(minus_j, agent.actor.params[name])) < 1e-6, name
    assert np.array_equal(agent.critic.params.flat, critic_before)
    if not action_l2:
        assert np.array_equal(grads.flat, maxher.compute_loss_pi(agent, o, g)[1].flat)


