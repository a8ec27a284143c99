"""The per-row core of the knowledge attention network, compiled (numba).

A round of :class:`rl.networks.KnowledgeAttentionNet` attends, for every row (one predator's
observation) and head, over the row's few entity tokens: scores = the head's query through
``Wk`` against each token, a masked softmax, and the attention-weighted token embedding. In
numpy these are stacked matmuls of thousands of (2 x 32) x (32 x 4) matrices, which numpy's
batched matmul runs at a few GFLOP/s (its per-matrix overhead dominates at this size); written
as one loop over rows they are a few vector operations per row, with no temporaries. The
backward pass of the same core (the softmax's and both products') is the second kernel.

The kernels compute the same function as the numpy path (``USE_JIT = False``), to float
tolerance: the dot products sum in another order (``fastmath`` reassociation lets them run as
SIMD lanes; it never assumes finite values, so the -inf of masked scores keeps its meaning).
``tests/rl/test_tokens.py`` compares both paths and autograd. The compiled code is cached on
disk (numba's ``cache=True``), so only a fresh machine's first process compiles it (~1 s).
"""

from __future__ import annotations

import numpy as np

#: Run the attention core compiled (numba) rather than as numpy's stacked matmuls.
USE_JIT = True
_KERNELS: dict = {}

# reassociate and contract (FMA) only: no "nnan"/"ninf", masked scores are -inf
_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


def kernels() -> dict:
    """``attend`` and ``attend_backward``, compiled on first use."""
    if not _KERNELS:
        import numba

        jit = numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)

        @jit
        def attend(qk, tokens, absent, attn, u):  # pragma: no cover - compiled
            # qk (M, H, d): each row's and head's scaled query through Wk; tokens (M, E, d); absent
            # (M, E) bool -> attn (M, H, E) the softmax over the present tokens, u (M, H, d) = attn @ tokens
            M, H, d = qk.shape
            E = tokens.shape[1]
            s = np.empty(E, np.float32)
            for m in range(M):
                for h in range(H):
                    best = np.float32(-np.inf)
                    for e in range(E):
                        if absent[m, e]:
                            continue
                        acc = np.float32(0.0)
                        for k in range(d):
                            acc += qk[m, h, k] * tokens[m, e, k]
                        s[e] = acc
                        if acc > best:
                            best = acc
                    total = np.float32(0.0)
                    for e in range(E):
                        if absent[m, e]:
                            s[e] = 0.0
                        else:
                            s[e] = np.exp(s[e] - best)
                            total += s[e]
                    inv = np.float32(1.0) / total
                    for k in range(d):
                        u[m, h, k] = 0.0
                    for e in range(E):
                        a = s[e] * inv
                        attn[m, h, e] = a
                        if a != 0.0:
                            for k in range(d):
                                u[m, h, k] += a * tokens[m, e, k]

        @jit
        def attend_backward(g_u, attn, tokens, qk, g_qk, g_tokens):  # pragma: no cover - compiled
            # the gradient of the loss through u = softmax(scores) @ tokens and scores = qk . tokens,
            # given g_u (M, H, d): g_qk (M, H, d) written, the tokens' gradient added into g_tokens (M, E, d)
            M, H, d = qk.shape
            E = tokens.shape[1]
            ga = np.empty(E, np.float32)
            for m in range(M):
                for h in range(H):
                    dot = np.float32(0.0)
                    for e in range(E):
                        acc = np.float32(0.0)
                        for k in range(d):
                            acc += g_u[m, h, k] * tokens[m, e, k]
                        ga[e] = acc
                        dot += acc * attn[m, h, e]
                    for k in range(d):
                        g_qk[m, h, k] = 0.0
                    for e in range(E):
                        a = attn[m, h, e]
                        gs = a * (ga[e] - dot)  # the softmax's backward; 0 where masked (a = 0)
                        for k in range(d):
                            g_qk[m, h, k] += gs * tokens[m, e, k]
                            g_tokens[m, e, k] += a * g_u[m, h, k] + gs * qk[m, h, k]

        _KERNELS.update(attend=attend, attend_backward=attend_backward)
    return _KERNELS
