"""The per-row core of the knowledge attention network, compiled (numba).

A round of :class:`rl.networks.KnowledgeAttentionNet` attends, for every row (one predator's
observation) and head, over the row's few entity tokens: scores = the head's query through
``Wk`` against each token, a masked softmax, and the attention-weighted token embedding. The
training update (:meth:`~rl.networks.KnowledgeAttentionNet._forward_coef`) never forms the
tokens: a token's embedding is a combination of the K = 24 class weight rows (per ontology
class, its embedding and its 3 feature rows) with coefficients 1 and the token's features, so
the dense products are a few batched matmuls on the weight side and the rows' side, and
``attend`` only works on 24-vectors per row and head: the scores, the masked softmax and the
attention-weighted coefficients; ``attend_backward`` is its backward. Their rows are the last
axis and every loop over rows is innermost, so they run as SIMD lanes (every row has the same
tokens). ``embed_self`` (and its backward) is the self token's embedding, the first query;
``residual_norm`` (and its backward) the residual and layer norm; ``forward_rows`` the whole
network on a few rows (acting), one row at a time.

The kernels compute the same function as the numpy path (``USE_JIT = False``), to float
tolerance: sums run in another order (``fastmath`` reassociation lets them run as SIMD lanes;
it never assumes finite values, so the -inf of masked scores keeps its meaning).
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
    """The kernels by name (module docstring), compiled on first use."""
    if not _KERNELS:
        import numba

        jit = numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
        inline = numba.njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")

        @inline
        def token_values(xt, p, gather, const, presence, v, absent):  # pragma: no cover - compiled
            # agent p's token features of every row, v (E, F, N): v[e, f, n] = const[e, f] + xt[p, gather[e, f], n]
            # (gather >= D: the constant alone); absent (E, N): the token's presence field is <= 0.5
            D, N = xt.shape[1], xt.shape[2]
            E, F = gather.shape
            for e in range(E):
                for f in range(F):
                    g = gather[e, f]
                    c = const[e, f]
                    if g < D:
                        for n in range(N):
                            v[e, f, n] = c + xt[p, g, n]
                    else:
                        for n in range(N):
                            v[e, f, n] = c
                pe = presence[e]
                for n in range(N):
                    absent[e, n] = pe >= 0 and xt[p, pe, n] <= 0.5

        @jit
        def embed_self(x, gather, const, types, presence, tw, temb, h):  # pragma: no cover - compiled
            # the first (self) token's embedding of every row, h (P, N, d): temb[p, t] + sum_f v_f tw[p, t, f]
            P, N, D = x.shape
            F = gather.shape[1]
            d = h.shape[2]
            t = types[0]
            for p in range(P):
                for n in range(N):
                    for k in range(d):
                        h[p, n, k] = temb[p, t, k]
                    for f in range(F):
                        g = gather[0, f]
                        v = const[0, f] + (x[p, n, g] if g < D else np.float32(0.0))
                        if v != 0.0:
                            for k in range(d):
                                h[p, n, k] += v * tw[p, t, f, k]

        @jit
        def embed_self_backward(x, gather, const, types, g_h, g_tw, g_temb):  # pragma: no cover - compiled
            # embed_self's parameter gradients given g_h (P, N, d), added into g_tw (P, T, F, d), g_temb (P, T, d)
            P, N, D = x.shape
            F = gather.shape[1]
            d = g_h.shape[2]
            t = types[0]
            for p in range(P):
                for n in range(N):
                    for k in range(d):
                        g_temb[p, t, k] += g_h[p, n, k]
                    for f in range(F):
                        g = gather[0, f]
                        v = const[0, f] + (x[p, n, g] if g < D else np.float32(0.0))
                        if v != 0.0:
                            for k in range(d):
                                g_tw[p, t, f, k] += v * g_h[p, n, k]

        @jit
        def attend(xt, gather, const, types, presence, coef, attn, beta):  # pragma: no cover - compiled
            # one attention round of every row in the coordinates of the class weights: token e's embedding
            # is sum_j c_e[j] wt[j] over the K = T * (F + 1) rows of wt (per class t: temb[t], tw[t, 0..F-1])
            # with c_e = 1 at t_e's first slot and v[e, f] at its next F, 0 elsewhere. xt (P, D, N) the
            # observations transposed; coef (P, H, K, N): each row's and head's scaled query through Wk against
            # every wt row, so head h's score of token e is c_e . coef[h] -> attn (P, H, E, N) the softmax over
            # the present tokens, beta (P, H, K, N) = sum_e attn[e] c_e (the attention-weighted token
            # embedding is beta[h] @ wt). Rows are the last axis: every row has the same tokens, so the
            # loops over them run as SIMD lanes.
            P, D, N = xt.shape
            H = coef.shape[1]
            E, F = gather.shape
            S = F + 1
            v = np.empty((E, F, N), np.float32)
            absent = np.empty((E, N), np.bool_)
            s = np.empty((E, N), np.float32)
            best = np.empty(N, np.float32)
            total = np.empty(N, np.float32)
            for p in range(P):
                token_values(xt, p, gather, const, presence, v, absent)
                for h in range(H):
                    for n in range(N):
                        best[n] = -np.inf
                        total[n] = 0.0
                    for e in range(E):  # every loop over n innermost: the SIMD lanes
                        b = types[e] * S
                        for n in range(N):
                            s[e, n] = coef[p, h, b, n]
                        for f in range(F):
                            for n in range(N):
                                s[e, n] += v[e, f, n] * coef[p, h, b + 1 + f, n]
                        for n in range(N):
                            if absent[e, n]:
                                s[e, n] = -np.inf
                            best[n] = max(best[n], s[e, n])
                    for e in range(E):
                        for n in range(N):
                            if absent[e, n]:
                                s[e, n] = 0.0
                            else:
                                s[e, n] = np.exp(s[e, n] - best[n])
                                total[n] += s[e, n]
                    for n in range(N):
                        total[n] = np.float32(1.0) / total[n]
                    beta[p, h] = 0.0
                    for e in range(E):
                        b = types[e] * S
                        for n in range(N):
                            a = s[e, n] * total[n]
                            attn[p, h, e, n] = a
                            beta[p, h, b, n] += a
                        for f in range(F):
                            for n in range(N):
                                beta[p, h, b + 1 + f, n] += attn[p, h, e, n] * v[e, f, n]

        @jit
        def attend_backward(xt, gather, const, types, presence, attn, g_beta, g_coef):  # pragma: no cover - compiled
            # attend's backward: g_coef (P, H, K, N) written, given g_beta (P, H, K, N) (the features v carry
            # no gradient: they are the observation); a masked token has attn 0 and so no gradient
            P, D, N = xt.shape
            H = g_beta.shape[1]
            E, F = gather.shape
            S = F + 1
            v = np.empty((E, F, N), np.float32)
            absent = np.empty((E, N), np.bool_)
            ga = np.empty((E, N), np.float32)
            dot = np.empty(N, np.float32)
            gs = np.empty(N, np.float32)
            for p in range(P):
                token_values(xt, p, gather, const, presence, v, absent)
                for h in range(H):
                    for n in range(N):
                        dot[n] = 0.0
                    for e in range(E):  # every loop over n innermost: the SIMD lanes
                        b = types[e] * S
                        for n in range(N):
                            ga[e, n] = g_beta[p, h, b, n]
                        for f in range(F):
                            for n in range(N):
                                ga[e, n] += v[e, f, n] * g_beta[p, h, b + 1 + f, n]
                        for n in range(N):
                            dot[n] += ga[e, n] * attn[p, h, e, n]
                    g_coef[p, h] = 0.0
                    for e in range(E):
                        b = types[e] * S
                        for n in range(N):
                            gs[n] = attn[p, h, e, n] * (ga[e, n] - dot[n])  # the softmax's backward
                            g_coef[p, h, b, n] += gs[n]
                        for f in range(F):
                            for n in range(N):
                                g_coef[p, h, b + 1 + f, n] += gs[n] * v[e, f, n]

        @jit
        def forward_rows(
            x, gather, const, types, presence, tw, temb, rounds, hw0, hb0, hw1, hb1, H, q_out, attn_out
        ):  # pragma: no cover
            # the whole network on a few rows (acting): KnowledgeAttentionNet.reference_forward, one row at
            # a time, every product a loop (at a few rows numpy's per-call cost is all of the time).
            # x (P, N, D); rounds: per round (wq, wk, wv, wo, bo) stacked over P; q_out (P, N, A), attn_out (P, N, H, E)
            P, N, D = x.shape
            E, F = gather.shape
            d = tw.shape[3]
            dh = d // H
            hidden = hw0.shape[2]
            A = hw1.shape[2]
            scale = np.float32(1.0 / np.sqrt(dh))
            emb = np.empty((E, d), np.float32)
            absent = np.empty(E, np.bool_)
            h = np.empty(d, np.float32)
            q = np.empty(d, np.float32)
            qk = np.empty(d, np.float32)
            u = np.empty(d, np.float32)
            ctx = np.empty(d, np.float32)
            z = np.empty(d, np.float32)
            z1 = np.empty(hidden, np.float32)
            s = np.empty(E, np.float32)
            for p in range(P):
                for n in range(N):
                    for e in range(E):
                        t = types[e]
                        for k in range(d):
                            emb[e, k] = temb[p, t, k]
                        for f in range(F):
                            g = gather[e, f]
                            v = const[e, f] + (x[p, n, g] if g < D else np.float32(0.0))
                            if v != 0.0:
                                for k in range(d):
                                    emb[e, k] += v * tw[p, t, f, k]
                        absent[e] = presence[e] >= 0 and x[p, n, presence[e]] <= 0.5
                    for k in range(d):
                        h[k] = emb[0, k]
                    for wq, wk, wv, wo, bo in rounds:
                        for j in range(d):
                            acc = np.float32(0.0)
                            for k in range(d):
                                acc += h[k] * wq[p, k, j]
                            q[j] = acc
                        for hh in range(H):
                            # the head's query through Wk: qk[j] = sum over the head's coordinates k of q[k] wk[j, k]
                            for j in range(d):
                                acc = np.float32(0.0)
                                for k in range(hh * dh, (hh + 1) * dh):
                                    acc += q[k] * wk[p, j, k]
                                qk[j] = acc * scale
                            best = np.float32(-np.inf)
                            for e in range(E):
                                if absent[e]:
                                    continue
                                acc = np.float32(0.0)
                                for k in range(d):
                                    acc += qk[k] * emb[e, k]
                                s[e] = acc
                                if acc > best:
                                    best = acc
                            total = np.float32(0.0)
                            for e in range(E):
                                s[e] = np.float32(0.0) if absent[e] else np.exp(s[e] - best)
                                total += s[e]
                            for k in range(d):
                                u[k] = 0.0
                            for e in range(E):
                                a = s[e] / total
                                attn_out[p, n, hh, e] = a
                                for k in range(d):
                                    u[k] += a * emb[e, k]
                            for j in range(hh * dh, (hh + 1) * dh):  # the head's block of u Wv
                                acc = np.float32(0.0)
                                for k in range(d):
                                    acc += u[k] * wv[p, k, j]
                                ctx[j] = acc
                        mean = np.float32(0.0)
                        for j in range(d):
                            acc = h[j] + bo[p, 0, j]
                            for k in range(d):
                                acc += ctx[k] * wo[p, k, j]
                            z[j] = acc
                            mean += acc
                        mean /= d
                        var = np.float32(0.0)
                        for j in range(d):
                            z[j] -= mean
                            var += z[j] * z[j]
                        rstd = np.float32(1.0) / np.sqrt(var / d + np.float32(1e-5))
                        for j in range(d):
                            h[j] = z[j] * rstd
                    for j in range(hidden):
                        acc = hb0[p, 0, j]
                        for k in range(d):
                            acc += h[k] * hw0[p, k, j]
                        z1[j] = max(acc, np.float32(0.0))
                    for a_ in range(A):
                        acc = hb1[p, 0, a_]
                        for k in range(hidden):
                            acc += z1[k] * hw1[p, k, a_]
                        q_out[p, n, a_] = acc

        @jit
        def residual_norm(h, zz, bo, out, rstd_out):  # pragma: no cover - compiled
            # out = LayerNorm(h + zz + bo) (no affine, eps 1e-5) per row; h, zz, out (P, N, d), bo (P, 1, d);
            # rstd_out (P, N, 1) the rows' 1 / std, which the backward needs
            P, N, d = h.shape
            z = np.empty(d, np.float32)
            for p in range(P):
                for n in range(N):
                    mean = np.float32(0.0)
                    for k in range(d):
                        v = h[p, n, k] + zz[p, n, k] + bo[p, 0, k]
                        z[k] = v
                        mean += v
                    mean /= d
                    var = np.float32(0.0)
                    for k in range(d):
                        z[k] -= mean
                        var += z[k] * z[k]
                    r = np.float32(1.0) / np.sqrt(var / d + np.float32(1e-5))
                    rstd_out[p, n, 0] = r
                    for k in range(d):
                        out[p, n, k] = z[k] * r

        @jit
        def residual_norm_backward(g_y, y, rstd, g_z):  # pragma: no cover - compiled
            # the layer norm's backward: g_z = rstd * (g_y - mean(g_y) - y * mean(g_y * y)), per row
            P, N, d = y.shape
            for p in range(P):
                for n in range(N):
                    mg = np.float32(0.0)
                    mgy = np.float32(0.0)
                    for k in range(d):
                        mg += g_y[p, n, k]
                        mgy += g_y[p, n, k] * y[p, n, k]
                    mg /= d
                    mgy /= d
                    r = rstd[p, n, 0]
                    for k in range(d):
                        g_z[p, n, k] = r * (g_y[p, n, k] - mg - y[p, n, k] * mgy)

        _KERNELS.update(
            attend=attend,
            attend_backward=attend_backward,
            embed_self=embed_self,
            embed_self_backward=embed_self_backward,
            forward_rows=forward_rows,
            residual_norm=residual_norm,
            residual_norm_backward=residual_norm_backward,
        )
    return _KERNELS
