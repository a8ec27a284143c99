"""IndependentDQN and JointDQN (rl.agents) on synthetic replay batches."""

import importlib.util
import io
import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from rl.agents import IndependentDQN, JointDQN, default_lr
from rl.tokens import TokenLayout

torch.set_num_threads(1)
BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_agents.py"
A = 5


def make_batch(rng, P, b, D, n_actions=A, reward_scale=1.0, same_index=False):
    """A replay batch in rl.replay's format (leading axes (P, b))."""
    next_mask = rng.random((P, b, n_actions)) < 0.6
    next_mask[..., n_actions - 1] = True
    index = np.tile(np.arange(b), (P, 1)) if same_index else rng.integers(0, 1000, (P, b))
    return dict(
        obs=rng.random((P, b, D), dtype=np.float32),
        action=rng.integers(0, n_actions, (P, b)),
        reward=(rng.standard_normal((P, b)) * reward_scale).astype(np.float32),
        next_obs=rng.random((P, b, D), dtype=np.float32),
        discount=np.where(rng.random((P, b)) < 0.1, 0.0, 0.95).astype(np.float32),
        next_mask=next_mask,
        weight=rng.uniform(0.2, 1.0, (P, b)).astype(np.float32),
        index=index,
    )


def params(agent):
    return {k: v.detach().clone() for k, v in agent.online.state_dict().items()}


def set_constant_q(net, values):
    """Make an MLP output the constant Q-values ``values`` (P, A) for every input."""
    sd = net.state_dict()
    last = max(int(k[len("weight") :]) for k in sd if k.startswith("weight"))
    sd[f"weight{last}"] = torch.zeros_like(sd[f"weight{last}"])
    sd[f"bias{last}"] = torch.as_tensor(values, dtype=torch.float32).reshape(sd[f"bias{last}"].shape)
    net.load_state_dict(sd)


# ---------------------------------------------------------------------- construction
def test_default_lr_and_config_errors():
    assert default_lr("adam") == 6.25e-5 and default_lr("rmsprop") == 5e-5
    assert IndependentDQN(2, 7, A, optimizer="rmsprop").lr == 5e-5
    assert IndependentDQN(2, 7, A).lr == 6.25e-5
    assert IndependentDQN(2, 7, A, optimizer="rmsprop", lr=1e-3).lr == 1e-3
    with pytest.raises(ValueError, match="unknown optimizer"):
        IndependentDQN(2, 7, A, optimizer="sgd")
    with pytest.raises(ValueError, match="unknown network"):
        IndependentDQN(2, 7, A, network="cnn")
    with pytest.raises(ValueError, match="token layout"):
        IndependentDQN(2, 8, A, network="attention", layout=TokenLayout.for_task(2, 1))
    assert IndependentDQN(3, 9, A, network="attention").layout.names == ("self", "prey[0]", "other[0]", "other[1]")


# ---------------------------------------------------------------------- acting
@pytest.mark.parametrize("kind", ["mlp", "attention", "joint"])
def test_illegal_action_is_never_chosen(kind):
    P, D = 3, 2 + 3 * 2 + 2 * 2
    agent = JointDQN(P, D, A, seed=1) if kind == "joint" else IndependentDQN(P, D, A, network=kind, seed=1)
    rng = np.random.default_rng(0)
    chosen = np.zeros(A, dtype=np.int64)
    for trial in range(60):
        B = int(rng.integers(1, 40))
        obs = rng.standard_normal((B, P, D)).astype(np.float32) * 3
        mask = rng.random((B, P, A)) < rng.uniform(0.05, 0.9)
        empty = ~mask.any(-1)
        mask[empty, rng.integers(0, A, empty.sum())] = True  # at least one legal action each
        eps = [0.0, 0.3, 1.0][trial % 3]
        actions, q, attn = agent.act(obs, mask, eps, rng)
        assert actions.shape == (B, P) and actions.dtype == np.int64 and q.shape == (B, P, A)
        assert np.take_along_axis(mask, actions[..., None], -1).all()
        if eps == 0.0:  # greedy: the argmax of Q among legal actions
            assert np.array_equal(actions, np.where(mask, q, -np.inf).argmax(-1)) or kind == "joint"
        np.add.at(chosen, actions.ravel(), 1)
        if kind == "attention":
            assert attn.shape == (B, P, 1 + 2 + 2)
        elif kind == "mlp":
            assert attn is None
    assert (chosen > 0).all()


def test_exploration_is_uniform_over_legal_actions():
    agent = IndependentDQN(1, 4, A, seed=0)
    rng = np.random.default_rng(5)
    mask = np.zeros((20000, 1, A), bool)
    mask[..., [0, 2, 3]] = True
    actions, _, _ = agent.act(np.zeros((20000, 1, 4), np.float32), mask, 1.0, rng)
    counts = np.bincount(actions.ravel(), minlength=A) / actions.size
    assert counts[[1, 4]].sum() == 0 and np.allclose(counts[[0, 2, 3]], 1 / 3, atol=0.02)


def test_act_boxed_in_row_and_bad_shapes():
    agent = IndependentDQN(2, 4, A)
    mask = np.ones((3, 2, A), bool)
    mask[1, 1] = False  # boxed in (an ontology without stay): still acts, the env makes it a stay
    obs = np.random.default_rng(0).normal(size=(3, 2, 4)).astype(np.float32)
    actions, q, _ = agent.act(obs, mask, 0.0, np.random.default_rng())
    assert actions[1, 1] == int(np.argmax(q[1, 1]))
    actions, _, _ = agent.act(obs, mask, 1.0, np.random.default_rng(1))
    assert 0 <= actions[1, 1] < A
    with pytest.raises(ValueError, match="obs must have shape"):
        agent.act(np.zeros((3, 3, 4), np.float32), np.ones((3, 3, A), bool), 0.0, np.random.default_rng())


# ---------------------------------------------------------------------- targets by hand
def hand_agent(double=False, **kw):
    agent = IndependentDQN(2, 3, A, hidden=(8,), double=double, target_update=10**6, **kw)
    set_constant_q(agent.online, [[0.0, 9.0, 1.0, 0.5, 0.0], [2.0, 2.0, 2.0, 2.0, 2.0]])
    set_constant_q(agent.target, [[5.0, 1.0, 3.0, 2.0, 0.0], [1.0, 4.0, 0.0, 6.0, 7.0]])
    return agent


def hand_batch(next_mask, reward=((1.0, 1.0), (0.5, 0.5)), discount=((0.5, 0.5), (0.9, 0.0)), action=((1, 2), (0, 4))):
    b = 2
    return dict(
        obs=np.zeros((2, b, 3), np.float32),
        action=np.asarray(action),
        reward=np.asarray(reward, np.float32),
        next_obs=np.zeros((2, b, 3), np.float32),
        discount=np.asarray(discount, np.float32),
        next_mask=np.asarray(next_mask, bool),
        weight=np.ones((2, b), np.float32),
        index=np.zeros((2, b), int),
    )


def test_target_uses_the_masked_max():
    agent = hand_agent()
    next_mask = [
        [[0, 1, 1, 1, 1], [0, 0, 0, 0, 0]],  # agent 0: action 0 (value 5) illegal; row 2: no legal action
        [[1, 0, 1, 0, 0], [1, 1, 1, 1, 1]],
    ]  # agent 1: 4 and 6 and 7 illegal -> max is 1
    out = agent.update(hand_batch(next_mask))
    # agent 0: q(a=1) = 9, y = 1 + 0.5 * 3 = 2.5 ; q(a=2) = 1, no legal next action: y = 1 + 0.5 * 0 = 1
    # agent 1: q = 2, y = 0.5 + 0.9 * 1 = 1.4 ; terminated (discount 0): y = 0.5
    np.testing.assert_allclose(out["td_abs"], [[6.5, 0.0], [0.6, 1.5]], rtol=1e-6)
    assert out["td_abs"].shape == (2, 2) and out["td_abs"].dtype == np.float32
    np.testing.assert_allclose(out["q_mean"], (9 + 1 + 2 + 2) / 4, rtol=1e-6)
    huber = F.smooth_l1_loss(torch.tensor([9.0, 1.0, 2.0, 2.0]), torch.tensor([2.5, 1.0, 1.4, 0.5]), reduction="none")
    np.testing.assert_allclose(out["loss"], float(huber.mean()), rtol=1e-6)


def test_double_dqn_target_differs_as_expected():
    next_mask = [[[1, 1, 1, 1, 1], [1, 0, 1, 1, 1]], [[1, 1, 1, 1, 1], [1, 1, 1, 1, 1]]]
    discount = ((0.5, 0.5), (0.9, 0.9))
    plain = hand_agent().update(hand_batch(next_mask, discount=discount))
    double = hand_agent(double=True).update(hand_batch(next_mask, discount=discount))
    # agent 0, row 0: vanilla max target = 5; double: online argmax = 1 (9.0) -> target value 1
    # agent 0, row 1: action 1 illegal -> online argmax among legal = 2 (1.0) -> target value 3 (vanilla: 5)
    # agent 1: online is flat (2.0 everywhere) -> argmax 0 -> target value 1 (vanilla: 7)
    y_plain = np.array([[1 + 0.5 * 5, 1 + 0.5 * 5], [0.5 + 0.9 * 7, 0.5 + 0.9 * 7]])
    y_double = np.array([[1 + 0.5 * 1, 1 + 0.5 * 3], [0.5 + 0.9 * 1, 0.5 + 0.9 * 1]])
    q = np.array([[9.0, 1.0], [2.0, 2.0]])
    np.testing.assert_allclose(plain["td_abs"], np.abs(y_plain - q), rtol=1e-6)
    np.testing.assert_allclose(double["td_abs"], np.abs(y_double - q), rtol=1e-6)


def test_importance_weights_scale_the_loss():
    next_mask = np.ones((2, 2, A), bool)
    batch = hand_batch(next_mask)
    batch["weight"] = np.array([[0.5, 0.0], [1.0, 0.25]], np.float32)
    out = hand_agent(loss="mse").update(batch)
    td = out["td_abs"]
    np.testing.assert_allclose(out["loss"], float(np.mean(batch["weight"] * td**2)), rtol=1e-6)


def test_target_network_syncs_every_target_update_steps():
    rng = np.random.default_rng(0)
    agent = IndependentDQN(3, 6, A, target_update=3, lr=1e-2)
    for step in range(1, 7):
        agent.update(make_batch(rng, 3, 16, 6))
        same = all(torch.equal(a, b) for a, b in zip(agent.online.parameters(), agent.target.parameters()))
        assert same == (step % 3 == 0), step
    assert agent.updates == 6


# ---------------------------------------------------------------------- independence
def _slice_state(agent, i):
    sd = agent.state_dict()
    return {k: v[i : i + 1].clone() for k, v in sd["online"].items()}


@pytest.mark.parametrize(
    "network, optimizer, double", [("mlp", "adam", False), ("mlp", "rmsprop", True), ("attention", "adam", True)]
)
def test_stacked_training_equals_separate_training(network, optimizer, double):
    P, D, b = 3, 2 + 3 + 4, 32
    kw = dict(network=network, optimizer=optimizer, double=double, lr=3e-3, target_update=4, grad_clip=1.0)
    stacked = IndependentDQN(P, D, A, seed=11, **kw)
    separate = []
    for i in range(P):
        one = IndependentDQN(1, D, A, seed=100 + i, **kw, layout=stacked.layout)
        one.load_transfer(_slice_state(stacked, i), 1)
        separate.append(one)
    rng = np.random.default_rng(3)
    for _ in range(12):
        batch = make_batch(rng, P, b, D, reward_scale=30.0)  # large errors: clipping is active
        out = stacked.update(batch)
        for i, one in enumerate(separate):
            o1 = one.update({k: v[i : i + 1] for k, v in batch.items()})
            np.testing.assert_allclose(o1["td_abs"][0], out["td_abs"][i], rtol=1e-4, atol=1e-4)
    for i, one in enumerate(separate):
        for name, t in stacked.online.state_dict().items():
            torch.testing.assert_close(one.online.state_dict()[name][0], t[i], rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(
                one.target.state_dict()[name][0], stacked.target.state_dict()[name][i], rtol=1e-4, atol=1e-5
            )


def _bench_module():
    spec = importlib.util.spec_from_file_location("bench_agents", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_agents", mod)
    spec.loader.exec_module(mod)
    return mod


def test_stacked_training_equals_plain_torch_loop():
    """Against three nn.Sequential networks with three torch.optim.Adam (the benchmark's baseline)."""
    bench = _bench_module()
    P, D = 3, 9
    ours = IndependentDQN(P, D, A, lr=1e-3, target_update=5, grad_clip=0.5, seed=2)
    plain = bench.PlainLoopDQN.from_stacked(ours)
    rng = np.random.default_rng(8)
    for _ in range(15):
        batch = make_batch(rng, P, 64, D, reward_scale=5.0)
        o1, o2 = ours.update(batch), plain.update(batch)
        np.testing.assert_allclose(o1["loss"], o2["loss"], rtol=1e-4)
    sd = ours.online.state_dict()
    for i, net in enumerate(plain.nets):
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        for l, lin in enumerate(linears):
            torch.testing.assert_close(lin.weight.detach(), sd[f"weight{l}"][i].T, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(lin.bias.detach(), sd[f"bias{l}"][i, 0], rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------------- determinism
@pytest.mark.parametrize("network", ["mlp", "attention"])
def test_same_seed_same_updates_bit_for_bit(network):
    def run():
        agent = IndependentDQN(3, 9, A, network=network, lr=1e-3, target_update=3, double=True, seed=5)
        rng = np.random.default_rng(0)
        outs = [agent.update(make_batch(rng, 3, 32, 9)) for _ in range(6)]
        acts = agent.act(rng.random((4, 3, 9), dtype=np.float32), np.ones((4, 3, A), bool), 0.5, rng)
        return agent, outs, acts

    a1, o1, acts1 = run()
    old = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        a2, o2, acts2 = run()
    finally:
        torch.use_deterministic_algorithms(old)
    for name, t in a1.online.state_dict().items():
        assert torch.equal(t, a2.online.state_dict()[name]), name
    assert [o["loss"] for o in o1] == [o["loss"] for o in o2]
    assert all(np.array_equal(x["td_abs"], y["td_abs"]) for x, y in zip(o1, o2))
    assert np.array_equal(acts1[0], acts2[0]) and np.array_equal(acts1[1], acts2[1])
    a3 = IndependentDQN(3, 9, A, network=network, seed=6)
    assert not torch.equal(a3._flat, IndependentDQN(3, 9, A, network=network, seed=5)._flat)


# ---------------------------------------------------------------------- it learns
@pytest.mark.parametrize("network", ["mlp", "attention"])
def test_learns_a_contextual_bandit(network):
    """1-step bandit: the best *legal* action depends on the observation (self.row > 0.5 or not).

    Context 0: action 0 pays 1, action 2 pays 0.5. Context 1: action 0 would pay 1 but is
    illegal there, action 3 pays 0.8. Everything else pays 0. Episodes end after one step.
    """
    P, layout = 2, TokenLayout.for_task(2, 1)
    D = layout.obs_dim
    agent = IndependentDQN(P, D, A, network=network, layout=layout, lr=3e-3, target_update=50, seed=0)
    rng = np.random.default_rng(1)
    pay = np.array([[1.0, 0.0, 0.5, 0.0, 0.0], [1.0, 0.0, 0.0, 0.8, 0.0]], np.float32)

    def sample(n):
        obs = rng.uniform(-1, 1, (n, P, D)).astype(np.float32)
        obs[..., 0] = rng.random((n, P))
        obs[..., 4] = 1.0  # the prey is alive
        ctx = (obs[..., 0] > 0.5).astype(int)
        mask = np.ones((n, P, A), bool)
        mask[..., 0] = ctx == 0
        return obs, ctx, mask

    losses = []
    for _step in range(400):
        obs, ctx, mask = sample(64)
        actions, _, _ = agent.act(obs, mask, 1.0, rng)  # uniform exploration over legal actions
        batch = dict(
            obs=obs.transpose(1, 0, 2),
            action=actions.T,
            reward=pay[ctx, actions].T,
            next_obs=obs.transpose(1, 0, 2),
            discount=np.zeros((P, 64), np.float32),
            next_mask=mask.transpose(1, 0, 2),
            weight=np.ones((P, 64), np.float32),
        )
        losses.append(agent.update(batch)["loss"])
    assert np.mean(losses[-50:]) < 0.25 * np.mean(losses[:10])
    obs, ctx, mask = sample(500)
    greedy, _, _ = agent.act(obs, mask, 0.0, rng)
    best = np.where(ctx == 0, 0, 3)
    assert (greedy == best).mean() > 0.95


# ---------------------------------------------------------------------- persistence and transfer
@pytest.mark.parametrize("network", ["mlp", "attention"])
def test_state_dict_round_trip_resumes_exactly(network):
    rng = np.random.default_rng(0)
    batches = [make_batch(rng, 3, 16, 9) for _ in range(8)]
    a = IndependentDQN(3, 9, A, network=network, lr=1e-3, target_update=3)
    for bt in batches[:4]:
        a.update(bt)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = IndependentDQN(3, 9, A, network=network, lr=1e-3, target_update=3, seed=99)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.updates == 4
    for bt in batches[4:]:
        assert a.update(bt)["loss"] == b.update(bt)["loss"]
    assert torch.equal(a._flat, b._flat) and torch.equal(a._target_flat, b._target_flat)
    with pytest.raises(ValueError, match="n_agents=3.*load_transfer"):
        IndependentDQN(4, 11, A, network=network).load_state_dict(a.state_dict())


def test_transfer_attention_3_to_4_predators_and_another_task():
    src = IndependentDQN(3, 9, A, network="attention", lr=1e-3, seed=1)
    rng = np.random.default_rng(0)
    for _ in range(3):
        src.update(make_batch(rng, 3, 16, 9))
    layout4 = TokenLayout.for_task(4, 2, n_salient=1)  # 4 predators, 2 prey, a salient cell
    dst = IndependentDQN(4, layout4.obs_dim, A, network="attention", layout=layout4, seed=7)
    dst.load_transfer(src.state_dict(), 3)
    s, d = src.online.state_dict(), dst.online.state_dict()
    for name in s:
        for i in range(4):
            assert torch.equal(d[name][i], s[name][i % 3]), (name, i)
    assert dst.updates == 0 and torch.equal(dst._flat, dst._target_flat)
    obs = rng.random((2, 4, layout4.obs_dim), dtype=np.float32)
    actions, q, attn = dst.act(obs, np.ones((2, 4, A), bool), 0.0, rng)
    assert actions.shape == (2, 4) and attn.shape == (2, 4, 1 + 2 + 3 + 1)
    dst.update(make_batch(rng, 4, 16, layout4.obs_dim))  # and it trains on the new task


def test_transfer_mlp_needs_the_same_observation_width():
    src = IndependentDQN(3, 9, A)
    with pytest.raises(ValueError, match="network='attention'"):
        IndependentDQN(4, 11, A).load_transfer(src.state_dict(), 3)
    with pytest.raises(ValueError, match="network='attention'"):
        IndependentDQN(4, 11, A).load_transfer(src.state_dict()["online"], 3)
    same = IndependentDQN(5, 9, A)  # same width (another grid size): predators tile
    same.load_transfer(src.state_dict(), 3)
    assert torch.equal(same.online.weight0[4], src.online.weight0[1])
    with pytest.raises(ValueError, match="cannot transfer a 'mlp' network"):
        IndependentDQN(3, 9, A, network="attention").load_transfer(src.state_dict(), 3)


# ---------------------------------------------------------------------- joint policy
def test_joint_encode_decode_and_mask():
    P = 3
    agent = JointDQN(P, 9, A)
    assert agent.n_joint == A**P
    all_actions = np.array(list(itertools.product(range(A), repeat=P)))
    assert np.array_equal(agent.decode(np.arange(A**P)), all_actions)  # itertools.product order
    assert np.array_equal(agent.encode(all_actions), np.arange(A**P))
    j = np.zeros(len(all_actions), np.int64)
    for i in range(P):  # the training loop's encoding: joint = joint * A + a_i
        j = j * A + all_actions[:, i]
    assert np.array_equal(j, np.arange(A**P))
    rng = np.random.default_rng(0)
    mask = rng.random((7, P, A)) < 0.5
    jm = agent.joint_mask(mask)
    assert jm.shape == (7, A**P)
    expect = np.array([[all(mask[b, p, a[p]] for p in range(P)) for a in all_actions] for b in range(7)])
    assert np.array_equal(jm, expect)
    with pytest.raises(ValueError, match=r"5\*\*6 = 15625 actions, more than 4096"):
        JointDQN(6, 13, A)


def test_joint_act_is_legal_and_greedy_on_the_joint_q():
    P, D = 2, 7
    agent = JointDQN(P, D, A, seed=3)
    rng = np.random.default_rng(2)
    obs = rng.standard_normal((50, P, D)).astype(np.float32)
    mask = rng.random((50, P, A)) < 0.5
    mask[..., 4] = True
    actions, q, attn = agent.act(obs, mask, 0.0, rng)
    assert actions.shape == (50, P) and q.shape == (50, P, A) and attn is None
    assert np.take_along_axis(mask, actions[..., None], -1).all()
    qj, _ = agent.core.q_values(obs[:, :1])
    best = np.where(agent.joint_mask(mask), qj[:, 0], -np.inf).argmax(-1)
    assert np.array_equal(agent.encode(actions), best)
    np.testing.assert_allclose(q[:, 0], qj[:, 0].reshape(50, A, A).max(axis=2))  # max-marginals
    np.testing.assert_allclose(q[:, 1], qj[:, 0].reshape(50, A, A).max(axis=1))


def test_joint_update_team_reward_and_both_batch_forms():
    P, D, b = 2, 7, 16
    rng = np.random.default_rng(4)
    batch = make_batch(rng, P, b, D, same_index=True)
    batch["discount"][1] = batch["discount"][0]
    batch["weight"][1] = batch["weight"][0]
    per_agent, joint = JointDQN(P, D, A, lr=1e-3, seed=1), JointDQN(P, D, A, lr=1e-3, seed=1)
    o1 = per_agent.update(batch)
    jb = dict(
        obs=batch["obs"][:1],
        action=per_agent.encode(batch["action"].T)[None],
        reward=batch["reward"].sum(0, keepdims=True),
        next_obs=batch["next_obs"][:1],
        discount=batch["discount"][:1],
        weight=batch["weight"][:1],
        next_mask=per_agent.joint_mask(batch["next_mask"].transpose(1, 0, 2))[None],
    )
    o2 = joint.update(jb)
    assert o1["td_abs"].shape == (P, b) and o2["td_abs"].shape == (1, b)
    assert o1["loss"] == o2["loss"] and np.array_equal(o1["td_abs"][1], o2["td_abs"][0])
    assert torch.equal(per_agent.core._flat, joint.core._flat)
    # team reward by hand: constant Q, terminated transitions -> td = |sum of rewards - Q(obs, joint action)|
    hand = JointDQN(P, D, A, hidden=(4,))
    set_constant_q(hand.online, np.arange(A**P, dtype=np.float32)[None])
    batch["discount"][:] = 0.0
    out = hand.update(batch)
    joint_a = hand.encode(batch["action"].T)
    np.testing.assert_allclose(out["td_abs"][0], np.abs(batch["reward"].sum(0) - joint_a), rtol=1e-5)
    batch["index"][1, 0] += 1
    with pytest.raises(ValueError, match="same transitions"):
        hand.update(batch)


def test_joint_state_dict_round_trip():
    rng = np.random.default_rng(0)
    a = JointDQN(2, 7, A, lr=1e-3)
    a.update(make_batch(rng, 2, 8, 7, same_index=True))
    b = JointDQN(2, 7, A, seed=5)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.core._flat, b.core._flat) and b.updates == 1
    with pytest.raises(ValueError, match="has 2 predators x 5 actions, this one 3 x 5"):
        JointDQN(3, 9, A).load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="cannot move from 2 to 3 predators"):
        JointDQN(3, 9, A).load_transfer(a.state_dict(), 2)


# ---------------------------------------------------------------------- benchmark
def test_bench_agents_smoke(capsys):
    bench = _bench_module()
    ms = bench.main(["--seconds", "0.02", "--repeats", "1"])
    out = capsys.readouterr().out
    assert set(ms) == {"ours", "plain", "plain_fused", "attention"} and all(v > 0 for v in ms.values())
    assert "| IndependentDQN (stacked MLP) |" in out and "plain / ours" in out


@pytest.mark.parametrize("network", ["mlp", "attention"])
def test_deepcopy_and_pickle_keep_training_identically(network):
    import copy
    import pickle

    rng = np.random.default_rng(0)
    a = IndependentDQN(3, 9, A, network=network, lr=1e-3)
    a.update(make_batch(rng, 3, 8, 9))
    copies = [copy.deepcopy(a), pickle.loads(pickle.dumps(a))]
    batch = make_batch(rng, 3, 8, 9)
    loss = a.update(batch)["loss"]
    for b in copies:
        assert b.update(batch)["loss"] == loss and torch.equal(a._flat, b._flat) and b.updates == 2
        assert b.online.weight0.data_ptr() == b._flat.data_ptr() if network == "mlp" else True


def test_joint_dqn_with_the_attention_network():
    rng = np.random.default_rng(1)
    agent = JointDQN(3, 9, A, network="attention", lr=1e-3)
    out = agent.update(make_batch(rng, 3, 8, 9, same_index=True))
    assert out["td_abs"].shape == (3, 8)
    actions, q, attn = agent.act(rng.random((2, 3, 9), dtype=np.float32), np.ones((2, 3, A), bool), 0.1, rng)
    assert actions.shape == (2, 3) and q.shape == (2, 3, A) and attn.shape == (2, 3, 4)


def _autograd_update(agent, batch):
    """The plain formulation of IndependentDQN.update (full autograd graph from the loss, the exact
    per-predator clipping, ``optimizer.step()``): the fast path must give the same bits."""
    t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items() if k != "index"}
    obs, action, reward, next_obs = t["obs"], t["action"].long(), t["reward"], t["next_obs"]
    discount, next_mask, weight = t["discount"], t["next_mask"].bool(), t.get("weight")
    with torch.no_grad():
        next_q = agent.target.q_and_attention(next_obs)[0]
        if agent.double:
            online_next = agent.online.q_and_attention(next_obs)[0].masked_fill(~next_mask, float("-inf"))
            next_v = next_q.gather(-1, online_next.argmax(dim=-1, keepdim=True)).squeeze(-1)
        else:
            next_v = next_q.masked_fill(~next_mask, float("-inf")).amax(dim=-1)
        next_v = torch.where(next_mask.any(dim=-1), next_v, torch.zeros(()))
        target = torch.addcmul(reward, discount, next_v)
    q = agent.online.q_and_attention(obs)[0].gather(-1, action.unsqueeze(-1)).squeeze(-1)
    loss_fn = F.smooth_l1_loss if agent.loss_name == "huber" else F.mse_loss
    per_sample = loss_fn(q, target, reduction="none")
    if weight is not None:
        per_sample = per_sample * weight
    per_agent = per_sample.mean(dim=1)
    agent._link_grads()
    per_agent.sum().backward()
    if agent.grad_clip:
        g = agent._flat.grad
        norm = torch.mv(agent._agent_rows, g.square()).sqrt_()
        coef = (agent.grad_clip / (norm + 1e-6)).clamp_(max=1.0)
        if bool((coef < 1.0).any()):
            g.mul_(coef.index_select(0, agent._agent_of))
    agent.optimizer.step()
    agent.updates += 1
    if agent.updates % agent.target_update == 0:
        agent.sync_target()
    return {"loss": float(per_agent.detach().mean()), "td_abs": (target - q.detach()).abs().numpy()}


@pytest.mark.parametrize(
    "kw, weighted, masks",
    [
        (dict(), True, "some"),  # the paper's: huber, Adam, clip 10 (not reached)
        (dict(grad_clip=0.05, lr=1e-2), True, "some"),  # clipping active
        (dict(loss="mse", double=True), False, "none-legal-rows"),
        (dict(optimizer="rmsprop", grad_clip=None), True, "all"),
    ],
)
def test_fast_update_is_bit_identical_to_the_autograd_formulation(kw, weighted, masks):
    P, D = 3, 15 if kw.get("network") != "attention" else None
    if kw.get("network") == "attention":
        D = 2 + 3 + 2 * (P - 1)
    fast = IndependentDQN(P, D, A, target_update=7, seed=3, **kw)
    ref = IndependentDQN(P, D, A, target_update=7, seed=3, **kw)
    rng = np.random.default_rng(0)
    for step in range(25):
        batch = make_batch(rng, P, 32, D, reward_scale=5.0)
        if masks == "all":
            batch["next_mask"][:] = True
        elif masks == "none-legal-rows":
            batch["next_mask"][:, :3] = False
        if not weighted:
            del batch["weight"]
        a, b = fast.update(batch), _autograd_update(ref, batch)
        assert a["loss"] == b["loss"], step
        np.testing.assert_array_equal(a["td_abs"], b["td_abs"])
        for k, v in ref.online.state_dict().items():
            assert torch.equal(fast.online.state_dict()[k], v), (step, k)
        for k, v in ref.target.state_dict().items():
            assert torch.equal(fast.target.state_dict()[k], v), (step, k)
    sa, sb = fast.optimizer.state_dict()["state"], ref.optimizer.state_dict()["state"]
    for i in sb:
        for k, v in sb[i].items():
            if k == "exp_avg":  # denormals are flushed in the fast Adam step: equal but for those
                tiny = v.abs() < torch.finfo(torch.float32).tiny
                assert torch.equal(sa[i][k][~tiny], v[~tiny]) and (sa[i][k][tiny].abs() < 1e-37).all()
            else:
                assert torch.equal(sa[i][k], v), k


def test_the_attention_update_trains_as_autograd_does_within_float_tolerance():
    """The attention network's update runs a hand-written numpy backward (rl.networks
    KnowledgeAttentionNet.backward_numpy) instead of autograd: not the same bits (another order of
    float32 sums), the same training to float tolerance over many steps, clipping and Double DQN on."""
    P = 3
    D = 2 + 3 + 2 * (P - 1)
    kw = dict(network="attention", double=True, grad_clip=0.5, lr=1e-3)
    fast = IndependentDQN(P, D, A, target_update=7, seed=3, **kw)
    ref = IndependentDQN(P, D, A, target_update=7, seed=3, **kw)
    rng = np.random.default_rng(0)
    for step in range(25):
        batch = make_batch(rng, P, 32, D, reward_scale=5.0)
        a, b = fast.update(batch), _autograd_update(ref, batch)
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4), step
        np.testing.assert_allclose(a["td_abs"], b["td_abs"], rtol=1e-3, atol=1e-4)
    moved = 0.0
    for k, v in ref.online.state_dict().items():
        torch.testing.assert_close(fast.online.state_dict()[k], v, rtol=1e-4, atol=2e-5, msg=k)
        moved = max(moved, float((v - IndependentDQN(P, D, A, seed=3, **kw).online.state_dict()[k]).abs().max()))
    assert moved > 1e-2  # the networks did train: the tolerance is far below what 25 steps changed


@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(double=True, grad_clip=0.05, lr=1e-2),
        dict(grad_clip=0.05, lr=1e-2, batch=37),  # 3 x 37 rows: blocks off 64-byte boundaries, updated one by one
        dict(grad_clip=0.05, lr=1e-2, batch=48),
        dict(loss="mse", optimizer="rmsprop"),
        dict(network="attention"),
    ],
)
def test_updates_stacked_over_agents_are_bit_identical_to_each_agent_alone(kw):
    """rl.agents.update_together (several seeds' agents in one stacked update) against each agent's own
    update: the same losses, TD errors, parameters and target syncs, bit for bit, over 30 steps with
    rows that have illegal next actions; a joint-policy agent in the same call updates on its own.
    Clipping on (grad_clip 0.05) reads each agent's gradient from its row of the shared buffer: a row
    not on a 64-byte boundary gave other clipped gradients (rl.agents._shared_grads)."""
    from rl.agents import update_together

    kw = dict(kw)
    b = kw.pop("batch", 32)
    P, D = 3, 9
    alone = [IndependentDQN(P, D, A, seed=s, target_update=7, **kw) for s in range(4)]
    stacked = [IndependentDQN(P, D, A, seed=s, target_update=7, **kw) for s in range(4)]
    joint, joint_ref = JointDQN(P, D, A, seed=9), JointDQN(P, D, A, seed=9)
    rngs = [np.random.default_rng(s) for s in range(4)]
    for step in range(30):
        batches = [make_batch(r, P, b, D, reward_scale=5.0) for r in rngs]
        if step % 3 == 0:
            batches[1]["next_mask"][:, :4] = False
        jb = make_batch(rngs[0], P, 8, D, same_index=True)
        want = [a.update(b) for a, b in zip(alone, batches)] + [joint_ref.update(jb)]
        got = update_together(stacked + [joint], batches + [jb])
        for w, g in zip(want, got):
            assert w["loss"] == g["loss"] and w["q_mean"] == g["q_mean"], step
            np.testing.assert_array_equal(w["td_abs"], g["td_abs"])
    for a, s in zip(alone + [joint_ref.core], stacked + [joint.core]):
        for net in ("online", "target"):
            want_sd, got_sd = getattr(a, net).state_dict(), getattr(s, net).state_dict()
            assert all(torch.equal(want_sd[k], got_sd[k]) for k in want_sd), net


@pytest.mark.parametrize("double", [False, True])
def test_attention_update_uses_the_current_target_network(double):
    """The attention update's TD errors equal those computed from the reference forward of the online and
    target networks as they are before each update, across target syncs (rl.agents._stacked_weights keeps
    the target rows between syncs and must renew them at each one), alone and stacked with another agent."""
    from rl.agents import update_together

    agents = [
        IndependentDQN(3, 9, A, network="attention", lr=3e-3, target_update=3, double=double, seed=s) for s in (4, 5)
    ]
    rng = np.random.default_rng(1)
    for step in range(9):
        batches = [make_batch(rng, 3, 16, 9, reward_scale=5.0) for _ in agents]
        want = []
        for agent, batch in zip(agents, batches):
            with torch.no_grad():
                q = agent.online.reference_forward(torch.from_numpy(batch["obs"]))[0]
                nq = agent.target.reference_forward(torch.from_numpy(batch["next_obs"]))[0]
                illegal = torch.from_numpy(~batch["next_mask"])
                if double:
                    on = agent.online.reference_forward(torch.from_numpy(batch["next_obs"]))[0]
                    v = nq.gather(-1, on.masked_fill(illegal, -np.inf).argmax(-1, keepdim=True)).squeeze(-1)
                else:
                    v = nq.masked_fill(illegal, -np.inf).amax(-1)
                y = torch.from_numpy(batch["reward"]) + torch.from_numpy(batch["discount"]) * v
                qa = q.gather(-1, torch.from_numpy(batch["action"]).unsqueeze(-1)).squeeze(-1)
                want.append((y - qa).abs().numpy())
        outs = update_together(agents, batches) if step % 2 else [a.update(b) for a, b in zip(agents, batches)]
        for out, w in zip(outs, want):
            np.testing.assert_allclose(out["td_abs"], w, rtol=1e-4, atol=1e-4)
    assert all(a.updates == 9 for a in agents)


@pytest.mark.parametrize("B", [1, 2, 3, 16, 37, 64])
def test_acting_stacked_over_agents_is_bit_identical_to_each_agent_alone(B):
    """rl.agents.q_values_together against each agent's own q_values, bit for bit, for observation
    batches of B rows: stacked when each agent's blocks start on 64-byte boundaries (or B = 1), one by
    one otherwise (3 x 2 rows stacked gave agents 1-3 other Q-values in their last bits)."""
    from rl.agents import q_values_together

    P, D = 3, 9
    agents = [IndependentDQN(P, D, A, seed=s) for s in range(4)]
    rng = np.random.default_rng(B)
    for _ in range(3):
        obs = [rng.standard_normal((B, P, D)).astype(np.float32) for _ in agents]
        for a, o, (q, _) in zip(agents, obs, q_values_together(agents, obs)):
            np.testing.assert_array_equal(q, a.q_values(o)[0])
