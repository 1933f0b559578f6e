"""Tests for maxher.  Each compares the code with something independent of it:
centred finite differences, values worked out by hand, or a plain re-derivation.

Run:  python -m pytest -q
"""

import numpy as np
import pytest

from envs import PointGoalEnv
from nets import MLP, Adam, soft_update


# ----------------------------------------------------------------------------
# Finite differences
# ----------------------------------------------------------------------------
def numerical_grad(f, x, h=1e-6):
    """Centred finite differences of the scalar f() with respect to array x (in place)."""
    grad = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        i = it.multi_index
        old = x[i]
        x[i] = old + h
        f_plus = f()
        x[i] = old - h
        f_minus = f()
        x[i] = old
        grad[i] = (f_plus - f_minus) / (2 * h)
    return grad


def rel_error(a, b):
    return np.max(np.abs(a - b) / np.maximum(1e-8, np.abs(a) + np.abs(b)))


# ----------------------------------------------------------------------------
# nets.py
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("sizes", [[3, 5, 2], [4, 7, 6, 1], [2, 3, 3, 3, 4]])
@pytest.mark.parametrize("out_activation", [None, "tanh"])
def test_mlp_backward_matches_finite_differences(sizes, out_activation):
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
    a = MLP([9, 20, 1], rng=np.random.default_rng(3))
    b = MLP([9, 20, 1], rng=np.random.default_rng(3))
    assert np.array_equal(a.params.flat, b.params.flat)
    assert np.abs(a.params["W1"]).max() <= 1 / 3 and np.abs(a.params["W2"]).max() <= 1 / np.sqrt(20)
    assert np.abs(a.params["W1"]).max() > 0.25  # really uses the whole U(-1/sqrt(9), 1/sqrt(9))


def test_mlp_rejects_bad_arguments():
    with pytest.raises(ValueError, match="out_activation"):
        MLP([2, 3, 1], out_activation="sigmoid")
    with pytest.raises(ValueError, match="sizes"):
        MLP([2])


def test_actor_chain_gradient_matches_finite_differences():
    """d/dtheta^mu of mean(Q(s, mu(s, g), g)), built as in compute_loss_pi (Eq. 6)."""
    from maxher import Agent, Config, compute_loss_pi, q_value, policy

    rng = np.random.default_rng(1)
    agent = Agent(2, 2, 2, Config(dim=2, hidden=6).resolved(), rng)
    o, g = rng.normal(size=(7, 2)), rng.normal(size=(7, 2))

    def minus_j():
        a, _ = policy(agent.actor, o, g)
        return -np.mean(q_value(agent.critic, o, a, g)[0])

    loss, grads = compute_loss_pi(agent, o, g)
    assert loss == pytest.approx(minus_j(), abs=1e-12)
    critic_before = agent.critic.params.flat.copy()
    for name in agent.actor.params:
        assert rel_error(grads[name], numerical_grad(minus_j, agent.actor.params[name])) < 1e-6, name
    assert np.array_equal(agent.critic.params.flat, critic_before)


def test_adam_first_two_steps_by_hand():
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
    a = MLP([2, 3, 1], rng=np.random.default_rng(0))
    b = a.copy()
    assert np.array_equal(a.params.flat, b.params.flat)
    b.params["W1"][0, 0] += 1.0
    assert a.params["W1"][0, 0] != b.params["W1"][0, 0]


def test_save_load_roundtrip_and_shape_mismatch(tmp_path):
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
    env = PointGoalEnv(dim=1, max_steps=3)
    put(env, [-4.0], [4.0])
    flags = [env.step(np.array([0.0]))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_env_compute_reward_is_vectorised():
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


def test_env_seeding():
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
    env = PointGoalEnv(dim=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_env_rejects_bad_dim():
    with pytest.raises(ValueError, match="dim"):
        PointGoalEnv(dim=3)
