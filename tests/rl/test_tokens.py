"""Prey-neighbour and salient-cell entity tokens (rl.tokens) and the attention network over them."""

import numpy as np
import pytest
import torch

from rl.agents import IndependentDQN
from rl.core import PursuitCore
from rl.networks import KnowledgeAttentionNet
from rl.tokens import ENTITY_CLASSES, TokenLayout, salient_fields, salient_order

torch.set_num_threads(1)


def _core(rules, shape=(7, 12), P=3, Q=2, seed=0):
    return PursuitCore(rules, grid_size=shape, n_predators=P, n_prey=Q, prey_neighbours=True, seed=seed)


# ---------------------------------------------------------------------- prey-neighbour tokens
def test_prey_neighbour_tokens_are_the_cells_around_each_prey(rules):
    core = _core(rules)
    H, W = core.shape
    K = len(rules.neighbour_offsets)
    layout = TokenLayout.for_core(core)
    assert layout.obs_dim == core.obs_dim
    assert layout.count("PreyNeighbourCellLocation") == 2 * K and layout.count("FreeNeighbourCellLocation") == 2
    assert layout.names[5:7] == ("prey[0].nb0", "prey[0].nb1") and layout.names[-2:] == ("prey[0].free", "prey[1].free")
    for seed in range(5):
        obs, _ = core.reset(seed=seed)
        tokens, types, mask = layout.split(obs)
        assert mask.all()
        pred, prey = core.predators[0], core.prey[0]
        occupied = {tuple(c) for c in pred.tolist()}
        for p in range(core.P):
            for q in range(core.Q):
                for k, (dr, dc) in enumerate(np.asarray(rules.neighbour_offsets).tolist()):
                    e = layout.names.index(f"prey[{q}].nb{k}")
                    assert ENTITY_CLASSES[types[e]] == "PreyNeighbourCellLocation"
                    cell = (prey[q, 0] + dr, prey[q, 1] + dc)
                    blocks = not (0 <= cell[0] < H and 0 <= cell[1] < W) or cell in occupied
                    want = [(cell[0] - pred[p, 0]) / (H - 1), (cell[1] - pred[p, 1]) / (W - 1), float(blocks)]
                    np.testing.assert_allclose(tokens[0, p, e], want, atol=1e-6)
                e = layout.names.index(f"prey[{q}].free")
                i = dict(core.obs_layout)[f"prey[{q}].free_drow"]
                np.testing.assert_array_equal(tokens[0, p, e], [obs[0, p, i], obs[0, p, i + 1], 0.0])


def test_captured_prey_masks_its_neighbour_and_free_tokens(rules):
    core = _core(rules, shape=5, P=2, Q=2)
    layout = TokenLayout.for_core(core)
    obs, _ = core.reset(seed=1)
    alive = dict(core.obs_layout)["prey[1].alive"]
    obs = obs.copy()
    obs[..., alive] = 0.0
    _, _, mask = layout.split(obs)
    dead = [e for e, n in enumerate(layout.names) if n.startswith("prey[1]")]
    assert len(dead) == 1 + len(rules.neighbour_offsets) + 1
    assert not mask[..., dead].any() and mask[..., [e for e in range(layout.n_entities) if e not in dead]].all()


def test_prey_neighbour_fields_need_the_grid_and_the_neighbourhood(rules):
    core = _core(rules, shape=6)
    with pytest.raises(ValueError, match="shape=.*neighbour_offsets"):
        TokenLayout.from_obs_layout(core.obs_layout)
    with pytest.raises(ValueError, match="4 neighbour fields per prey but 2 offsets"):
        TokenLayout.from_obs_layout(core.obs_layout, shape=6, neighbour_offsets=[(0, 1), (1, 0)])
    fields = [(n, i) for n, i in core.obs_layout if n != "prey[1].free_dcol"]
    with pytest.raises(ValueError, match="same prey-neighbour fields"):
        TokenLayout.from_obs_layout(fields, shape=6, neighbour_offsets=rules.neighbour_offsets)
    same = TokenLayout.for_task(3, 2, prey_neighbours=True, shape=core.shape, neighbour_offsets=rules.neighbour_offsets)
    ref = TokenLayout.for_core(core)
    assert same.names == ref.names and np.array_equal(same.gather, ref.gather) and np.array_equal(same.const, ref.const)


# ---------------------------------------------------------------------- salient cells
def _salient_loop(predators, cells, shape, S):
    H, W = shape
    B, P, _ = predators.shape
    out = np.zeros((B, P, S, 3), np.float32)
    for b in range(B):
        for p in range(P):
            r, c = predators[b, p]
            order = sorted(cells[b], key=lambda x: (abs(x[0] - r) + abs(x[1] - c), x[0], x[1]))
            for s, (a, d) in enumerate(order[:S]):
                out[b, p, s] = ((a - r) / max(H - 1, 1), (d - c) / max(W - 1, 1), 1.0)
    return out.reshape(B, P, 3 * S)


@pytest.mark.parametrize("shape", [(7, 12), (1, 9), (10, 10)])
def test_salient_fields_nearest_first(shape):
    rng = np.random.default_rng(0)
    H, W = shape
    B, P = 6, 4
    pred = np.stack([rng.integers(0, H, (B, P)), rng.integers(0, W, (B, P))], -1)
    cells = [[(int(rng.integers(H)), int(rng.integers(W))) for _ in range(rng.integers(0, 6))] for _ in range(B)]
    cells[0] = []
    for S in (0, 1, 3, 8):
        got = salient_fields(pred, cells, shape, S)
        assert got.dtype == np.float32 and got.shape == (B, P, 3 * S)
        np.testing.assert_allclose(got, _salient_loop(pred, cells, shape, S), atol=1e-6)
    assert not salient_fields(pred, cells, shape, 3)[0].any()  # no cells: every slot all zero


def test_salient_cells_are_ordered_by_the_ontologys_moves(rules):
    """With diagonal moves (an edited action ontology) the nearest salient cell is the one fewest moves
    away, not the Manhattan-nearest: the network's slots, the recorded slots' order (salient_order) and
    the trainer's "observes the prey" count all use kbs.grid's move distances."""
    import dataclasses

    from tests.rl.test_rl_core import _with_diagonals, core

    king = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1), (0, 0)], dtype=np.int64)
    diag = dataclasses.replace(rules, action_delta=king, is_stay=(king == 0).all(axis=1))
    pred = np.array([[[0, 0]]])
    cells = [[(0, 4), (3, 3)]]  # 4 moves either way by Manhattan order (4 vs 6); 4 vs 3 with diagonals
    assert salient_order((0, 0), cells[0]) == [(0, 4), (3, 3)]
    assert salient_order((0, 0), cells[0], rules=diag, shape=(5, 6)) == [(3, 3), (0, 4)]
    assert salient_order((0, 0), cells[0], rules=rules, shape=(5, 6)) == [(0, 4), (3, 3)]
    got = salient_fields(pred, cells, (5, 6), 1, rules=diag).reshape(3)
    np.testing.assert_allclose(got, [3 / 4, 3 / 5, 1.0])
    np.testing.assert_allclose(salient_fields(pred, cells, (5, 6), 1, rules=rules).reshape(3), [0.0, 4 / 5, 1.0])
    # a prey diagonally beside a predator: one move away with diagonal moves, two without
    for moves, near in ((_with_diagonals(rules), True), (rules, False)):
        game = core(moves, (5, 6), P=1, Q=1, B=1)
        game.set_state(predators=[(0, 0)], prey=[(1, 1)])
        assert game.prey_within(1).tolist() == [near]


def test_salient_fields_ties_by_row_then_column():
    pred = np.array([[[2, 2]]])
    cells = [[(3, 2), (2, 1), (1, 2), (2, 3), (4, 4)]]  # four at distance 1
    got = salient_fields(pred, cells, (5, 5), 5).reshape(5, 3)
    assert salient_order((2, 2), cells[0]) == [(1, 2), (2, 1), (2, 3), (3, 2), (4, 4)]
    np.testing.assert_allclose(got[:, :2] * 4, [[-1, 0], [0, -1], [0, 1], [1, 0], [2, 2]])
    assert got[:, 2].tolist() == [1, 1, 1, 1, 1]
    with pytest.raises(ValueError, match="one list per grid"):
        salient_fields(pred, [], (5, 5), 2)


def test_salient_fields_compose_with_prey_neighbour_tokens(rules):
    core = _core(rules, P=4, Q=2)
    S = 3
    layout = TokenLayout.for_core(core, n_salient=S)
    assert layout.obs_dim == core.obs_dim + 3 * S and layout.names[-S:] == ("salient[0]", "salient[1]", "salient[2]")
    obs, _ = core.reset(seed=4)
    cells = [[(0, 0), (6, 11)]]
    x = np.concatenate([obs, salient_fields(core.predators, cells, core.shape, S)], axis=-1)
    tokens, types, mask = layout.split(x)
    assert [ENTITY_CLASSES[t] for t in types[-S:]] == ["SalientCellLocation"] * S
    assert mask[0, :, -S:].tolist() == [[True, True, False]] * 4  # two cells, three slots
    for p in range(4):
        first = salient_order(core.predators[0, p], cells[0])[0]
        r, c = core.predators[0, p]
        np.testing.assert_allclose(tokens[0, p, -S], [(first[0] - r) / 6, (first[1] - c) / 11, 1.0], atol=1e-6)


# ---------------------------------------------------------------------- the network over them
def _random_obs(layout, P, N, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (P, N, layout.obs_dim)).astype(np.float32)
    for i in set(layout.presence[layout.presence >= 0].tolist()):
        x[..., i] = rng.random((P, N)) < 0.6
    return torch.from_numpy(x)


def test_fast_path_equals_reference_with_every_token_kind(rules):
    core = _core(rules, P=4, Q=3)
    layout = TokenLayout.for_core(core, n_salient=2)
    for H, L in [(2, 1), (4, 2)]:
        net = KnowledgeAttentionNet(4, layout, 5, d_model=16, n_heads=H, n_layers=L, seed=H)
        x = _random_obs(layout, 4, 7, seed=H)
        (q1, a1), (q2, a2) = net.forward_heads(x), net.reference_forward(x, heads=True)
        torch.testing.assert_close(q1, q2, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(a1, a2, rtol=1e-5, atol=1e-6)
        assert a1.shape == (4, 7, H, layout.n_entities)
        _, _, mask = layout.split(x)
        torch.testing.assert_close(a1.sum(-1), torch.ones(4, 7, H))  # each head sums to one
        assert torch.all(a1.masked_select(~mask.unsqueeze(2)) == 0)
        torch.testing.assert_close(net(x)[1], a1.mean(2))
        g1 = torch.autograd.grad(q1.sum(), list(net.parameters()))
        g2 = torch.autograd.grad(net.reference_forward(x)[0].sum(), list(net.parameters()))
        for a, b in zip(g1, g2):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_weights_transfer_from_10x10_3_predators_to_7x12_4_predators_2_prey(rules):
    src_core = PursuitCore(rules, grid_size=10, n_predators=3, n_prey=1, seed=0)
    src = IndependentDQN(3, src_core.obs_dim, 5, network="attention", layout=TokenLayout.for_core(src_core), seed=1)
    dst_core = _core(rules, shape=(7, 12), P=4, Q=2)
    layout = TokenLayout.for_core(dst_core, n_salient=2)
    dst = IndependentDQN(4, layout.obs_dim, 5, network="attention", layout=layout, seed=2)
    dst.load_transfer(src.state_dict())
    for name, t in dst.online.state_dict().items():  # identical weights: agent i has source agent i % 3
        assert torch.equal(t, src.online.state_dict()[name][torch.arange(4) % 3]), name
    obs, _ = dst_core.reset(seed=3)
    x = np.concatenate([obs, salient_fields(dst_core.predators, [[(3, 5)]], dst_core.shape, 2)], axis=-1)
    q, attn = dst.q_values(x)
    assert q.shape == (1, 4, 5) and attn.shape == (1, 4, layout.n_entities)
    assert np.isfinite(q).all() and np.isfinite(attn).all()
    np.testing.assert_allclose(attn.sum(-1), 1.0, rtol=1e-5)
    assert (attn[0, :, -1] == 0).all() and (attn[0, :, -2] > 0).all()  # one salient cell, two slots


def test_a_state_dict_from_before_the_neighbour_classes_still_loads():
    net = KnowledgeAttentionNet(2, TokenLayout.for_task(2, 1), 5, seed=0)
    old = {k: v.clone() for k, v in net.state_dict().items()}
    old["token_weight"], old["type_embedding"] = old["token_weight"][:, :4], old["type_embedding"][:, :4]
    fresh = KnowledgeAttentionNet(2, TokenLayout.for_task(2, 1), 5, seed=5)
    fresh.load_state_dict(old)
    assert torch.equal(fresh.token_weight[:, :4], net.token_weight[:, :4]) and not fresh.token_weight[:, 4:].any()
    x = _random_obs(fresh.layout, 2, 3)
    torch.testing.assert_close(fresh(x)[0], net(x)[0])  # no token of the new classes in this task


@pytest.fixture(params=[True, False], ids=["compiled", "numpy"])
def attention_core(request, monkeypatch):
    """Both paths of the attention core: compiled (rl.attention_jit) and numpy's stacked matmuls."""
    from rl import attention_jit

    monkeypatch.setattr(attention_jit, "USE_JIT", request.param)
    return request.param


def test_acting_in_numpy_equals_the_reference_and_follows_parameter_updates(rules, attention_core):
    import copy

    from rl.networks import flatten_parameters

    core = _core(rules, P=3, Q=2)
    layout = TokenLayout.for_core(core, n_salient=2)
    net = KnowledgeAttentionNet(3, layout, 5, d_model=16, n_heads=4, n_layers=2, seed=7)
    flat, _, _ = flatten_parameters(net, 3)
    x = _random_obs(layout, 3, 64, seed=1)  # a DQN target's batch
    for _ in range(3):
        with torch.no_grad():
            q1, a1 = net.forward_heads(x)  # numpy (no autograd, few rows)
            q2, a2 = net.reference_forward(x, heads=True)
        assert q1.dtype == torch.float32 and a1.shape == a2.shape
        torch.testing.assert_close(q1, q2, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(a1, a2, rtol=1e-5, atol=1e-6)
        with torch.no_grad():  # an optimizer-like in-place update of the flat buffer: acting sees it
            flat.add_(torch.randn_like(flat) * 0.1)
    for n in (1, 3):  # a few rows (acting): the whole network as one compiled loop when compiled
        with torch.no_grad():
            q1, a1 = net.forward_heads(x[:, :n])
            q2, a2 = net.reference_forward(x[:, :n], heads=True)
        torch.testing.assert_close(q1, q2, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(a1, a2, rtol=1e-5, atol=1e-6)
    twin = copy.deepcopy(net)
    with torch.no_grad():
        twin.head_b1.add_(1.0)
        torch.testing.assert_close(twin(x)[0], net(x)[0] + 1.0)  # the copy's own weights, not the original's


def test_the_hand_written_backward_equals_autograd_on_the_reference(rules, attention_core):
    """``backward_numpy`` (the training update's backward) against autograd on ``reference_forward``:
    every token kind, several heads and rounds, absent entities, a weighted output gradient."""
    core = _core(rules, P=3, Q=2)
    layout = TokenLayout.for_core(core, n_salient=2)
    for H, L, N in [(2, 1, 64), (4, 2, 9)]:
        net = KnowledgeAttentionNet(3, layout, 5, d_model=16, n_heads=H, n_layers=L, seed=H + L)
        x = _random_obs(layout, 3, N, seed=L)
        g_q = torch.from_numpy(np.random.default_rng(H).standard_normal((3, N, 5)).astype(np.float32))
        q_np, heads, cache = net._forward_numpy(x.numpy(), keep=True)
        q_ref, heads_ref = net.reference_forward(x, heads=True)
        torch.testing.assert_close(torch.from_numpy(q_np), q_ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(torch.from_numpy(heads), heads_ref, rtol=1e-5, atol=1e-6)
        names = [n for n, _ in net.named_parameters()]
        want = torch.autograd.grad((q_ref * g_q).sum(), list(net.parameters()))
        got = net.backward_numpy(cache, g_q.numpy())
        assert sorted(got) == sorted(names)
        for name, ref in zip(names, want):
            assert got[name].shape == tuple(ref.shape), name
            torch.testing.assert_close(torch.from_numpy(np.asarray(got[name])), ref, rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.parametrize("P, N", [(1, 1), (1, 37), (5, 9), (5, 64)])
def test_the_training_forward_and_backward_equal_autograd_on_odd_shapes(rules, attention_core, P, N):
    """The update's forward and hand-written backward (compiled: rounds in the class weights'
    coordinates, rl.networks._forward_coef, whose kernels run the rows as SIMD lanes, so odd row
    counts leave a remainder) against ``reference_forward`` and autograd: a 7x12 grid, 1 and 5
    predators, 2 prey with neighbour cells, 3 salient slots (the last always absent, others at
    random), 1 and 4 heads, one and two rounds; the network stacked with a second one (the
    update's online + target call, ``keep_rows``) gives the same; gradients written into given
    arrays (``out``) are the same values, in those arrays."""
    core = _core(rules, shape=(7, 12), P=P, Q=2)
    layout = TokenLayout.for_core(core, n_salient=3)
    e_last = layout.names.index("salient[2]")
    last_salient = int(layout.presence[e_last])  # its presence field
    for H, L in [(1, 1), (4, 2)]:
        net = KnowledgeAttentionNet(P, layout, 5, d_model=16, n_heads=H, n_layers=L, seed=P + H)
        other = KnowledgeAttentionNet(P, layout, 5, d_model=16, n_heads=H, n_layers=L, seed=99)
        x = _random_obs(layout, P, N, seed=N + H)
        x[..., last_salient] = 0.0  # a padded slot: no salient cell there
        g_q = torch.from_numpy(np.random.default_rng(N).standard_normal((P, N, 5)).astype(np.float32))
        q_np, heads, cache = net._forward_numpy(x.numpy(), keep=True)
        q_ref, heads_ref = net.reference_forward(x, heads=True)
        torch.testing.assert_close(torch.from_numpy(q_np), q_ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(torch.from_numpy(np.ascontiguousarray(heads)), heads_ref, rtol=1e-5, atol=1e-6)
        assert (heads[..., e_last] == 0).all() and (heads.sum(-1) > 0.999).all()
        names = [n for n, _ in net.named_parameters()]
        want = dict(zip(names, torch.autograd.grad((q_ref * g_q).sum(), list(net.parameters()))))
        got = net.backward_numpy(cache, g_q.numpy())
        for name in names:
            torch.testing.assert_close(
                torch.from_numpy(np.asarray(got[name])), want[name], rtol=1e-4, atol=1e-5, msg=name
            )
        # stacked with another network on other rows, the first P networks' part (keep_rows)
        mine, theirs = dict(net.named_parameters()), dict(other.named_parameters())
        w2 = {n: np.concatenate([mine[n].detach().numpy(), theirs[n].detach().numpy()]) for n in names}
        x2 = np.concatenate([x.numpy(), _random_obs(layout, P, N, seed=7).numpy()])
        q2, _, cache2 = net._forward_numpy(x2, keep=True, w=w2, keep_rows=P)
        np.testing.assert_allclose(q2[:P], q_np, rtol=1e-6, atol=1e-6)
        out = {n: np.full(tuple(p.shape), np.nan, np.float32) for n, p in net.named_parameters()}
        got2 = net.backward_numpy(cache2, g_q.numpy(), out=out)
        for name in names:
            assert got2[name] is out[name], name
            np.testing.assert_allclose(out[name], got[name], rtol=1e-5, atol=1e-6, err_msg=name)
