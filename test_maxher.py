"""Tests of the core: nets.py, envs.py, maxher.py and experiments.ipynb.  They import nothing but the core.

Each compares the code with something independent of it: centred finite differences,
values worked out by hand, or a plain re-derivation.  The support code's tests are beside it
(tooling/test_*.py, with the repository's own in tooling/test_repository.py), the studies' in
studies/test_studies.py, the classroom's in course/test_classroom.py.

Run:  python -m pytest -q test_maxher.py      (the six design files alone)
      python -m pytest -q                     (the repository: every test)
"""

import dataclasses
import inspect
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import maxher
import nets
from envs import Box, PointGoalEnv
from maxher import (STRATEGIES, Agent, Batch, Config, Episode, RelabelContext, bellman_target,
                    compute_loss_pi, compute_loss_q, first_reach, max_her_scores, policy, q_value,
                    relabel_stats, relabelled_transitions, run_seeds, trailing_mean, train)
from nets import MLP, Adam, numerical_grad, rel_error, soft_update

HERE = Path(__file__).resolve().parent
CORE_STRATEGIES = ("none", "final", "future", "episode", "random", "max")  # the paper's and HER's


@pytest.fixture(autouse=True)
def core_registry(monkeypatch):
    """Each test sees the registry as the six files hold it: in the repository's test run another test's import of
    tooling/variants.py may have registered the variants beyond the paper, which need the repository's RunConfig."""
    monkeypatch.setattr(maxher, "STRATEGIES", {name: STRATEGIES[name] for name in CORE_STRATEGIES})


def constant_critic_agent(c, gamma=0.5):
    """A 1D agent whose critic and target critic output the constant c everywhere (for by-hand values)."""
    agent = Agent(1, 1, 1, Config(hidden=3, gamma=gamma).resolved(), np.random.default_rng(0))
    agent.critic.make_constant(c), agent.critic_targ.make_constant(c)
    return agent


# ----------------------------------------------------------------------------
# nets.py
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("sizes", [[3, 5, 2], [4, 7, 6, 1], [2, 3, 3, 3, 4]])
@pytest.mark.parametrize("out_activation", [None, "tanh"])
def test_mlp_backward_matches_finite_differences(sizes, out_activation):
    """Catches a wrong backward pass (a missing ReLU mask or tanh', a transposed weight gradient) in any layer."""
    rng = np.random.default_rng(len(sizes) + (out_activation is None))
    net = MLP(sizes, out_activation=out_activation, rng=rng)
    x = rng.normal(size=(6, sizes[0]))
    w = rng.normal(size=(6, sizes[-1]))  # L = sum(w * y): dL/dy = w

    def loss():
        return np.sum(w * net.forward(x)[0])

    _, cache = net.forward(x)
    grads, dx = net.backward(w, cache)
    assert list(grads) == list(net.params)
    for name in net.params:
        assert grads[name].shape == net.params[name].shape
        assert rel_error(grads[name], numerical_grad(loss, net.params[name])) < 1e-6, name
    assert rel_error(dx, numerical_grad(loss, x)) < 1e-6


def test_forward_keeps_nothing_on_the_network():
    """Two forwards, then the two backwards out of order: each uses its own cache."""
    rng = np.random.default_rng(0)
    net = MLP([3, 4, 1], rng=rng)
    x1, x2 = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    _, c1 = net.forward(x1)
    _, c2 = net.forward(x2)
    g2, _ = net.backward(np.ones((5, 1)), c2)
    g1, _ = net.backward(np.ones((5, 1)), c1)
    _, c1_fresh = net.forward(x1)
    g1_fresh, _ = net.backward(np.ones((5, 1)), c1_fresh)
    assert np.array_equal(g1.flat, g1_fresh.flat)
    assert not np.allclose(g1.flat, g2.flat)


def test_mlp_forward_by_hand():
    """Catches a forward pass that skips a bias, the ReLU or the tanh, or params that are not views of .flat."""
    net = MLP([2, 2, 1], out_activation="tanh", rng=np.random.default_rng(0))
    net.params["W1"] = [[1.0, -1.0], [2.0, 0.5]]
    net.params["b1"] = [0.0, -1.0]
    net.params["W2"] = [[0.5], [-2.0]]
    net.params["b2"] = [0.25]
    y, _ = net.forward(np.array([[1.0, 1.0]]))
    # hidden: relu([1+2, -1+0.5-1]) = [3, 0]; out: tanh(0.5*3 + 0.25)
    assert y[0, 0] == pytest.approx(np.tanh(1.75), abs=1e-15)
    assert net.params.flat[0] == 1.0  # params are views into one flat vector


def test_mlp_init_is_pytorch_default_and_seeded():
    """Catches an initialisation that ignores its Generator or uses another range than PyTorch's U(+-1/sqrt(fan_in))."""
    a = MLP([9, 20, 1], rng=np.random.default_rng(3))
    b = MLP([9, 20, 1], rng=np.random.default_rng(3))
    assert np.array_equal(a.params.flat, b.params.flat)
    assert np.abs(a.params["W1"]).max() <= 1 / 3 and np.abs(a.params["W2"]).max() <= 1 / np.sqrt(20)
    assert np.abs(a.params["W1"]).max() > 0.25  # really uses the whole U(-1/sqrt(9), 1/sqrt(9))


def test_mlp_rejects_bad_arguments():
    """Catches an MLP built silently from an unknown activation or a single layer width."""
    with pytest.raises(ValueError, match="out_activation"):
        MLP([2, 3, 1], out_activation="sigmoid")
    with pytest.raises(ValueError, match="sizes"):
        MLP([2])


def test_adam_first_two_steps_by_hand():
    """Catches Adam without bias correction, with eps in the wrong place, or with the moments updated wrongly."""
    p = MLP([1, 1], rng=np.random.default_rng(0))  # W1 (1, 1), b1 (1,)
    p.params["W1"] = [[1.0]]
    p.params["b1"] = [-2.0]
    opt = Adam(p.params, lr=0.1, betas=(0.9, 0.999), eps=1e-8)
    g = p.params.zeros_like()
    g.flat[:] = [0.5, -2.0]
    opt.step(g)
    # Step 1: m = 0.1 g, v = 0.001 g^2; m^ = g, v^ = g^2 -> theta -= 0.1 * g/(|g| + 1e-8)
    assert p.params["W1"][0, 0] == pytest.approx(1.0 - 0.1 * 0.5 / (0.5 + 1e-8), abs=1e-12)
    assert p.params["b1"][0] == pytest.approx(-2.0 + 0.1 * 2.0 / (2.0 + 1e-8), abs=1e-12)
    g.flat[:] = [1.0, 1.0]
    opt.step(g)
    # Step 2 for W1: m = 0.9*0.05 + 0.1*1 = 0.145, v = 0.999*0.00025 + 0.001*1 = 0.00124975
    # m^ = 0.145/0.19, v^ = 0.00124975/0.001999
    m_hat, v_hat = 0.145 / 0.19, 0.00124975 / 0.001999
    expected = 1.0 - 0.1 * 0.5 / (0.5 + 1e-8) - 0.1 * m_hat / (np.sqrt(v_hat) + 1e-8)
    assert p.params["W1"][0, 0] == pytest.approx(expected, abs=1e-12)
    # b1: m = 0.9*(-0.2) + 0.1 = -0.08, v = 0.999*0.004 + 0.001 = 0.004996
    m_hat, v_hat = -0.08 / 0.19, 0.004996 / 0.001999
    expected = -2.0 + 0.1 * 2.0 / (2.0 + 1e-8) - 0.1 * m_hat / (np.sqrt(v_hat) + 1e-8)
    assert p.params["b1"][0] == pytest.approx(expected, abs=1e-12)


def test_soft_update_by_hand():
    """Catches erratum 1 (the target becoming the online network) or tau applied to the wrong side of Eq. (7)."""
    src = MLP([1, 2], rng=np.random.default_rng(0))
    tgt = src.copy()
    src.params["W1"] = [[4.0, -2.0]]
    src.params["b1"] = [1.0, 0.0]
    tgt.params["W1"] = [[0.0, 2.0]]
    tgt.params["b1"] = [1.0, 10.0]
    soft_update(tgt, src, 0.25)  # Eq. (7): 0.25 * src + 0.75 * tgt
    assert np.array_equal(tgt.params["W1"], [[1.0, 1.0]])
    assert np.array_equal(tgt.params["b1"], [1.0, 7.5])
    assert np.array_equal(src.params["W1"], [[4.0, -2.0]])  # the source is untouched


def test_copy_is_independent():
    """Catches target networks that share memory with the online ones (Alg. 1, line 2)."""
    a = MLP([2, 3, 1], rng=np.random.default_rng(0))
    b = a.copy()
    assert np.array_equal(a.params.flat, b.params.flat)
    b.params["W1"][0, 0] += 1.0
    assert a.params["W1"][0, 0] != b.params["W1"][0, 0]


def test_pickled_network_keeps_its_parameters_as_views():
    """Worker processes receive networks by pickle: the entries must still be views of .flat."""
    import pickle

    a = MLP([2, 3, 1], out_activation="tanh", rng=np.random.default_rng(0))
    b = pickle.loads(pickle.dumps(a))
    x = np.array([[0.5, -1.0]])
    assert np.array_equal(a.forward(x)[0], b.forward(x)[0])
    b.params.flat[:] = 0.0  # through the flat vector ...
    assert np.all(b.params["W1"] == 0.0) and np.all(b.forward(x)[0] == 0.0)  # ... every layer sees it
    assert np.any(a.params["W1"] != 0.0)


def test_save_load_roundtrip_and_shape_mismatch(tmp_path):
    """Catches a save that loses parameters, a load that accepts wrong shapes or junk, and temp files left behind."""
    a = MLP([2, 3, 1], rng=np.random.default_rng(0))
    a.save(tmp_path / "a.npz")
    b = MLP([2, 3, 1], rng=np.random.default_rng(1)).load(tmp_path / "a.npz")
    assert np.array_equal(a.params.flat, b.params.flat)
    with pytest.raises(ValueError, match="needs"):
        MLP([2, 4, 1]).load(tmp_path / "a.npz")
    with pytest.raises(FileNotFoundError, match="no parameter file"):
        MLP([2, 3, 1]).load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a readable"):
        MLP([2, 3, 1]).load(tmp_path / "junk.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "junk.npz"]  # no temp files left


# ----------------------------------------------------------------------------
# envs.py
# ----------------------------------------------------------------------------
def put(env, pos, goal):
    """Start an episode with the robot at ``pos`` and the goal at ``goal``."""
    env.reset(seed=0)
    env._pos, env._goal = np.array(pos, dtype=float), np.array(goal, dtype=float)


def test_env_dynamics_1d_and_2d():
    """Catches dynamics other than s' = s + a dt, or an observation that is not the achieved goal."""
    env = PointGoalEnv(dim=1, dt=0.1)
    put(env, [1.0], [4.0])
    obs, r, term, trunc, info = env.step(np.array([0.5]))
    assert obs["observation"] == pytest.approx([1.05], abs=1e-15)  # s' = s + a dt
    assert np.array_equal(obs["achieved_goal"], obs["observation"])
    assert np.array_equal(obs["desired_goal"], [4.0])
    assert (r, term, trunc, info["is_success"]) == (-1.0, False, False, False)
    env = PointGoalEnv(dim=2, dt=0.5)
    put(env, [0.0, 0.0], [1.0, 1.0])
    obs, *_ = env.step(np.array([1.0, -0.5]))
    assert obs["observation"] == pytest.approx([0.5, -0.25], abs=1e-15)


def test_env_clips_actions_and_walls():
    """Catches actions that are not clipped to [-1, 1] and a robot that leaves the box."""
    env = PointGoalEnv(dim=1, dt=0.1)
    put(env, [0.0], [4.0])
    obs, *_ = env.step(np.array([7.0]))  # clipped to 1
    assert obs["observation"] == pytest.approx([0.1], abs=1e-15)
    put(env, [4.95], [0.0])
    obs, *_ = env.step(np.array([1.0]))  # the wall at +5
    assert obs["observation"][0] == 5.0
    env = PointGoalEnv(dim=2, dt=1.0)
    put(env, [-1.0, 1.0], [0.0, 0.0])
    obs, *_ = env.step(np.array([-1.0, 1.0]))
    assert np.array_equal(obs["observation"], [-1.5, 1.5])  # the 3 x 3 square's corner


def test_env_reward_and_termination_at_the_tolerance():
    """Catches an off-by-the-boundary tolerance (< instead of <=) and stepping after the episode ended."""
    env = PointGoalEnv(dim=1, dt=1.0, tolerance=0.25)  # binary fractions: exact arithmetic
    put(env, [0.0], [1.25])
    obs, r, term, trunc, info = env.step(np.array([1.0]))  # distance exactly 0.25: reached
    assert (r, term, trunc, info["is_success"]) == (100.0, True, False, True)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0]))
    put(env, [0.0], [1.5])
    obs, r, term, trunc, info = env.step(np.array([1.0]))  # distance 0.5: not reached
    assert (r, term, trunc, info["is_success"]) == (-1.0, False, False, False)
    env = PointGoalEnv(dim=2)
    d = np.array([[0.0, 0.05], [0.03, 0.04], [0.0, 0.0500001]])  # norms 0.05, 0.05, > 0.05
    assert env.compute_reward(d, np.zeros((3, 2)), {}).tolist() == [100.0, 100.0, -1.0]


def test_env_truncates_at_the_step_limit_without_terminating():
    """Catches a time limit reported as termination, or an episode that never ends."""
    env = PointGoalEnv(dim=1, max_steps=3)
    put(env, [-4.0], [4.0])
    flags = [env.step(np.array([0.0]))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_env_compute_reward_is_vectorised():
    """Catches a compute_reward that only works on one goal at a time or disagrees with compute_terminated."""
    env = PointGoalEnv(dim=2)
    rng = np.random.default_rng(0)
    ag = rng.uniform(-0.1, 0.1, size=(50, 2))
    g = rng.uniform(-0.1, 0.1, size=(50, 2))
    batch = env.compute_reward(ag, g, {})
    assert batch.shape == (50,)
    scalar = [env.compute_reward(ag[i], g[i], {}) for i in range(50)]
    assert np.array_equal(batch, scalar)
    assert set(batch) == {-1.0, 100.0}
    assert np.array_equal(env.compute_terminated(ag, g, {}), batch == 100.0)
    env1 = PointGoalEnv(dim=1)
    assert env1.compute_reward(np.array([[0.0], [1.0]]), np.array([[0.01], [0.0]]), {}).tolist() == [100.0, -1.0]


def test_step_pays_the_reward_that_compute_reward_defines():
    """One definition of the reward: a subclass overriding compute_reward changes step's reward too."""
    class Dense(PointGoalEnv):
        def compute_reward(self, achieved_goal, desired_goal, info):
            return -np.linalg.norm(np.asarray(achieved_goal) - desired_goal, axis=-1)

    env = Dense(dim=1, dt=1.0)
    put(env, [0.0], [3.0])
    _, r, *_ = env.step(np.array([1.0]))
    assert r == -2.0


def test_env_seeding():
    """Catches an env whose reset(seed) does not reproduce, or whose unseeded reset restarts the stream."""
    def start(seed, dim=2):
        obs, _ = PointGoalEnv(dim=dim).reset(seed=seed)
        return np.concatenate([obs["observation"], obs["desired_goal"]])

    assert np.array_equal(start(5), start(5))
    assert not np.array_equal(start(5), start(6))
    assert np.array_equal(start(5, dim=1), start(5, dim=1))
    env = PointGoalEnv(dim=1)
    first = env.reset(seed=1)[0]["desired_goal"]
    second = env.reset()[0]["desired_goal"]  # continues the seeded stream
    assert first != second
    env2 = PointGoalEnv(dim=1)
    env2.reset(seed=1)
    assert env2.reset()[0]["desired_goal"] == second


def test_env_starts_and_goals_cover_the_box_and_never_start_solved():
    """Catches starts and goals drawn from part of the box, or episodes won at t = 0."""
    for dim, half in ((1, 5.0), (2, 1.5)):
        env = PointGoalEnv(dim=dim)
        env.reset(seed=0)
        pts = []
        for _ in range(500):
            obs, _ = env.reset()
            pts.append([obs["observation"], obs["desired_goal"]])
            assert np.linalg.norm(obs["observation"] - obs["desired_goal"]) > env.tolerance
        pts = np.array(pts)
        assert np.all(np.abs(pts) <= half) and np.abs(pts).max() > 0.95 * half


@pytest.mark.parametrize("action, message", [
    (np.array([0.1, 0.2]), "shape"),
    (np.array([[0.1]]), "shape"),
    (np.array([np.nan]), "finite"),
    (np.array([np.inf]), "finite"),
])
def test_env_rejects_bad_actions(action, message):
    """Catches actions of the wrong shape or non-finite actions silently accepted."""
    env = PointGoalEnv(dim=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_env_rejects_bad_dim():
    """Catches an env built for a task the paper does not have."""
    with pytest.raises(ValueError, match="dim"):
        PointGoalEnv(dim=3)


def test_env_compute_reward_rejects_mismatched_shapes():
    """Catches compute_reward silently broadcasting (N, 2) goals against (N, 1) ones."""
    env = PointGoalEnv(dim=2)
    with pytest.raises(ValueError, match=re.escape("must both have shape (..., 2), got (4, 2) and (4, 1)")):
        env.compute_reward(np.zeros((4, 2)), np.zeros((4, 1)), {})
    with pytest.raises(ValueError, match=re.escape("got (4, 1) and (4, 1)")):
        env.compute_terminated(np.zeros((4, 1)), np.zeros((4, 1)), {})


@pytest.mark.parametrize("kwargs, message", [
    (dict(tolerance=float("inf")), "tolerance must lie in"), (dict(tolerance=5.0), "would start solved"),
    (dict(dim=2, tolerance=1.5), re.escape("[1e-06, 1.5)")), (dict(dt=float("inf")), "dt must be a finite number"),
    (dict(dt=0.0), "dt must be a finite number"), (dict(max_steps=2.5), "max_steps must be a positive integer"),
])
def test_env_rejects_a_task_that_is_trivially_solved_or_nonsense(kwargs, message):
    """Catches --tolerance inf hanging in reset's redraw loop and --dt inf training on NaN positions."""
    with pytest.raises(ValueError, match=message):
        PointGoalEnv(**kwargs)


def test_env_reset_takes_gymnasium_options():
    """Catches a reset() without Gymnasium's options argument, or one that ignores a chosen start and goal."""
    env = PointGoalEnv(dim=2)
    obs, info = env.reset(seed=3, options={"start": [0.5, -0.5], "goal": [1.0, 1.0]})
    assert obs["observation"].tolist() == [0.5, -0.5] and obs["desired_goal"].tolist() == [1.0, 1.0]
    assert env.reset(options=None)[0]["observation"].tolist() != [0.5, -0.5]
    with pytest.raises(ValueError, match="inside Box"):
        env.reset(options={"goal": [3.0, 0.0]})
    with pytest.raises(ValueError, match="keys 'start' and/or 'goal'"):
        env.reset(options={"speed": 2})


# ----------------------------------------------------------------------------
# maxher.py: the DDPG losses, Eq. (4)-(6)
# ----------------------------------------------------------------------------
def test_actor_chain_gradient_matches_finite_differences():
    """Catches a wrong chain rule through the critic into the actor (Eq. 6), and an actor update that writes into
    the critic."""
    rng = np.random.default_rng(1)
    agent = Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng)
    o, g = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))

    def minus_j():  # -J
        a, _ = policy(agent.actor, o, g)
        return -np.mean(q_value(agent.critic, o, a, g)[0])

    loss, grads = compute_loss_pi(agent, o, g)
    assert loss == pytest.approx(minus_j(), abs=1e-12)
    critic_before = agent.critic.params.flat.copy()
    for name in agent.actor.params:
        assert rel_error(grads[name], numerical_grad(minus_j, agent.actor.params[name])) < 1e-6, name
    assert np.array_equal(agent.critic.params.flat, critic_before)


def test_critic_loss_gradient_matches_finite_differences():
    """dL/dtheta^Q of Eq. (4) from compute_loss_q; the target y is held fixed (target networks)."""
    rng = np.random.default_rng(3)
    agent = Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng)
    batch = Batch(rng.normal(size=(8, 2)), rng.uniform(-1, 1, (8, 2)), np.where(rng.random(8) < 0.3, 100.0, -1.0),
                  rng.normal(size=(8, 2)), rng.normal(size=(8, 2)), (rng.random(8) < 0.3).astype(float))
    loss, analytic = compute_loss_q(agent, batch, 0.98, (-50.0, 100.0))  # fresh arrays: no out= given

    def loss_only():
        return compute_loss_q(agent, batch, 0.98, (-50.0, 100.0))[0]

    # h = 1e-3: the loss is in the thousands, so a tiny h loses small entries to rounding;
    # centred differences are exact for this piecewise-quadratic loss unless h crosses a ReLU kink.
    for name in analytic:
        assert rel_error(analytic[name], numerical_grad(loss_only, agent.critic.params[name], h=1e-3)) < 1e-6, name


def test_bellman_target_terminal_does_not_bootstrap():
    """Catches erratum 5 (bootstrapping past the goal) and a clip that is not applied."""
    agent = constant_critic_agent(7.0)
    r = np.array([100.0, -1.0, -1.0])
    done = np.array([1.0, 0.0, 0.0])
    o2, g = np.zeros((3, 1)), np.zeros((3, 1))
    y = bellman_target(agent, r, o2, g, done, 0.5, (-np.inf, np.inf))
    assert y.tolist() == [100.0, -1.0 + 0.5 * 7.0, -1.0 + 0.5 * 7.0]
    y = bellman_target(agent, r, o2, g, done, 0.5, (-2.0, 50.0))
    assert y.tolist() == [50.0, 2.5, 2.5]  # clipped to the attainable range


# ----------------------------------------------------------------------------
# maxher.py: goal strategies on hand-made episodes
# ----------------------------------------------------------------------------
def hand_episode(positions=(0.0, 1.0, 2.0, 3.0), goal=10.0):
    """A 1D episode visiting ``positions`` (T = len - 1 transitions, each +1 step)."""
    p = np.array(positions)[:, None]
    return Episode(obs=p.copy(), ag=p.copy(), actions=np.diff(p, axis=0), goal=np.array([goal]))


def hand_env():
    return PointGoalEnv(dim=1, dt=1.0, tolerance=0.25)


def relabel(strategy, ep, rng=0, k=4, seen=None, agent=None, bounds=(-np.inf, np.inf), gamma=0.98, cfg=None):
    ctx = RelabelContext(rng=np.random.default_rng(rng), k=k, agent=agent, env=hand_env(), gamma=gamma,
                         bounds=bounds, seen=seen, cfg=cfg)
    t, goals = STRATEGIES[strategy].relabel(ep, ctx)
    return t, goals, relabelled_transitions(ep, t, goals, hand_env())


def test_registry_lists_the_paper_s_strategies_and_her_s_first():
    """Catches a strategy missing from the one registry that the command line reads its choices from (the repository
    registers its variants after these: tooling/test_variants.py)."""
    assert list(STRATEGIES)[:6] == list(CORE_STRATEGIES)


def test_none_adds_nothing():
    """Catches no-HER adding relabelled transitions."""
    t, goals, (o, a, r, o2, g, done) = relabel("none", hand_episode())
    assert len(t) == 0 and len(r) == 0 and goals.shape == (0, 1)


def test_final_uses_the_last_achieved_state():
    """Catches `final` using the desired goal or s_T-1, and a reward or done flag not recomputed."""
    t, goals, (o, a, r, o2, g, done) = relabel("final", hand_episode())
    assert t.tolist() == [0, 1, 2]
    assert goals[:, 0].tolist() == [3.0, 3.0, 3.0]
    # transitions reach 1, 2, 3: only the last one reaches the goal 3
    assert r.tolist() == [-1.0, -1.0, 100.0]
    assert done.tolist() == [0.0, 0.0, 1.0]
    assert o[:, 0].tolist() == [0.0, 1.0, 2.0] and o2[:, 0].tolist() == [1.0, 2.0, 3.0]


def test_future_never_looks_backwards_and_covers_every_later_state():
    """Catches `future` drawing a state from before the transition, or never drawing some later ones."""
    ep = hand_episode()
    seen_pairs = set()
    for seed in range(30):
        t, goals, (o, a, r, o2, g, done) = relabel("future", ep, rng=seed, k=4)
        assert len(t) == 3 * 4 and np.bincount(t).tolist() == [4, 4, 4]
        for ti, gi, ri, di in zip(t, goals[:, 0], r, done):
            assert gi in ep.ag[ti + 1:, 0]  # achieved at or after s_{t+1}
            assert (ri, di) == ((100.0, 1.0) if gi == ep.ag[ti + 1, 0] else (-1.0, 0.0))
            seen_pairs.add((int(ti), float(gi)))
    assert seen_pairs == {(0, 1.0), (0, 2.0), (0, 3.0), (1, 2.0), (1, 3.0), (2, 3.0)}


def test_episode_draws_from_the_whole_episode():
    """Catches `episode` restricted to future states, or unable to draw some achieved state."""
    ep = hand_episode()  # ag = 0, 1, 2, 3
    pairs = set()
    for seed in range(30):
        t, goals, (_, _, r, _, _, done) = relabel("episode", ep, rng=seed, k=4)
        assert np.bincount(t).tolist() == [4, 4, 4] and set(goals[:, 0]) <= {1.0, 2.0, 3.0}
        assert np.array_equal(done == 1.0, goals[:, 0] == ep.ag[t + 1, 0])
        pairs |= {(int(ti), float(gi)) for ti, gi in zip(t, goals[:, 0])}
    assert (2, 1.0) in pairs  # unlike future, a state reached before the transition
    assert len(pairs) == 9  # every (transition, achieved state) pair


def test_random_only_uses_states_already_seen():
    """Catches `random` inventing goals nobody achieved, or rewards not recomputed for them."""
    seen = np.array([[7.0], [2.0]])
    t, goals, (_, _, r, _, _, done) = relabel("random", hand_episode(), seen=seen, k=3)
    assert set(goals[:, 0]) <= {7.0, 2.0} and len(t) == 9
    # goal 2 is reached by transition 1 only
    for ti, gi, ri, di in zip(t, goals[:, 0], r, done):
        assert (ri, di) == ((100.0, 1.0) if (ti, gi) == (1, 2.0) else (-1.0, 0.0))


@pytest.mark.parametrize("c, expected_delta, expected_goal", [
    # Q = Q' = 0, gamma 0.5.  A transition that reaches the candidate: y = 100, error 100^2;
    # any other: y = -1 + 0.5 * 0 = -1, error 1.  Candidates ag[1..3] = 1, 1, 3;
    # goal 1 is reached twice (t = 0, 1), goal 3 once (t = 2).
    (0.0, [2 * 100.0 ** 2 + 1, 2 * 100.0 ** 2 + 1, 100.0 ** 2 + 2], 1.0),
    # Q = Q' = 200: reached y = 100, error 100^2; other y = -1 + 100 = 99, error 101^2.
    (200.0, [2 * 100.0 ** 2 + 101.0 ** 2] * 2 + [100.0 ** 2 + 2 * 101.0 ** 2], 3.0),
])
def test_max_her_on_a_critic_with_a_known_landscape(c, expected_delta, expected_goal):
    """Catches Max HER scoring with the wrong sign, summing the wrong axis, or not recomputing r^ and done^."""
    ep = hand_episode((0.0, 1.0, 1.0, 3.0))
    agent = constant_critic_agent(c)
    g_new, delta = max_her_scores(ep, agent, hand_env(), 0.5, (-np.inf, np.inf))
    assert delta == pytest.approx(expected_delta, rel=1e-12)
    assert g_new[0] == expected_goal
    t, goals, (_, _, r, _, _, done) = relabel("max", ep, agent=agent, gamma=0.5)
    assert t.tolist() == [0, 1, 2] and goals[:, 0].tolist() == [expected_goal] * 3
    assert done.tolist() == ([1.0, 1.0, 0.0] if expected_goal == 1.0 else [0.0, 0.0, 1.0])


def test_max_her_batched_scores_equal_a_plain_double_loop():
    """Catches a batched Eq. (9)-(10) that pairs candidates with the wrong transitions (the independent double loop)."""
    rng = np.random.default_rng(4)
    env = PointGoalEnv(dim=2)
    agent = Agent(2, 2, 2, Config(dim=2).resolved(), rng)
    for net in (agent.actor_targ, agent.critic_targ):  # targets differ from the online nets
        net.params.flat += rng.normal(scale=0.3, size=net.params.flat.shape)
    T = 12
    pos = np.cumsum(rng.uniform(-0.1, 0.1, size=(T + 1, 2)), axis=0)
    pos[7] = pos[3] + 0.01  # some candidates reach other transitions' goals
    ep = Episode(pos, pos.copy(), rng.uniform(-1, 1, size=(T, 2)), np.array([1.0, 1.0]))
    gamma, bounds = 0.9, (-10.0, 100.0)
    g_new, delta = max_her_scores(ep, agent, env, gamma, bounds)
    loop = np.zeros(T)
    for i in range(T):
        g_hat = ep.ag[i + 1]
        for t in range(T):
            o, a, o2 = ep.obs[t][None], ep.actions[t][None], ep.obs[t + 1][None]
            r = env.compute_reward(ep.ag[t + 1], g_hat, {})
            d = float(env.compute_terminated(ep.ag[t + 1], g_hat, {}))
            a2 = policy(agent.actor_targ, o2, g_hat[None])[0]
            q2 = q_value(agent.critic_targ, o2, a2, g_hat[None])[0][0]
            y = np.clip(r + gamma * (1 - d) * q2, *bounds)
            q = q_value(agent.critic, o, a, g_hat[None])[0][0]
            loop[i] += (q - y) ** 2
    assert delta == pytest.approx(loop, rel=1e-10)
    assert np.array_equal(g_new, ep.ag[1 + np.argmax(loop)])
    assert np.ptp(delta) > 0  # a landscape, not a constant


# ----------------------------------------------------------------------------
# maxher.py: Algorithm 1, the training loop, and what it records
# ----------------------------------------------------------------------------
class TinyGoalEnv:
    """A goal env unlike PointGoalEnv: the observation (position, time left) is not the goal.

    Reward 0 within 0.1 of the goal (terminal), else -1; 6 steps of 0.25 * action.
    """

    def __init__(self, nan_reward_at=None):
        self.observation_space = {"observation": Box([-1.0, 0.0], [1.0, 1.0]),
                                  "achieved_goal": Box([-1.0], [1.0]), "desired_goal": Box([-1.0], [1.0])}
        self.action_space = Box([-1.0], [1.0])
        self.reward_range = (-1.0, 0.0)
        self.nan_reward_at = nan_reward_at  # (episode, step) that returns a NaN reward
        self.episodes = 0
        self.rng = None

    def reset(self, seed=None):
        if seed is not None or self.rng is None:
            self.rng = np.random.default_rng(seed)
        self.pos, self.goal, self.t = self.rng.uniform(-1, 1), self.rng.uniform(-1, 1), 0
        self.episodes += 1
        return self._obs(), {}

    def _obs(self):
        return {"observation": np.array([self.pos, 1 - self.t / 6]), "achieved_goal": np.array([self.pos]),
                "desired_goal": np.array([self.goal])}

    def step(self, a):
        self.pos = float(np.clip(self.pos + 0.25 * np.clip(a[0], -1, 1), -1, 1))
        self.t += 1
        obs = self._obs()
        terminated = bool(self.compute_terminated(obs["achieved_goal"], obs["desired_goal"], {}))
        r = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        if (self.episodes, self.t) == self.nan_reward_at:
            r = np.nan
        return obs, r, terminated, self.t >= 6 and not terminated, {"is_success": terminated}

    def compute_terminated(self, ag, g, info):
        return np.abs(np.asarray(ag)[..., 0] - np.asarray(g)[..., 0]) <= 0.1

    def compute_reward(self, ag, g, info):
        return np.where(self.compute_terminated(ag, g, info), 0.0, -1.0)


TINY = dict(hidden=5, episodes=6, batch_size=8, n_eval=0, snapshot_every=2)  # evaluation: of the paper's tasks


@pytest.mark.parametrize("strategy", ["none", "final", "future", "episode", "random", "max"])
def test_train_runs_every_strategy_on_a_duck_typed_env(strategy):
    """Catches a strategy or a training loop that assumes the observation is the goal (the evaluation of another
    env is the repository's: tooling/test_gymgoal.py)."""
    hist = train(Config(strategy=strategy, **TINY), env_factory=TinyGoalEnv)
    assert hist["diverged"] is None
    assert len(hist["episode"]) == 6
    for key in ("train_return", "eval_success", "critic_loss", "epsilon", "wall_time"):
        assert hist[key].shape == (6,)
    assert np.all(np.isfinite(hist["critic_loss"][2:]))
    assert hist["q_snapshots"]["episode"].tolist() == [1, 2, 4, 6]
    assert (strategy == "none") == bool(np.all(np.isnan(hist["relabel_success"])))
    with pytest.raises(ValueError, match="rollouts\\(\\) runs PointGoalEnvs of one task"):  # said, not guessed
        maxher.evaluate(hist["agent"].actor, [TinyGoalEnv(), TinyGoalEnv()], [0, 1])


def test_recording_is_a_hook_that_train_calls_once_per_episode():
    """Catches train() that records by itself instead of through its recorder, or calls it out of step."""
    calls = []

    class Counting(maxher.Recorder):
        def record(self, episode, *args):
            calls.append(episode)
            return super().record(episode, *args)

    hist = train(Config(**TINY), env_factory=TinyGoalEnv, recorder=Counting)
    assert calls == [1, 2, 3, 4, 5, 6] and len(hist["eval_success"]) == 6


@pytest.mark.parametrize("dim", [1, 2])
def test_batched_evaluation_gives_the_numbers_of_stepping_each_env(dim):
    """Catches the lockstep evaluation of the paper's tasks (every episode moved in one batch per step, the envs only
    reset) drifting from stepping each env: the same successes, returns and paths, bit for bit."""
    actor = train(Config(dim=dim, strategy="max", episodes=40 if dim == 1 else 80, seed=3, n_eval=0))["agent"].actor
    seeds = np.random.default_rng(dim).integers(2 ** 63, size=10)
    batched = maxher.evaluate(actor, [PointGoalEnv(dim) for _ in seeds], seeds, record=True)
    stepped = [PointGoalEnv(dim) for _ in seeds]  # the plain form: each env stepped, the actor on the active ones
    obs = [env.reset(seed=int(s))[0] for env, s in zip(stepped, seeds)]
    ret, won, paths = np.zeros(len(seeds)), np.zeros(len(seeds), bool), [[o["achieved_goal"]] for o in obs]
    active = list(range(len(seeds)))
    while active:
        o, g = (np.stack([obs[i][key] for i in active]) for key in ("observation", "desired_goal"))
        a = policy(actor, o, g)[0]
        for row, i in enumerate(list(active)):
            obs[i], r, terminated, truncated, _ = stepped[i].step(a[row])
            ret[i], won[i] = ret[i] + r, won[i] | terminated
            paths[i].append(obs[i]["achieved_goal"])
            if terminated or truncated:
                active.remove(i)
    assert 0 < won.sum() and np.array_equal(batched["success"], won) and np.array_equal(batched["return"], ret)
    assert all(np.array_equal(p, q) for p, q in zip(batched["paths"], paths))


def test_time_limit_is_not_terminal_but_reaching_the_goal_is(monkeypatch):
    """Spy on what train stores: the done flag of every real transition."""
    stored = []
    original = maxher.ReplayBuffer.add

    def spy(self, batch):
        if len(batch.r) == 1:  # a real transition (relabelled ones come as a batch)
            stored.append((float(batch.r[0]), float(batch.done[0])))
        return original(self, batch)

    monkeypatch.setattr(maxher.ReplayBuffer, "add", spy)
    hist = train(Config(strategy="none", **{**TINY, "episodes": 40}), env_factory=TinyGoalEnv)
    lengths = hist["train_length"].astype(int)
    ends = np.cumsum(lengths) - 1
    assert all(d == (1.0 if r == 0.0 else 0.0) for r, d in stored)  # done exactly when reached
    truncated = [e for e, s in zip(ends, hist["train_success"]) if not s]
    assert truncated and all(stored[e][1] == 0.0 for e in truncated)
    assert any(hist["train_success"])
    assert all(lengths[~hist["train_success"].astype(bool)] == 6)


def test_epsilon_decays_per_step_or_per_episode():
    """Catches an epsilon schedule other than the configured one (erratum 4)."""
    per_step = train(Config(strategy="none", eps_schedule="step", **TINY), env_factory=TinyGoalEnv)
    steps = np.cumsum(per_step["train_length"])
    assert per_step["epsilon"] == pytest.approx(np.maximum(0.05, 0.999 ** steps), rel=1e-12)
    per_episode = train(Config(strategy="none", eps_schedule="episode", eps_decay=0.5, **TINY),
                        env_factory=TinyGoalEnv)
    assert per_episode["epsilon"].tolist() == [0.5, 0.25, 0.125, 0.0625, 0.05, 0.05]


def test_same_seed_same_numbers_bit_for_bit():
    """Catches hidden global randomness: the same seed must give the same numbers, another seed others."""
    def numbers(seed, strategy="max"):
        h = train(Config(strategy=strategy, seed=seed, **TINY), env_factory=TinyGoalEnv)
        keys = [k for k, v in h.items() if isinstance(v, np.ndarray) and k != "wall_time"]
        return {k: h[k] for k in keys}, h["agent"].critic.params.flat, h["q_snapshots"]["q"]

    a, b, c = numbers(3), numbers(3), numbers(4)
    for k in a[0]:
        assert np.array_equal(a[0][k], b[0][k], equal_nan=True), k
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert not np.array_equal(a[1], c[1])


def test_paper_task_is_reproducible_and_parallel_runs_match_sequential():
    """Catches results that depend on the number of worker processes."""
    cfgs = [Config(dim=d, strategy=s, episodes=3, seed=1) for d in (1, 2) for s in ("future", "max")]
    seq = run_seeds(cfgs, jobs=1)
    par = run_seeds(cfgs, jobs=2)
    for h1, h2 in zip(seq, par):
        assert h1["config"] == h2["config"]
        for k in ("train_return", "eval_return", "critic_loss", "epsilon"):
            assert np.array_equal(h1[k], h2[k], equal_nan=True)
        assert np.array_equal(h1["agent"].actor.params.flat, h2["agent"].actor.params.flat)


def test_non_finite_loss_stops_with_where_it_happened():
    """Catches a diverged run that goes on training on NaNs or loses the episodes before it."""
    hist = train(Config(strategy="future", **{**TINY, "batch_size": 1, "episodes": 50}),
                 env_factory=lambda: TinyGoalEnv(nan_reward_at=(3, 2)))
    assert hist["diverged"].startswith("non-finite loss at episode ")
    assert "step" in hist["diverged"]
    n = len(hist["episode"])
    assert 2 <= n < 50  # the episodes before the one that diverged are kept
    assert all(len(hist[k]) == n for k in ("train_return", "eval_success", "critic_loss"))


def test_first_reach_and_trailing_mean_by_hand():
    """Catches off-by-one episode counts in 'episodes to 90%' and the last-10 average."""
    assert first_reach([0.1, 0.95, 0.3, 1.0]) == 2
    assert first_reach([0.1, 0.2]) is None
    m = trailing_mean([1, 0, 1, 1], window=2)
    assert np.isnan(m[0]) and m[1:].tolist() == [0.5, 0.5, 1.0]


def test_collapsed_only_for_a_completed_run_long_enough_to_tell():
    """Catches "collapsed" said of a run too short to tell (a 3-episode run that touched 0.9) or of one that was
    interrupted, and a collapse of a full-length run that goes unsaid."""
    curve = [0.0] * 20 + [0.9] + [0.2] * 79  # 100 episodes: 0.9 once at episode 21, then 0.2
    assert maxher.collapse(curve, 21, 100) == "it reached 0.9 evaluation success at episode 21 but ended at 0.20"
    assert maxher.collapse(curve[:49], 21, 100) is None  # shorter than half the task's 100 episodes
    assert maxher.collapse(curve[:30], 21, 50) is None  # not 10 episodes past the first 90%
    assert maxher.collapse([0.0, 0.9, 0.55], 2, 300) is None  # the 3-episode maze run
    assert maxher.collapse([0.9] * 100, 1, 100) is None and maxher.collapse([0.2] * 100, None, 100) is None
    whole = train(Config(dim=1, strategy="max", seed=0))  # the default 1D run of seed 0 collapses
    assert whole["collapsed"]
    done = []  # the same run, stopped 3 episodes early
    cut = train(Config(dim=1, strategy="max", seed=0), callback=lambda m, row: done.append(m),
                should_stop=lambda: len(done) >= 97)
    assert cut["interrupted"] and len(cut["episode"]) == 97 and cut["collapsed"] is None


def test_sustained_success_by_hand():
    """Catches a 'sustained' measure that counts a run that reaches 90% once and falls back."""
    assert maxher.sustained_from([0.1, 0.95, 0.3, 0.9, 1.0]) == 4
    assert maxher.sustained_from([0.95, 0.3]) is None
    assert maxher.sustained_from([1.0, 1.0]) == 1
    assert maxher.sustained_from([np.nan, 1.0]) == 2


def test_relabel_stats_by_hand():
    """Catches wrong relabelling statistics (success share, time in episode, distance, spread)."""
    ep = hand_episode()  # ag = 0, 1, 2, 3; true goal 10
    goals = np.array([[3.0], [2.0], [7.0]])  # ag[3], ag[2], and one from elsewhere
    done = np.array([0.0, 1.0, 0.0])
    success, when, distance, spread = relabel_stats(ep, goals, done)
    assert success == pytest.approx(1 / 3)
    assert when == pytest.approx((3 / 3 + 2 / 3) / 2)  # the goal from elsewhere is left out
    assert distance == pytest.approx((7 + 8 + 3) / 3)
    assert spread == pytest.approx(np.sqrt(((3 - 4) ** 2 + (2 - 4) ** 2 + (7 - 4) ** 2) / 3))  # mean goal 4
    assert relabel_stats(ep, np.full((3, 1), 3.0), done)[3] == 0.0  # one goal for the whole episode
    assert np.all(np.isnan(relabel_stats(ep, goals[:0], done[:0])))


def test_config_rejects_invalid_values():
    """Catches a Config that accepts a value training cannot use."""
    for bad, message in ((dict(dim=3), "dim must be 1 or 2"), (dict(strategy="maxx"), "strategy must be one of"),
                         (dict(episodes=0), "episodes must be positive"), (dict(gamma=1.0), "gamma must lie in"),
                         (dict(eps_schedule="hour"), "eps_schedule must be"),
                         (dict(batch_size=10, buffer_size=5), "buffer_size must be at least batch_size")):
        with pytest.raises(ValueError, match=message):
            Config(**bad)
    assert Config(dim=2).resolved().hidden == 20 and Config(dim=1).resolved().hidden == 4


@pytest.mark.parametrize("field, value, message", [
    ("clip_target", "no", "clip_target must be True or False"), ("clip_target", 1, "clip_target must be True or False"),
    ("seed", 1.5, "seed must be an integer"), ("seed", -1, "seed must be non-negative"),
    ("episodes", 2.0, "episodes must be an integer"), ("k", True, "k must be an integer"),
    ("gamma", True, "gamma must be a finite number"), ("lr_actor", float("nan"), "lr_actor must be a finite number"),
    ("dt", float("inf"), "dt must be a finite number"), ("tolerance", 5.0, "most episodes would start solved"),
    ("strategy", 3, "strategy must be a string"), ("dim", 2.0, "dim must be an integer"),
])
def test_config_checks_types_as_well_as_ranges(field, value, message):
    """Catches Config(clip_target='no') clipping anyway, and float or negative counts failing later inside NumPy."""
    with pytest.raises(ValueError, match=re.escape(message)):
        Config(**{field: value})


def test_config_keeps_numpy_scalars_as_python_numbers():
    """Catches a seed given as np.int64 that later breaks writing config.json."""
    cfg = Config(seed=np.int64(3), gamma=np.float64(0.5))
    assert type(cfg.seed) is int and type(cfg.gamma) is float
    json.dumps(dataclasses.asdict(cfg))


# -- the env contract, checked before training ---------------------------------


def test_train_takes_a_config():
    """Catches train({}) failing with an AttributeError instead of saying what it needs."""
    with pytest.raises(ValueError, match=r"train\(\) takes a Config, got \{\}"):
        train({})


# -- Gymnasium's goal-env API, without Gymnasium -------------------------------


# ----------------------------------------------------------------------------


def test_eval_every_k_evaluates_the_first_every_kth_and_last_episode(monkeypatch):
    """Catches evaluations on the wrong episodes, or a curve with holes between them."""
    calls = []
    real = maxher.evaluate

    def counting(actor, envs, seeds, record=False, poll=maxher.never):
        calls.append(len(calls))
        return real(actor, envs, seeds, record, poll)

    monkeypatch.setattr(maxher, "evaluate", counting)
    hist = train(Config(strategy="future", hidden=8, episodes=8, batch_size=8, n_eval=2, eval_every=3))
    assert len(calls) == 4  # episodes 1, 4, 7 and 8
    ev = hist["eval_success"]
    assert ev[1] == ev[2] == ev[0] and ev[4] == ev[5] == ev[3] and not np.isnan(ev).any()


def test_max_her_in_batches_equals_one_batch_and_leaves_t_100_whole():
    """Catches the chunked T x T scoring skipping, repeating or misaligning candidates, and a batch size
    that would split the paper's T = 100 (changing every published number in the last bits)."""
    rng = np.random.default_rng(0)
    T = 300
    ep = Episode(rng.normal(size=(T + 1, 4)), rng.normal(size=(T + 1, 2)), rng.uniform(-1, 1, (T, 2)), rng.normal(size=2))
    agent = Agent(4, 2, 2, Config(hidden=64, depth=2).resolved(), rng)  # a long episode's networks (PointMaze's)
    env = PointGoalEnv(dim=2, tolerance=0.5)  # goals are 2-D points; about a tenth of the pairs reach theirs
    whole = max_her_scores(ep, agent, env, 0.98, (0.0, 50.0), rows=T * T)
    for rows in (1, 1000, maxher.MAX_HER_ROWS):
        parts = max_her_scores(ep, agent, env, 0.98, (0.0, 50.0), rows=rows)
        np.testing.assert_allclose(parts[1], whole[1], rtol=1e-12)
        assert np.array_equal(parts[0], whole[0])
    assert maxher.max_her_rows(100) == 100 * 100 and maxher.max_her_rows(300) == maxher.MAX_HER_ROWS < 300 * 300




# ----------------------------------------------------------------------------
# experiments.ipynb, the README and CI
# ----------------------------------------------------------------------------
def printed(cell):
    """The text a code cell printed (its stdout streams)."""
    return "".join(o.get("text", "") for o in cell.get("outputs", []) if o.get("output_type") == "stream"
                   and o.get("name") == "stdout")


def test_notebook_executes_cleanly_and_its_saved_outputs_are_current():
    """Catches a notebook cell that fails on the current code, and saved outputs that the code no longer prints."""
    import nbclient
    import nbformat

    saved = nbformat.read(HERE / "experiments.ipynb", as_version=4)
    nb = nbformat.read(HERE / "experiments.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(HERE)}})
    client.execute()  # raises CellExecutionError on the first failing cell (the notebook's own asserts)
    made, here = printed(saved.cells[-1]), printed(nb.cells[-1])  # its last cell: where the outputs were made
    differ = [i for i, (old, new) in enumerate(zip(saved.cells[:-1], nb.cells)) if new.cell_type == "code"
              and printed(new) != printed(old)]
    if made != here and differ:  # the cells that differ, named, and why they may: another NumPy/BLAS or processor
        pytest.skip(f"the notebook's checks pass here, but cells {differ} print other numbers than the saved outputs, "
                    f"made with {made.strip()} (here: {here.strip()}), whose floating-point rounding may differ")
    assert not differ, f"cells {differ} print something else now: re-run the notebook"


def test_notebook_imports_only_the_standard_library_numpy_matplotlib_and_the_core():
    """Catches a walk-through that numpy, matplotlib and a Jupyter kernel alone cannot run: a cell that imports
    pytest, a test file, or the repository's tooling/ or studies/."""
    import nbformat

    cells = [c.source for c in nbformat.read(HERE / "experiments.ipynb", as_version=4).cells if c.cell_type == "code"]
    imported = {m.split(".")[0] for s in cells for m in re.findall(r"^\s*(?:from|import)\s+([\w.]+)", s, re.M)}
    assert imported and not imported - set(sys.stdlib_module_names) - {"numpy", "matplotlib", "maxher", "nets", "envs"}


def test_committed_notebook_carries_its_outputs_and_is_small():
    """Catches a notebook committed without its outputs, or one too large to review, or a code cell of the paper's
    sections that is a wall of plumbing (more than 15 lines: each shows the idea it demonstrates)."""
    import nbformat

    path = HERE / "experiments.ipynb"
    nb = nbformat.read(path, as_version=4)
    code_cells = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code_cells), "run the notebook before committing it"
    helpers = next(i for i, c in enumerate(nb.cells) if c.source.startswith("## Notebook helpers"))
    end = next(i for i, c in enumerate(nb.cells) if i > helpers and c.source.startswith("## "))
    walls = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and len(c.source.splitlines()) > 15
             and not helpers < i < end]  # every cell but the helpers', the setup and the appendix too
    assert not walls, f"cells {walls} are longer than 15 lines: move the plumbing into the code or the helpers"
    assert sum(len(c.source.splitlines()) for c in nb.cells[helpers + 1:end] if c.cell_type == "code") <= 200
    figures = sum(bool({"image/png", "image/jpeg"} & set(o.get("data", {}))) for c in code_cells
                  for o in c.get("outputs", []))
    assert figures >= 6  # delta landscape, Fig. 1-4 for 1D and 2D, Fig. 5, Fig. 6, goal statistics
    assert path.stat().st_size <= 2 ** 20  # 1 MB: small enough to review a re-run's diff


# ----------------------------------------------------------------------------
# Algorithm 1's lines and order: the checks that experiments.ipynb defines in its "Notebook helpers" (section 4)
# ----------------------------------------------------------------------------
def notebook_helpers():
    """The namespace of experiments.ipynb after its setup cell and its "Notebook helpers" section's code cells."""
    import nbformat

    cells = nbformat.read(HERE / "experiments.ipynb", as_version=4).cells
    start = next(i for i, c in enumerate(cells) if c.cell_type == "markdown" and c.source.startswith("## Notebook helpers"))
    end = next(i for i, c in enumerate(cells) if i > start and c.cell_type == "markdown" and c.source.startswith("## "))
    namespace = {}
    for cell in [next(c for c in cells if c.cell_type == "code"), *cells[start:end]]:
        if cell.cell_type == "code":
            exec(cell.source, namespace)
    return namespace


def test_algorithm_beside_train_finds_every_line_in_order_and_fails_out_of_order(monkeypatch):
    """Catches a listing that passes whatever train() does: reorder two of its lines and it must fail."""
    helpers = notebook_helpers()
    pairs = helpers["algorithm_beside_train"]()
    assert len(pairs) == len(helpers["ALGORITHM_1"]) and pairs[0][1].startswith("agent = Agent(")
    source = inspect.getsource(maxher.train).splitlines()
    store = next(i for i, line in enumerate(source) if line.strip().startswith("buffer.add(new)"))
    relabel = next(i for i, line in enumerate(source) if "t, goals = relabel(episode, ctx)" in line)
    source[store], source[relabel] = source[relabel], source[store]
    monkeypatch.setattr(inspect, "getsource", lambda obj: "\n".join(source))
    with pytest.raises(AssertionError, match="does not follow Alg. 1's order"):
        helpers["algorithm_beside_train"]()


def test_watch_update_order_passes_alg_1_and_catches_the_actor_updated_first(monkeypatch):
    """Catches a watcher that cannot fail: an optimisation step that updates the actor before the critic."""
    watch_update_order = notebook_helpers()["watch_update_order"]
    seen = watch_update_order()
    assert seen["steps"] > 0 and len(seen["lengths"]) == 3
    assert maxher.compute_loss_q.__name__ == "compute_loss_q"  # the spies were taken off again

    def actor_first(agent, batch, cfg, bounds, loss_pi=None, targets=None):
        loss_pi, grads_pi = maxher.compute_loss_pi(agent, batch.o, batch.g)
        agent.actor_opt.step(grads_pi)
        loss_q, grads_q = maxher.compute_loss_q(agent, batch, cfg.gamma, bounds)
        agent.critic_opt.step(grads_q)
        maxher.soft_update(agent.critic_targ, agent.critic, cfg.tau)
        maxher.soft_update(agent.actor_targ, agent.actor, cfg.tau)
        return loss_q, loss_pi

    monkeypatch.setattr(maxher, "optimise", actor_first)
    with pytest.raises(AssertionError):
        watch_update_order()


def test_the_six_files_keep_their_budgets_and_maxher_s_map_gives_each_part_s_line():
    """Catches the core growing past its budgets, physical lines as `wc -l` counts them (maxher.py 1,200, of them 650
    from its top to the end of train(); nets.py 300; envs.py 260; this file 1,200), the module docstring's map
    pointing to the wrong line, and a reading order in which the recorder or the command line comes before train()."""
    lines = {name: (HERE / name).read_text().splitlines() for name in ("maxher.py", "nets.py", "envs.py", "test_maxher.py")}
    assert [len(lines[n]) <= most for n, most in (("maxher.py", 1200), ("nets.py", 300), ("envs.py", 260),
                                                  ("test_maxher.py", 1200))] == [True] * 4, {n: len(v) for n, v in lines.items()}
    assert maxher.train.__code__.co_firstlineno + len(inspect.getsource(maxher.train).splitlines()) - 1 <= 650
    parts = re.findall(r"^ +(\d+)  (\w+) \.", maxher.__doc__, flags=re.M)  # "      66  Config ...."
    assert len(parts) >= 10, "the module docstring lost its map"
    for number, name in parts:
        assert re.match(rf"(class |def ){name}\b|{name} = ", lines["maxher.py"][int(number) - 1]), (number, name)
    assert [int(n) for n, _ in parts] == sorted(int(n) for n, _ in parts)  # in reading order: train() before main
    assert [name for _, name in parts].index("train") < [name for _, name in parts].index("Recorder")


def test_a_stop_reaches_max_her_scoring_and_the_evaluation_episodes():
    """Catches the two other loops that can run long (Max HER's scoring of a T = 600 episode, evaluation) never
    asking whether to stop, and train() not handing them its stop."""
    def stop_at(n):
        calls = []

        def poll():
            calls.append(1)
            if len(calls) >= n:
                raise maxher.Interrupted
        return poll, calls

    rng = np.random.default_rng(0)
    ep = Episode(rng.normal(size=(31, 2)), rng.normal(size=(31, 2)), rng.uniform(-1, 1, (30, 2)), rng.normal(size=2))
    agent = Agent(2, 2, 2, Config(dim=2).resolved(), rng)
    poll, calls = stop_at(3)
    with pytest.raises(maxher.Interrupted):
        max_her_scores(ep, agent, PointGoalEnv(dim=2), 0.98, (-50, 100), rows=30 * 5, poll=poll)  # 5 per batch
    assert len(calls) == 3  # stopped at its third batch of six
    poll, calls = stop_at(1)  # T = 30: one batch, one poll
    with pytest.raises(maxher.Interrupted):  # the registry's max hands the context's poll to the scoring
        STRATEGIES["max"].relabel(ep, RelabelContext(rng=np.random.default_rng(0), k=4, agent=agent,
                                                     env=PointGoalEnv(dim=2), gamma=0.98, bounds=(-50, 100), poll=poll))
    poll, calls = stop_at(5)
    with pytest.raises(maxher.Interrupted):
        maxher.evaluate(agent.actor, [PointGoalEnv(dim=2) for _ in range(3)], [0, 1, 2], poll=poll)
    assert len(calls) == 5
    seen = []

    class Watching(maxher.Recorder):
        def record(self, *args):
            seen.append(self.poll)
            return super().record(*args)

    stop = []
    train(Config(dim=1, episodes=1, n_eval=1), recorder=Watching, should_stop=lambda: bool(stop))
    seen[0]()  # no stop asked: the recorder's poll goes on
    stop.append(1)
    with pytest.raises(maxher.Interrupted):  # train() handed its stop to the recorder
        seen[0]()


def test_atomic_write_leaves_the_old_file_or_the_new_one_and_names_it_on_failure(tmp_path):
    """Catches a failed write (a full disk) that leaves a half-written file, a temp file, or an error naming neither."""
    import errno

    path = tmp_path / "out.txt"
    nets.atomic_write_text(path, "old")

    def fails(f):
        f.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left on device") as info:
        nets.atomic_write(path, fails)
    assert info.value.filename == str(path) and info.value.errno == errno.ENOSPC
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # the usual mode of a new file, not mkstemp's 0600


# ----------------------------------------------------------------------------
# The six files' own command line (python maxher.py where tooling/ is absent)
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("argv, fragment", [
    (["--episodes", "0"], "--episodes: expected a positive integer, got '0'"),
    (["--strategy", "bogus"], "--strategy: invalid choice"),
    (["--env", "PointMaze_UMaze-v3"], "--env needs the repository's tooling/ (only the six files are here)"),
    (["--ground-truth"], "--ground-truth needs the repository's tooling/"),
    (["--updates", "5"], "--updates needs the repository's tooling/"),
    (["--strategy", "future", "--replay-k=4", "--updates", "9"], "--replay-k needs the repository's tooling/"),
    (["--normalise"], "--normalise needs the repository's tooling/"),
    (["--no-normalise"], "--no-normalise needs the repository's tooling/"),
    (["--target-update", "episode"], "--target-update needs the repository's tooling/"),
    (["--dtype", "float32"], "--dtype needs the repository's tooling/"),
    (["--alpha", "2"], "--alpha needs the repository's tooling/"),
    (["--strategy", "max-soft"], "--strategy: invalid choice: 'max-soft'"),
    (["--gamma", "1.5"], "gamma must lie in (0, 1)"),
    (["--dask", "local"], "--dask needs the repository's tooling/"),
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--seeds", "1000000000"], "--seeds 1,000,000,000: the runs' histories alone need at least"),  # no 1e9 configs
])
def test_the_standalone_command_line_refuses_a_bad_flag_in_one_line_with_status_2(argv, fragment, tmp_path, capsys):
    """Catches a bad flag that trains anyway, prints a traceback, or exits with another status."""
    with pytest.raises(SystemExit) as info:
        maxher.main([*argv, "--out", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and fragment in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "runs").exists()  # refused before any run folder is made


def test_the_standalone_command_line_writes_csv_and_png_and_exits_0_even_for_a_collapsed_run(tmp_path, capsys,
                                                                                           monkeypatch):
    """Catches the mission's command losing its CSV or figure, a CSV that is not the history, and a completed
    run that learned poorly ("collapsed") counted as a failure (exit 1) instead of a warning."""
    monkeypatch.setattr(maxher, "collapse", lambda curve, reached, n: "it reached 0.9 but ended at 0.10 (forced)")
    code = maxher.main(["--dim", "1", "--strategy", "final", "--episodes", "12", "--seeds", "2",
                                   "--jobs", "1", "--out", str(tmp_path)])
    out, err = capsys.readouterr()
    (folder,) = tmp_path.iterdir()
    assert code == 0 and "warning: final seed 0 collapsed" in err and f"results: {folder}" in out
    rows = (folder / "final_seed1.csv").read_text().splitlines()
    hist = train(Config(dim=1, strategy="final", episodes=12, seed=1))
    assert rows[0].split(",") == ["episode", *maxher.METRICS] and len(rows) == 13
    last = dict(zip(rows[0].split(","), map(float, rows[12].split(","))))
    del last["wall_time"]  # the clock's
    assert last == pytest.approx({"episode": 12, **{m: hist[m][-1] for m in maxher.METRICS if m != "wall_time"}},
                                 rel=1e-9, nan_ok=True)
    assert (folder / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "final" in (folder / "summary.txt").read_text()


def test_the_standalone_command_line_reports_a_run_that_could_not_complete_and_exits_1(tmp_path, capsys, monkeypatch):
    """Catches a non-finite loss (a run that could not complete) reported as a success."""
    real = maxher.optimise

    def explodes(agent, batch, cfg, bounds):
        real(agent, batch, cfg, bounds)
        raise maxher.Diverged("critic nan, actor nan")

    monkeypatch.setattr(maxher, "optimise", explodes)
    code = maxher.main(["--episodes", "3", "--jobs", "1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1 and "failed: max seed 0: non-finite loss at episode 1" in err


def test_the_standalone_command_line_stops_on_a_full_disk_in_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    """Catches a write that fails mid-command (a full disk) ending in a traceback, a half-written file, or the other
    runs training on with nothing kept."""
    import errno

    real, trained = maxher.atomic_write_text, []

    def full(path, text):
        if path.endswith(".csv"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        real(path, text)

    monkeypatch.setattr(maxher, "atomic_write_text", full)
    monkeypatch.setattr(maxher, "train", lambda cfg, **kw: trained.append(cfg.seed) or train(cfg, **kw))
    with pytest.raises(SystemExit) as info:
        maxher.main(["--episodes", "2", "--seeds", "3", "--jobs", "1", "--out", str(tmp_path)])
    (folder,) = tmp_path.iterdir()
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and trained == [0]  # the first write failed: the other two runs never started
    assert err == [f"maxher.py: error: cannot write {folder / 'max_seed0.csv'}: No space left on device (see --help)"]
    assert [p.name for p in folder.iterdir()] == ["summary.txt"]  # no temporary file left, no figure begun
    assert (folder / "summary.txt").read_text().startswith("strategy ")  # what could be written was: the table


def test_the_standalone_command_line_ends_when_a_worker_is_killed_and_keeps_the_finished_runs(tmp_path):
    """Catches a worker killed mid-command (the OOM killer, kill -9) hanging the command for ever -- the pool's exit
    waited for workers that its SIGTERM does not stop -- or dropping the runs that had finished from the table."""
    if maxher.usable_cpus() < 2:
        pytest.skip("one usable CPU: run_seeds trains in this process, with no worker to kill")
    script = f"""if True:
        import dataclasses, os, signal, time, maxher, numpy
        real, started = maxher.train, os.path.join({str(tmp_path)!r}, "seed 2 started")
        def train(cfg, **kw):  # seed 1's worker dies while seed 2, whose history is large, trains in the other
            if cfg.seed == 2:
                open(started, "w").close()
                return {{**real(dataclasses.replace(cfg, episodes=10 ** 6), **kw), "large": numpy.zeros(10 ** 6)}}
            while cfg.seed == 1 and not os.path.exists(started):
                time.sleep(0.05)
            if cfg.seed == 1:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(cfg, **kw)
        maxher.train = train
        raise SystemExit(maxher.main(["--episodes", "3", "--seeds", "4", "--jobs", "2", "--no-plot",
                                      "--out", os.path.join({str(tmp_path)!r}, "runs")]))"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=HERE, capture_output=True, text=True, timeout=600)
    (folder,) = (tmp_path / "runs").iterdir()
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(err) == 1 and err[0].startswith("maxher.py: failed: BrokenProcessPool"), err
    kept = sorted(p.name for p in folder.glob("*.csv"))
    assert "max_seed0.csv" in kept and "max_seed1.csv" not in kept
    assert re.search(rf"^max +{len(kept)} ", (folder / "summary.txt").read_text(), re.M)  # the finished ones, tabled


def test_run_seeds_interrupted_in_a_notebook_stops_its_workers_at_once(tmp_path):
    """Catches Ctrl-C or a notebook's interrupt during run_seeds waiting for every queued run to finish (the pool's
    exit runs them all), or leaving a worker behind."""
    if maxher.usable_cpus() < 2:
        pytest.skip("one usable CPU: run_seeds trains in this process, with no worker to stop")
    script = f"""if True:
        import os, signal, threading, time, maxher
        def train(cfg, **kw):  # a run that never ends
            open(os.path.join({str(tmp_path)!r}, f"started {{cfg.seed}}"), "w").close()
            while True:
                time.sleep(0.05)
        def interrupt():  # once both workers train
            while len(os.listdir({str(tmp_path)!r})) < 2:
                time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGINT)
        maxher.train = train
        threading.Thread(target=interrupt, daemon=True).start()
        try:
            maxher.run_seeds([maxher.Config(dim=1, seed=s) for s in range(4)], jobs=2)
        except KeyboardInterrupt:
            print("interrupted;", len(maxher.multiprocessing.active_children()), "workers left")"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=HERE, capture_output=True, text=True, timeout=600)
    assert proc.stdout.strip() == "interrupted; 0 workers left", (proc.stdout, proc.stderr)


def test_bootstrap_intervals():
    """Catches bootstrap intervals (exercise 9's and the studies') that do not approach the normal-theory interval,
    or a difference that resamples the groups together (unless paired by seed: then narrower with a shared seed effect)."""
    rng = np.random.default_rng(0)
    assert maxher.bootstrap_ci([4.0] * 7, np.median, rng) == (4.0, 4.0)
    x = np.random.default_rng(1).normal(10.0, 2.0, size=400)
    lo, hi = maxher.bootstrap_ci(x, np.mean, rng)
    half = 1.96 * x.std() / math.sqrt(len(x))  # the normal-theory interval it should approach
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half) and hi == pytest.approx(x.mean() + half, abs=0.1 * half)
    lo, hi = maxher.bootstrap_diff_ci(x + 5.0, x, np.mean, rng)
    assert lo < 5.0 < hi and hi - lo == pytest.approx(math.sqrt(2) * 2 * half, rel=0.15)
    w = lambda a, b, paired: np.ptp(maxher.bootstrap_diff_ci(a, b, np.mean, rng, paired=paired))  # noqa: E731
    luck, (e1, e2, e3, e4) = np.random.default_rng(2).normal(size=20), np.random.default_rng(3).normal(size=(4, 20))
    assert w(luck + 0.2 * e1, luck + 0.2 * e2, True) < 0.5 * w(luck + 0.2 * e1, luck + 0.2 * e2, False)  # seed luck
    assert w(e3, e4, True) == pytest.approx(w(e3, e4, False), rel=0.2)  # independent pairs: about as wide
    with pytest.raises(ValueError, match="x has 20 runs, y 19"):
        maxher.bootstrap_diff_ci(e3, e4[:-1], np.mean, rng, paired=True)
