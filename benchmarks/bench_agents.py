"""Agent speed: one training round of 3 predators, stacked IndependentDQN vs a plain per-agent loop.

    python benchmarks/bench_agents.py [--seconds 2] [--repeats 5] [--no-busy]

A round is what the training loop does per environment step: act on one (1, 3, D) observation
(epsilon-greedy over legal actions) and one gradient update of every predator on a batch of 64
(masked-max DQN target, Huber loss, per-predator gradient clipping at 10, Adam, target sync
every 1000 updates). Ours runs the 3 predators as one stacked network
(:class:`rl.agents.IndependentDQN`); the baseline is the plain way: three ``nn.Sequential``
MLPs, three target networks and three ``torch.optim.Adam`` — the same sizes (D -> 64 -> 64 -> 5),
the same optimizer settings and the same work, looped over agents (:class:`PlainLoopDQN`; a
test checks that it computes the same parameters as ours). The knowledge attention network's
round is timed beside them, and against the stacked MLP on the same observations — the paper's
task and the same task with every token kind (prey neighbour cells and salient cells) — once
with the other core idle and once with it busy (a spinning process the script starts; ``--no-busy``
skips it). One thread (``torch.set_num_threads(1)``), everything measured in the same run; each
figure is the median over ``--repeats`` timed blocks of ``--seconds`` each, the blocks of all
agents interleaved. The plain loop is also timed with ``Adam(fused=True)``, the
fastest stock optimizer setting, so the comparison does not rest on a slow default.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from torch.nn import functional as F  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rl.agents import ADAM_EPS, IndependentDQN  # noqa: E402
from rl.tokens import TokenLayout  # noqa: E402

P, Q, A, BATCH, HIDDEN = 3, 1, 5, 64, (64, 64)
D = 2 + 3 * Q + 2 * (P - 1)
N_SALIENT = 2
NEIGHBOURS = ((-1, 0), (0, -1), (0, 1), (1, 0))  # the paper's 4-neighbourhood (the ontology's order)


class PlainLoopDQN:
    """The baseline: P separate ``nn.Sequential`` DQNs, each with its own target and Adam, looped.

    Same maths as :class:`rl.agents.IndependentDQN` with the MLP (masked-max target, Huber,
    importance weights, per-agent ``clip_grad_norm_``, target sync every ``target_update``).
    ``from_stacked`` copies the initial weights of a stacked agent, for equivalence tests.
    """

    def __init__(
        self,
        n_agents,
        obs_dim,
        n_actions,
        hidden=HIDDEN,
        lr=6.25e-5,
        grad_clip=10.0,
        target_update=1000,
        seed=0,
        fused=None,
    ):
        torch.manual_seed(seed)
        self.n_agents, self.grad_clip, self.target_update = n_agents, grad_clip, target_update
        sizes = (obs_dim, *hidden, n_actions)
        self.nets, self.targets, self.opts = [], [], []
        for _ in range(n_agents):
            layers = []
            for i, (fi, fo) in enumerate(zip(sizes[:-1], sizes[1:])):
                layers.append(nn.Linear(fi, fo))
                if i < len(sizes) - 2:
                    layers.append(nn.ReLU())
            net = nn.Sequential(*layers)
            target = nn.Sequential(
                *[type(m)(m.in_features, m.out_features) if isinstance(m, nn.Linear) else nn.ReLU() for m in layers]
            )
            target.load_state_dict(net.state_dict())
            self.nets.append(net)
            self.targets.append(target)
            self.opts.append(torch.optim.Adam(net.parameters(), lr=lr, eps=ADAM_EPS, fused=fused))
        self.updates = 0

    @classmethod
    def from_stacked(cls, agent: IndependentDQN, **kw):
        plain = cls(
            agent.n_agents,
            agent.obs_dim,
            agent.n_actions,
            hidden=agent.hidden,
            lr=agent.lr,
            grad_clip=agent.grad_clip,
            target_update=agent.target_update,
            **kw,
        )
        sd = agent.online.state_dict()
        with torch.no_grad():
            for i, (net, target) in enumerate(zip(plain.nets, plain.targets)):
                linears = [m for m in net if isinstance(m, nn.Linear)]
                for l, lin in enumerate(linears):
                    lin.weight.copy_(sd[f"weight{l}"][i].T)
                    lin.bias.copy_(sd[f"bias{l}"][i, 0])
                target.load_state_dict(net.state_dict())
        return plain

    def act(self, obs, mask, epsilon, rng):
        B = obs.shape[0]
        actions = np.empty((B, self.n_agents), dtype=np.int64)
        for i, net in enumerate(self.nets):
            with torch.no_grad():
                q = net(torch.from_numpy(np.ascontiguousarray(obs[:, i]))).numpy()
            greedy = np.where(mask[:, i], q, -np.inf).argmax(-1)
            explore = rng.random(B) < epsilon
            u = np.where(mask[:, i], rng.random(q.shape), -1.0).argmax(-1)
            actions[:, i] = np.where(explore, u, greedy)
        return actions

    def update(self, batch):
        losses = []
        for i, (net, target, opt) in enumerate(zip(self.nets, self.targets, self.opts)):
            obs = torch.from_numpy(batch["obs"][i])
            action = torch.from_numpy(batch["action"][i])
            reward = torch.from_numpy(batch["reward"][i])
            next_obs = torch.from_numpy(batch["next_obs"][i])
            discount = torch.from_numpy(batch["discount"][i])
            next_mask = torch.from_numpy(batch["next_mask"][i])
            weight = torch.from_numpy(batch["weight"][i])
            with torch.no_grad():
                nq = target(next_obs).masked_fill(~next_mask, float("-inf")).amax(-1)
                nq = torch.where(next_mask.any(-1), nq, torch.zeros(()))
                y = reward + discount * nq
            q = net(obs).gather(1, action[:, None]).squeeze(1)
            loss = (F.smooth_l1_loss(q, y, reduction="none") * weight).mean()
            opt.zero_grad()
            loss.backward()
            if self.grad_clip:
                nn.utils.clip_grad_norm_(net.parameters(), self.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))
        self.updates += 1
        if self.updates % self.target_update == 0:
            for net, target in zip(self.nets, self.targets):
                target.load_state_dict(net.state_dict())
        return {"loss": float(np.mean(losses))}


def make_batches(n, seed=0, p=P, d=D, a=A, b=BATCH):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        next_mask = rng.random((p, b, a)) < 0.7
        next_mask[..., a - 1] = True  # "stay" is always legal
        out.append(
            dict(
                obs=rng.random((p, b, d), dtype=np.float32),
                action=rng.integers(0, a, (p, b)),
                reward=-rng.random((p, b), dtype=np.float32),
                next_obs=rng.random((p, b, d), dtype=np.float32),
                discount=np.where(rng.random((p, b)) < 0.05, 0.0, 0.95).astype(np.float32),
                next_mask=next_mask,
                weight=np.ones((p, b), np.float32),
                index=np.tile(np.arange(b), (p, 1)),
            )
        )
    return out


def _round_timer(agent, batches, obs, masks, rng):
    def run(n):
        k = len(batches)
        for r in range(n):
            agent.act(obs[r % k], masks[r % k], 0.1, rng)
            agent.update(batches[r % k])

    return run


def _calibrate(run, seconds):
    """Warm up, then the number of rounds that lasts about `seconds`."""
    run(20)
    n = 20
    while True:
        t0 = time.perf_counter()
        run(n)
        dt = time.perf_counter() - t0
        if dt >= seconds / 4:
            return max(1, int(n * seconds / dt))
        n *= 2


def _ms_per_round(runs: dict, seconds, repeats) -> dict:
    """Median ms per round of each runner; the timed blocks of all runners are interleaved, so a
    change in machine load during the run affects all of them alike."""
    ns = {name: _calibrate(run, seconds) for name, run in runs.items()}
    times = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            t0 = time.perf_counter()
            run(ns[name])
            times[name].append((time.perf_counter() - t0) / ns[name] * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def _measure(args):
    """ms / round of every runner, in one interleaved measurement (see `_ms_per_round`)."""
    batches = make_batches(16)
    rng = np.random.default_rng(1)
    obs = [rng.random((1, P, D), dtype=np.float32) for _ in range(16)]
    masks = [np.ones((1, P, A), bool) for _ in range(16)]
    layout = TokenLayout.for_task(P, Q)
    # the same task with every token kind: prey neighbour cells (4-neighbourhood on 10x10) and salient cells
    layout_nb = TokenLayout.for_task(
        P, Q, n_salient=N_SALIENT, prey_neighbours=True, shape=10, neighbour_offsets=NEIGHBOURS
    )
    Dn = layout_nb.obs_dim
    batches_nb = make_batches(16, d=Dn)
    obs_nb = [rng.random((1, P, Dn), dtype=np.float32) for _ in range(16)]
    agents = {
        "ours": (IndependentDQN(P, D, A, hidden=HIDDEN, seed=0), batches, obs),
        "plain": (PlainLoopDQN(P, D, A, hidden=HIDDEN, seed=0), batches, obs),
        "plain_fused": (PlainLoopDQN(P, D, A, hidden=HIDDEN, seed=0, fused=True), batches, obs),
        "attention": (
            IndependentDQN(P, D, A, network="attention", layout=layout, hidden=HIDDEN, seed=0),
            batches,
            obs,
        ),
        "mlp_nb": (IndependentDQN(P, Dn, A, hidden=HIDDEN, seed=0), batches_nb, obs_nb),
        "attention_nb": (
            IndependentDQN(P, Dn, A, network="attention", layout=layout_nb, hidden=HIDDEN, seed=0),
            batches_nb,
            obs_nb,
        ),
    }
    ms = _ms_per_round(
        {name: _round_timer(agent, b, o, masks, np.random.default_rng(2)) for name, (agent, b, o) in agents.items()},
        args.seconds,
        args.repeats,
    )
    return ms, layout, layout_nb


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="seconds per timed block")
    ap.add_argument("--repeats", type=int, default=5, help="timed blocks per measurement (median)")
    ap.add_argument("--no-busy", action="store_true", help="skip the measurement with the other core busy")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    runs = {}
    for load in ("idle", "busy") if not args.no_busy else ("idle",):
        spin = None
        if load == "busy":  # a spinning process on the other core, as when the recorder or a guide works
            spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            runs[load] = _measure(args)
        finally:
            if spin is not None:
                spin.terminate()
                spin.wait()
    ms, layout, layout_nb = runs["idle"]
    ratio = ms["plain"] / ms["ours"]
    print(
        f"One training round, {P} predators (act on (1,{P},{D}) + one update each on a batch of {BATCH}, "
        f"MLP {D}-{HIDDEN[0]}-{HIDDEN[1]}-{A}), 1 thread, torch {torch.__version__}; median of {args.repeats} "
        f"interleaved blocks of {args.seconds:g} s; other core idle\n"
    )
    print("| ours | ms / round | plain loop | plain ms / round | plain / ours |")
    print("|---|---:|---|---:|---:|")
    print(
        f"| IndependentDQN (stacked MLP) | {ms['ours']:.3f} | 3 x nn.Sequential + Adam | {ms['plain']:.3f} "
        f"| {ratio:.2f}x |"
    )
    print(
        f"| IndependentDQN (stacked MLP) | {ms['ours']:.3f} | 3 x nn.Sequential + Adam(fused=True) "
        f"| {ms['plain_fused']:.3f} | {ms['plain_fused'] / ms['ours']:.2f}x |"
    )
    print(
        f"| IndependentDQN (knowledge attention, d_model 32, 2 heads, {layout.n_entities} entities) "
        f"| {ms['attention']:.3f} | 3 x nn.Sequential + Adam (MLP) | {ms['plain']:.3f} "
        f"| {ms['plain'] / ms['attention']:.2f}x |"
    )
    print(
        "\nKnowledge attention vs the stacked MLP on the same observations (budget: attention / MLP <= 1.5); "
        f"'+ neighbours, salient' = prey_neighbours (4 neighbour cells + the free one per prey) and "
        f"{N_SALIENT} salient-cell slots, {layout_nb.n_entities} entities, D = {layout_nb.obs_dim}\n"
    )
    print("| other core | task | MLP ms / round | attention ms / round | attention / MLP |")
    print("|---|---|---:|---:|---:|")
    for load, (m, lay, lay_nb) in runs.items():
        for task, mlp, att in (
            (f"{P} predators, {Q} prey ({lay.n_entities} entities)", "ours", "attention"),
            (f"+ neighbours, salient ({lay_nb.n_entities} entities)", "mlp_nb", "attention_nb"),
        ):
            print(f"| {load} | {task} | {m[mlp]:.3f} | {m[att]:.3f} | {m[att] / m[mlp]:.2f}x |")
    return {k: ms[k] for k in ("ours", "plain", "plain_fused", "attention")}


if __name__ == "__main__":
    main()
