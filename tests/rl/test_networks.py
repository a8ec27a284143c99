"""Entity tokens (rl.tokens) and the stacked Q-networks (rl.networks)."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from rl.core import PursuitCore
from rl.networks import KnowledgeAttentionNet, StackedMLP, flatten_parameters, tile_agents
from rl.tokens import ENTITY_CLASSES, TokenLayout

torch.set_num_threads(1)


# ---------------------------------------------------------------------- tokens
def test_entity_classes_are_the_state_ontology_classes():
    owl = (Path(__file__).resolve().parents[2] / "ontologies" / "state.owl").read_text()
    assert ENTITY_CLASSES[:4] == ("SelfLocation", "PreyLocation", "OtherPredatorLocation", "SalientCellLocation")
    assert ENTITY_CLASSES[4:] == ("PreyNeighbourCellLocation", "FreeNeighbourCellLocation")
    for name in ENTITY_CLASSES:
        assert f'<owl:Class rdf:about="#{name}">' in owl


def test_layout_from_core_odd_prey_and_predators(rules):
    core = PursuitCore(rules, grid_size=7, n_predators=5, n_prey=3, seed=3)
    layout = TokenLayout.from_obs_layout(core.obs_layout)
    assert layout.obs_dim == core.obs_dim
    assert layout.names == ("self", "prey[0]", "prey[1]", "prey[2]", "other[0]", "other[1]", "other[2]", "other[3]")
    assert layout.type_names == ("SelfLocation",) + ("PreyLocation",) * 3 + ("OtherPredatorLocation",) * 4
    assert [layout.count(c) for c in ENTITY_CLASSES] == [1, 3, 4, 0, 0, 0]
    assert np.array_equal(TokenLayout.for_task(5, 3).gather, layout.gather)

    obs, _ = core.reset(seed=3)
    tokens, types, mask = layout.split(obs)  # (B, P, D) -> (B, P, E, F)
    assert np.array_equal(types, [0, 1, 1, 1, 2, 2, 2, 2])
    assert tokens.shape == (1, 5, 8, 3) and mask.shape == (1, 5, 8) and mask.all()
    o = obs[0, 2]
    assert np.array_equal(tokens[0, 2, 0], [o[0], o[1], 0])  # self: row, col, pad
    assert np.array_equal(tokens[0, 2, 2], o[5:8])  # prey[1]: drow, dcol, alive
    assert np.array_equal(tokens[0, 2, 4], [o[11], o[12], 0])  # other[0]: drow, dcol, pad


def test_layout_masks_captured_prey_and_absent_salient_cells():
    layout = TokenLayout.for_task(3, 2, n_salient=2)
    assert layout.obs_dim == 2 + 6 + 4 + 6
    assert layout.names[-2:] == ("salient[0]", "salient[1]")
    obs = np.random.default_rng(0).random((4, layout.obs_dim), dtype=np.float32)
    obs[:, 4] = 1.0  # prey[0] alive
    obs[:, 7] = 0.0  # prey[1] captured
    obs[:, 14] = 1.0  # salient[0] present
    obs[:, 17] = 0.0  # salient[1] absent
    tokens, types, mask = layout.split(obs)
    assert [ENTITY_CLASSES[t] for t in types][-2:] == ["SalientCellLocation"] * 2
    assert mask.tolist() == [[True, True, False, True, True, True, False]] * 4
    assert np.array_equal(tokens[:, 5], obs[:, 12:15])


def test_layout_salient_fields_already_in_the_observation():
    fields = [
        ("self.row", 0),
        ("self.col", 1),
        ("salient[0].drow", 2),
        ("salient[0].dcol", 3),
        ("salient[0].present", 4),
    ]
    layout = TokenLayout.from_obs_layout(fields, n_salient=1)
    assert layout.names == ("self", "salient[0]", "salient[1]") and layout.obs_dim == 8
    assert layout.gather[2].tolist() == [5, 6, 7]


def test_split_numpy_and_torch_agree():
    layout = TokenLayout.for_task(4, 3, n_salient=1)
    obs = np.random.default_rng(1).random((2, 3, layout.obs_dim), dtype=np.float32)
    obs[..., layout.presence[layout.presence >= 0]] = 1.0
    obs[0, 1, 4] = 0.0
    t_np, ty_np, m_np = layout.split(obs)
    t_t, ty_t, m_t = layout.split(torch.from_numpy(obs))
    assert np.array_equal(ty_np, ty_t.numpy())
    assert isinstance(t_t, torch.Tensor) and t_t.dtype == torch.float32
    assert np.array_equal(t_np, t_t.numpy()) and np.array_equal(m_np, m_t.numpy())
    assert not m_np[0, 1, 1] and m_np.sum() == m_np.size - 1


@pytest.mark.parametrize(
    "fields, message",
    [
        ([("self.row", 0), ("self.col", 1), ("ghost[0].x", 2)], "unknown observation field"),
        ([("self.row", 0), ("self.col", 1), ("prey[0].drow", 2), ("prey[0].dcol", 3)], "lacks observation field"),
        ([("prey[0].drow", 0), ("prey[0].dcol", 1), ("prey[0].alive", 2)], "self token is required"),
        ([("self.row", 0), ("self.col", 0)], "repeated index"),
        ([("self.row", 0), ("self.col", 1), ("other[1].drow", 2), ("other[1].dcol", 3)], "not numbered"),
    ],
)
def test_layout_errors(fields, message):
    with pytest.raises(ValueError, match=message):
        TokenLayout.from_obs_layout(fields)


def test_split_rejects_wrong_width():
    with pytest.raises(ValueError, match="does not match"):
        TokenLayout.for_task(3, 1).split(np.zeros((2, 5), np.float32))


# ---------------------------------------------------------------------- StackedMLP
def test_stacked_mlp_shapes_and_per_agent_sequential():
    P, N, D, A = 3, 5, 11, 7
    net = StackedMLP(P, D, A, hidden=(13, 17), seed=4)
    x = torch.rand(P, N, D)
    q = net(x)
    assert q.shape == (P, N, A)
    for i in range(P):  # agent i is exactly an nn.Sequential with its slice of the weights
        seq = nn.Sequential(nn.Linear(D, 13), nn.ReLU(), nn.Linear(13, 17), nn.ReLU(), nn.Linear(17, A))
        with torch.no_grad():
            for l, lin in enumerate([seq[0], seq[2], seq[4]]):
                lin.weight.copy_(getattr(net, f"weight{l}")[i].T)
                lin.bias.copy_(getattr(net, f"bias{l}")[i, 0])
        torch.testing.assert_close(seq(x[i]), q[i], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="expects input"):
        net(torch.rand(2, N, D))


@pytest.mark.parametrize("hidden", [(13, 17), (64, 64), (6,)])
def test_stacked_mlp_backward_with_is_autograd_bit_for_bit(hidden):
    """forward_keep / backward_with (the DQN update's MLP pass without autograd) give autograd's
    Q-values and gradients exactly, on odd sizes, with the module's weights, other weights (stacked
    over more agents), and written into given tensors; dead ReLUs and zero rows included."""
    P, N, D, A = 3, 37, 11, 5
    net = StackedMLP(P, D, A, hidden=hidden, seed=2)
    g = torch.Generator().manual_seed(3)
    x = torch.rand(P, N, D, generator=g) - 0.5
    g_q = torch.randn(P, N, A, generator=g) * (torch.rand(P, N, 1, generator=g) < 0.7)  # some rows no gradient
    q_ref = net(x)
    want = dict(zip([n for n, _ in net.named_parameters()], torch.autograd.grad(q_ref, list(net.parameters()), g_q)))
    q, inputs = net.forward_keep(None, x)
    assert torch.equal(q, q_ref.detach()) and not q.requires_grad
    got = net.backward_with(None, inputs, g_q)
    assert got.keys() == want.keys() and all(torch.equal(got[n], want[n]) for n in want)
    out = {n: torch.full_like(t, float("nan")) for n, t in want.items()}
    got = net.backward_with(None, inputs, g_q, out=out)
    assert all(got[n] is out[n] and torch.equal(out[n], want[n]) for n in want)
    # other weights, of twice the agents (two networks stacked): as autograd on those leaves
    other = {
        n: torch.cat([t.detach(), t.detach().flip(0) * 0.5]).requires_grad_(True) for n, t in net.named_parameters()
    }
    x2 = torch.cat([x, x.flip(1)])
    g2 = torch.cat([g_q, g_q.flip(1)])
    q2_ref = net.forward_with(other, x2)
    want2 = torch.autograd.grad(q2_ref, list(other.values()), g2)
    q2, inputs2 = net.forward_keep(other, x2)
    assert torch.equal(q2, q2_ref.detach())
    got2 = net.backward_with(other, inputs2, g2)
    assert all(torch.equal(got2[n], w) for n, w in zip(other, want2))


def test_init_is_deterministic_from_the_seed():
    a, b, c = StackedMLP(3, 9, 5, seed=7), StackedMLP(3, 9, 5, seed=7), StackedMLP(3, 9, 5, seed=8)
    assert all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in a.state_dict())
    assert not torch.equal(a.weight0, c.weight0)
    assert not torch.equal(a.weight0[0], a.weight0[1])  # predators start different
    assert torch.equal(StackedMLP(2, 9, 5, seed=7).weight0, a.weight0[:2])  # agent i's init independent of P
    layout = TokenLayout.for_task(3, 1)
    k1, k2 = KnowledgeAttentionNet(3, layout, 5, seed=1), KnowledgeAttentionNet(3, layout, 5, seed=1)
    assert all(torch.equal(k1.state_dict()[k], k2.state_dict()[k]) for k in k1.state_dict())


# ---------------------------------------------------------------------- attention
def _obs_with_absent(layout, P, N, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.random((P, N, layout.obs_dim), dtype=np.float32) * 2 - 1
    _, _, mask = layout.split(x)
    for e in range(layout.n_entities):
        i = layout.presence[e]
        if i >= 0:
            x[..., i] = rng.random((P, N)) < 0.6
    return torch.from_numpy(x)


@pytest.mark.parametrize("P, Q, S, n_layers", [(3, 5, 0, 1), (1, 1, 2, 2), (5, 3, 1, 1), (2, 0, 0, 2)])
def test_attention_shapes_and_weights(P, Q, S, n_layers):
    layout = TokenLayout.for_task(P, Q, n_salient=S)
    net = KnowledgeAttentionNet(P, layout, 5, d_model=16, n_heads=2, n_layers=n_layers, seed=2)
    x = _obs_with_absent(layout, P, 9)
    q, attn = net(x)
    assert q.shape == (P, 9, 5) and attn.shape == (P, 9, layout.n_entities)
    _, _, mask = layout.split(x)
    assert torch.all(attn[~mask] == 0)  # exactly 0 on masked entities
    torch.testing.assert_close(attn.sum(-1), torch.ones(P, 9))
    assert torch.all(attn[mask] > 0)
    assert mask[..., 0].all()  # the self token is always present


def test_attention_fast_path_equals_reference():
    for P, Q, S, H, L in [(3, 1, 0, 2, 1), (4, 3, 2, 4, 2), (1, 0, 0, 1, 1)]:
        layout = TokenLayout.for_task(P, Q, n_salient=S)
        net = KnowledgeAttentionNet(P, layout, 5, d_model=16, n_heads=H, n_layers=L, seed=P)
        x = _obs_with_absent(layout, P, 6, seed=P)
        (q1, a1), (q2, a2) = net(x), net.reference_forward(x)
        torch.testing.assert_close(q1, q2, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(a1, a2, rtol=1e-5, atol=1e-6)
        g1 = torch.autograd.grad(q1.sum(), list(net.parameters()))
        g2 = torch.autograd.grad(net.reference_forward(x)[0].sum(), list(net.parameters()))
        for a, b in zip(g1, g2):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_attention_parameter_shapes_do_not_depend_on_the_task():
    small = KnowledgeAttentionNet(2, TokenLayout.for_task(2, 1), 5)
    large = KnowledgeAttentionNet(2, TokenLayout.for_task(7, 4, n_salient=3), 5)
    assert {k: v.shape for k, v in small.state_dict().items()} == {k: v.shape for k, v in large.state_dict().items()}


def test_same_weights_work_for_2_and_4_predators():
    net2 = KnowledgeAttentionNet(2, TokenLayout.for_task(2, 1), 5, seed=3)
    net4 = KnowledgeAttentionNet(4, TokenLayout.for_task(4, 2, n_salient=1), 5, seed=99)
    net4.load_state_dict(tile_agents(net2.state_dict(), 2, 4))
    x4 = _obs_with_absent(net4.layout, 4, 8)
    q4, attn4 = net4(x4)
    assert q4.shape == (4, 8, 5) and attn4.shape == (4, 8, 1 + 2 + 3 + 1)
    # predator 2 of the 4 runs source predator 0's weights: same function as net2's agent 0 on this task
    net2.set_layout(net4.layout)
    q2, _ = net2(x4[[2, 3]])
    torch.testing.assert_close(q2, q4[[2, 3]])


def test_tile_agents_maps_i_to_i_mod_n_src():
    net = StackedMLP(3, 4, 2, seed=0)
    tiled = tile_agents(net.state_dict(), 3, 5)
    assert tiled["weight0"].shape[0] == 5
    for i in range(5):
        assert torch.equal(tiled["weight0"][i], net.weight0[i % 3])
    with pytest.raises(ValueError, match="not stacked over 4"):
        tile_agents(net.state_dict(), 4, 5)


def test_flatten_parameters_views_and_gradients():
    net = StackedMLP(3, 4, 2, hidden=(5,), seed=0)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    flat, agent_of, link = flatten_parameters(net, 3)
    assert flat.shape == (3 * (4 * 5 + 5 + 5 * 2 + 2),) and torch.bincount(agent_of).tolist() == [37, 37, 37]
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    link()
    net(torch.rand(3, 6, 4)).sum().backward()
    assert flat.grad.abs().sum() > 0
    assert torch.equal(torch.cat([p.grad.reshape(-1) for p in net.parameters()]), flat.grad)
    with torch.no_grad():
        flat.zero_()
    assert float(net.weight0.detach().abs().sum()) == 0.0  # parameters are views of the buffer
    net.load_state_dict(before)  # loading writes through
    assert torch.equal(flat[:60], before["weight0"].reshape(-1))
    # another gradient buffer put in (a row of one shared by several networks): link attaches views of it
    shared = torch.zeros(2, flat.numel())
    flat.grad = shared[1]
    link()
    net(torch.rand(3, 6, 4)).sum().backward()
    assert shared[1].abs().sum() > 0 and not shared[0].any()
    assert all(p.grad.data_ptr() >= shared[1].data_ptr() for p in net.parameters())
    assert torch.equal(torch.cat([p.grad.reshape(-1) for p in net.parameters()]), shared[1])
