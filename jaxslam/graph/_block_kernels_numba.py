"""The numba kernels of :mod:`._block_kernels` (imported only when ``numba`` is installed).

Module-level functions, so that numba's on-disk cache (``cache=True``) finds them again in a new
process: kernels defined in a closure, calling one another, were recompiled in every process.
"""

import numba
import numpy as np

jit = numba.njit(cache=True, error_model="numpy", nogil=True)


@jit
def scatter(diag, off, order, pair_slot, pair_flip, num_slots):
    """``W (num_slots, 3, 3, B)`` from ``diag (B, N, 3, 3)`` and ``off (B, P, 3, 3)``:
    diagonal blocks in elimination order, off-diagonal blocks at their lower slot (the
    transpose where the permuted pair is upper), fill slots zero."""
    B, N = diag.shape[0], diag.shape[1]
    W = np.zeros((num_slots, 3, 3, B))
    for k in range(N):
        n = order[k]
        for r in range(3):
            for c in range(3):
                for b in range(B):
                    W[k, r, c, b] = diag[b, n, r, c]
    for p in range(off.shape[1]):
        s = pair_slot[p]
        for r in range(3):
            for c in range(3):
                for b in range(B):
                    W[s, r, c, b] = off[b, p, c, r] if pair_flip[p] else off[b, p, r, c]
    return W


@jit
def sub_abt(W, t, sa, sb):
    """``W[t] -= W[sa] W[sb]ᵀ`` for every batch member (a Schur update of the factor)."""
    for r in range(3):
        for c in range(3):
            for b in range(W.shape[3]):
                W[t, r, c, b] -= (
                    W[sa, r, 0, b] * W[sb, c, 0, b]
                    + W[sa, r, 1, b] * W[sb, c, 1, b]
                    + W[sa, r, 2, b] * W[sb, c, 2, b]
                )


@jit
def pivot(t00, t10, t11, t20, t21, t22):
    """``L⁻¹`` of the Cholesky factor of one SPD 3x3 block (its lower triangle ``t``): ``(ok,
    m00, m10, m11, m20, m21, m22)``; ``ok`` is whether every pivot was positive and finite (a
    failed block gets finite garbage)."""
    g0 = t00 > 0.0 and np.isfinite(t00)
    l00 = np.sqrt(t00 if g0 else 1.0)
    l10 = t10 / l00
    l20 = t20 / l00
    d1 = t11 - l10 * l10
    g1 = d1 > 0.0 and np.isfinite(d1)
    l11 = np.sqrt(d1 if g1 else 1.0)
    l21 = (t21 - l20 * l10) / l11
    d2 = t22 - l20 * l20 - l21 * l21
    g2 = d2 > 0.0 and np.isfinite(d2)
    l22 = np.sqrt(d2 if g2 else 1.0)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 / l11
    m21 = -l21 * m11 / l22
    m20 = -(l20 * m00 + l21 * m10) / l22
    return (g0 and g1 and g2), m00, m10, m11, m20, m21, m22


@jit
def factor(W, cols, lptr, offs, orow, ocol, optr, ua, ub, ut, uptr):
    """In place: ``W`` becomes the factor storage; returns ``ok (B,)`` (every pivot
    positive and finite)."""
    B = W.shape[3]
    ok = np.ones(B, np.bool_)
    for lv in range(lptr.shape[0] - 1):
        for q in range(lptr[lv], lptr[lv + 1]):  # 3x3 pivots: L_kk⁻¹
            k = cols[q]
            for b in range(B):
                good, m00, m10, m11, m20, m21, m22 = pivot(
                    W[k, 0, 0, b], W[k, 1, 0, b], W[k, 1, 1, b],
                    W[k, 2, 0, b], W[k, 2, 1, b], W[k, 2, 2, b],
                )  # fmt: skip
                if not good:
                    ok[b] = False
                W[k, 0, 0, b], W[k, 0, 1, b], W[k, 0, 2, b] = m00, 0.0, 0.0
                W[k, 1, 0, b], W[k, 1, 1, b], W[k, 1, 2, b] = m10, m11, 0.0
                W[k, 2, 0, b], W[k, 2, 1, b], W[k, 2, 2, b] = m20, m21, m22
        for q in range(optr[lv], optr[lv + 1]):  # L_ik = H_ik L_kk⁻ᵀ; H_ii -= L_ik L_ikᵀ
            s, k, i = offs[q], ocol[q], orow[q]
            for r in range(3):
                for b in range(B):
                    h0, h1, h2 = W[s, r, 0, b], W[s, r, 1, b], W[s, r, 2, b]
                    W[s, r, 0, b] = h0 * W[k, 0, 0, b]
                    W[s, r, 1, b] = h0 * W[k, 1, 0, b] + h1 * W[k, 1, 1, b]
                    W[s, r, 2, b] = h0 * W[k, 2, 0, b] + h1 * W[k, 2, 1, b] + h2 * W[k, 2, 2, b]
            sub_abt(W, i, s, s)
        for q in range(uptr[lv], uptr[lv + 1]):  # H_ab -= L_ak L_bkᵀ (fill included)
            sub_abt(W, ut[q], ua[q], ub[q])
    return ok


@jit
def solve(W, rhs, order, cols, lptr, offs, orow, ocol, optr):
    """``x (B, N, 3)`` with ``H x = rhs`` from the factor storage (``L y = P b``, then
    ``Lᵀ (P x) = y``)."""
    B, N = rhs.shape[0], rhs.shape[1]
    y = np.empty((N, 3, B))
    for k in range(N):
        for r in range(3):
            for b in range(B):
                y[k, r, b] = rhs[b, order[k], r]
    nlev = lptr.shape[0] - 1
    for lv in range(nlev):
        for q in range(lptr[lv], lptr[lv + 1]):
            k = cols[q]
            for b in range(B):
                y0, y1, y2 = y[k, 0, b], y[k, 1, b], y[k, 2, b]
                y[k, 0, b] = W[k, 0, 0, b] * y0
                y[k, 1, b] = W[k, 1, 0, b] * y0 + W[k, 1, 1, b] * y1
                y[k, 2, b] = W[k, 2, 0, b] * y0 + W[k, 2, 1, b] * y1 + W[k, 2, 2, b] * y2
        for q in range(optr[lv], optr[lv + 1]):
            s, k, i = offs[q], ocol[q], orow[q]
            for r in range(3):
                for b in range(B):
                    y[i, r, b] -= (
                        W[s, r, 0, b] * y[k, 0, b]
                        + W[s, r, 1, b] * y[k, 1, b]
                        + W[s, r, 2, b] * y[k, 2, b]
                    )
    for lv in range(nlev - 1, -1, -1):
        for q in range(optr[lv], optr[lv + 1]):
            s, k, i = offs[q], ocol[q], orow[q]
            for c in range(3):
                for b in range(B):
                    y[k, c, b] -= (
                        W[s, 0, c, b] * y[i, 0, b]
                        + W[s, 1, c, b] * y[i, 1, b]
                        + W[s, 2, c, b] * y[i, 2, b]
                    )
        for q in range(lptr[lv], lptr[lv + 1]):
            k = cols[q]
            for b in range(B):
                s0, s1, s2 = y[k, 0, b], y[k, 1, b], y[k, 2, b]
                y[k, 0, b] = W[k, 0, 0, b] * s0 + W[k, 1, 0, b] * s1 + W[k, 2, 0, b] * s2
                y[k, 1, b] = W[k, 1, 1, b] * s1 + W[k, 2, 1, b] * s2
                y[k, 2, b] = W[k, 2, 2, b] * s2
    x = np.empty((B, N, 3))
    for k in range(N):
        for r in range(3):
            for b in range(B):
                x[b, order[k], r] = y[k, r, b]
    return x


@jit
def residual(diag, off, rows, cols, x, rhs):
    """Per member: ``‖H x − b‖₂`` and the normwise backward-error denominator
    ``‖H‖₁ ‖x‖₁ + ‖b‖₁`` (``‖H‖₁`` the largest column sum of ``|H|``)."""
    B, N, P = diag.shape[0], diag.shape[1], off.shape[1]
    rn = np.empty(B)
    denom = np.empty(B)
    for b in range(B):
        res = np.empty((N, 3))
        cs = np.zeros((N, 3))
        for n in range(N):
            for r in range(3):
                acc = -rhs[b, n, r]
                for c in range(3):
                    acc += diag[b, n, r, c] * x[b, n, c]
                    cs[n, c] += abs(diag[b, n, r, c])
                res[n, r] = acc
        for p in range(P):
            i, j = rows[p], cols[p]
            for r in range(3):
                for c in range(3):
                    v = off[b, p, r, c]  # H_ij[r, c]; H_ji = H_ijᵀ
                    res[i, r] += v * x[b, j, c]
                    res[j, c] += v * x[b, i, r]
                    cs[j, c] += abs(v)
                    cs[i, r] += abs(v)
        s2 = 0.0
        xa = 0.0
        ba = 0.0
        amax = 0.0
        for n in range(N):
            for r in range(3):
                s2 += res[n, r] * res[n, r]
                xa += abs(x[b, n, r])
                ba += abs(rhs[b, n, r])
                amax = max(amax, cs[n, r])
        rn[b] = np.sqrt(s2)
        denom[b] = amax * xa + ba
    return rn, denom


# -- one system (no batch axis): factor storage ``W (num_slots, 9)``, a 3x3 block per row -------


@jit
def scatter1(diag, off, order, pair_slot, pair_flip, num_slots):
    """:func:`scatter` for one system: ``diag (N, 3, 3)``, ``off (P, 3, 3)`` → ``W (num_slots,
    9)`` (row-major 3x3 blocks)."""
    W = np.zeros((num_slots, 9))
    for k in range(diag.shape[0]):
        n = order[k]
        for r in range(3):
            for c in range(3):
                W[k, 3 * r + c] = diag[n, r, c]
    for p in range(off.shape[0]):
        s = pair_slot[p]
        for r in range(3):
            for c in range(3):
                W[s, 3 * r + c] = off[p, c, r] if pair_flip[p] else off[p, r, c]
    return W


@jit
def sub_abt1(W, t, a, b):
    """``W[t] -= W[a] W[b]ᵀ`` on row-major 3x3 blocks, unrolled."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = (
        W[a, 0], W[a, 1], W[a, 2], W[a, 3], W[a, 4], W[a, 5], W[a, 6], W[a, 7], W[a, 8]
    )  # fmt: skip
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = (
        W[b, 0], W[b, 1], W[b, 2], W[b, 3], W[b, 4], W[b, 5], W[b, 6], W[b, 7], W[b, 8]
    )  # fmt: skip
    W[t, 0] -= a0 * b0 + a1 * b1 + a2 * b2
    W[t, 1] -= a0 * b3 + a1 * b4 + a2 * b5
    W[t, 2] -= a0 * b6 + a1 * b7 + a2 * b8
    W[t, 3] -= a3 * b0 + a4 * b1 + a5 * b2
    W[t, 4] -= a3 * b3 + a4 * b4 + a5 * b5
    W[t, 5] -= a3 * b6 + a4 * b7 + a5 * b8
    W[t, 6] -= a6 * b0 + a7 * b1 + a8 * b2
    W[t, 7] -= a6 * b3 + a7 * b4 + a8 * b5
    W[t, 8] -= a6 * b6 + a7 * b7 + a8 * b8


@jit
def factor1(W, cols, lptr, offs, orow, ocol, optr, ua, ub, ut, uptr):
    """:func:`factor` for one system (``W (num_slots, 9)``, in place); returns whether every
    pivot was positive and finite. Same schedule and arithmetic, the 3x3 operations unrolled
    (the batch kernels' innermost loop over a batch of one cost 4-10x more)."""
    ok = True
    for lv in range(lptr.shape[0] - 1):
        for q in range(lptr[lv], lptr[lv + 1]):  # 3x3 pivots: L_kk⁻¹
            k = cols[q]
            good, m00, m10, m11, m20, m21, m22 = pivot(
                W[k, 0], W[k, 3], W[k, 4], W[k, 6], W[k, 7], W[k, 8]
            )
            if not good:
                ok = False
            W[k, 0], W[k, 1], W[k, 2] = m00, 0.0, 0.0
            W[k, 3], W[k, 4], W[k, 5] = m10, m11, 0.0
            W[k, 6], W[k, 7], W[k, 8] = m20, m21, m22
        for q in range(optr[lv], optr[lv + 1]):  # L_ik = H_ik L_kk⁻ᵀ; H_ii -= L_ik L_ikᵀ
            s, k, i = offs[q], ocol[q], orow[q]
            m00, m10, m11, m20, m21, m22 = W[k, 0], W[k, 3], W[k, 4], W[k, 6], W[k, 7], W[k, 8]
            for r in range(3):
                h0, h1, h2 = W[s, 3 * r], W[s, 3 * r + 1], W[s, 3 * r + 2]
                W[s, 3 * r] = h0 * m00
                W[s, 3 * r + 1] = h0 * m10 + h1 * m11
                W[s, 3 * r + 2] = h0 * m20 + h1 * m21 + h2 * m22
            sub_abt1(W, i, s, s)
        for q in range(uptr[lv], uptr[lv + 1]):  # H_ab -= L_ak L_bkᵀ (fill included)
            sub_abt1(W, ut[q], ua[q], ub[q])
    return ok


@jit
def solve1(W, rhs, order, cols, lptr, offs, orow, ocol, optr):
    """:func:`solve` for one system: ``rhs (N, 3)`` → ``x (N, 3)`` from ``W (num_slots, 9)``."""
    N = rhs.shape[0]
    y = np.empty((N, 3))
    for k in range(N):
        for r in range(3):
            y[k, r] = rhs[order[k], r]
    nlev = lptr.shape[0] - 1
    for lv in range(nlev):
        for q in range(lptr[lv], lptr[lv + 1]):
            k = cols[q]
            y0, y1, y2 = y[k, 0], y[k, 1], y[k, 2]
            y[k, 0] = W[k, 0] * y0
            y[k, 1] = W[k, 3] * y0 + W[k, 4] * y1
            y[k, 2] = W[k, 6] * y0 + W[k, 7] * y1 + W[k, 8] * y2
        for q in range(optr[lv], optr[lv + 1]):
            s, k, i = offs[q], ocol[q], orow[q]
            for r in range(3):
                y[i, r] -= (
                    W[s, 3 * r] * y[k, 0] + W[s, 3 * r + 1] * y[k, 1] + W[s, 3 * r + 2] * y[k, 2]
                )
    for lv in range(nlev - 1, -1, -1):
        for q in range(optr[lv], optr[lv + 1]):
            s, k, i = offs[q], ocol[q], orow[q]
            for c in range(3):
                y[k, c] -= W[s, c] * y[i, 0] + W[s, 3 + c] * y[i, 1] + W[s, 6 + c] * y[i, 2]
        for q in range(lptr[lv], lptr[lv + 1]):
            k = cols[q]
            s0, s1, s2 = y[k, 0], y[k, 1], y[k, 2]
            y[k, 0] = W[k, 0] * s0 + W[k, 3] * s1 + W[k, 6] * s2
            y[k, 1] = W[k, 4] * s1 + W[k, 7] * s2
            y[k, 2] = W[k, 8] * s2
    x = np.empty((N, 3))
    for k in range(N):
        for r in range(3):
            x[order[k], r] = y[k, r]
    return x


# -- assembly from edges: ``H = Σ JᵀJ`` and ``g = Σ Jᵀr`` straight into the factor storage -------


@jit
def _add_gram(w, gs, a0, a1, a2, a3, a4, a5, a6, a7, a8, r0, r1, r2):
    """``Aᵀr`` into ``gs (3,)`` and the lower triangle of ``AᵀA`` into ``w (9,)`` (a row-major
    3x3 block), for ``A = [[a0, a1, a2], [a3, a4, a5], [a6, a7, a8]]``."""
    gs[0] += a0 * r0 + a3 * r1 + a6 * r2
    gs[1] += a1 * r0 + a4 * r1 + a7 * r2
    gs[2] += a2 * r0 + a5 * r1 + a8 * r2
    w[0] += a0 * a0 + a3 * a3 + a6 * a6
    w[3] += a1 * a0 + a4 * a3 + a7 * a6
    w[4] += a1 * a1 + a4 * a4 + a7 * a7
    w[6] += a2 * a0 + a5 * a3 + a8 * a6
    w[7] += a2 * a1 + a5 * a4 + a8 * a7
    w[8] += a2 * a2 + a5 * a5 + a8 * a8


@jit
def assemble(r, Ji, Jj, mask, order, si, sj, sp, tr, same, num_slots):
    """``W (num_slots, 3, 3, B)`` (the input of :func:`factor`: ``H = Σ JᵀJ`` over the edges
    with ``mask``, fill slots zero) and ``g (B, N, 3) = Σ Jᵀr`` in pose order, from ``r (B, E,
    3)``, ``Ji``/``Jj (B, E, 3, 3)`` and ``mask (B, E)``. Edge ``e`` adds ``J_iᵀJ_i`` and
    ``J_jᵀJ_j`` to the diagonal slots ``si[e]``, ``sj[e]``, ``J_iᵀJ_j`` to its pair's slot
    ``sp[e]`` (transposed where ``tr[e]``), ``J_iᵀr`` and ``J_jᵀr`` to ``g``; an edge with
    ``same[e]`` (``i == j``) adds ``(J_i + J_j)ᵀ(J_i + J_j)`` and ``(J_i + J_j)ᵀr`` only. Masked
    edges are skipped, whatever their values. ``order[k]``: the pose of diagonal slot ``k``.

    Each member is accumulated in buffers of its own (rows contiguous; only the lower triangle
    of a diagonal block, mirrored at the end), then copied into the batch-last storage. For one
    system, ``W.reshape(num_slots, 9)`` of a batch of one is :func:`factor1`'s storage. (A
    helper taking the edge's arrays ran 1.5-2x slower than the body written out;
    :func:`_add_gram`, on nine scalars, costs nothing; 2026-12-21.)"""
    B, N = r.shape[0], order.shape[0]
    W = np.empty((num_slots, 3, 3, B))
    g = np.empty((B, N, 3))
    Wb = np.empty((num_slots, 9))
    gs = np.empty((N, 3))  # slot order
    for b in range(B):
        Wb[:] = 0.0
        gs[:] = 0.0
        for e in range(r.shape[1]):
            if not mask[b, e]:
                continue
            a_s, c_s = si[e], sj[e]
            r0, r1, r2 = r[b, e, 0], r[b, e, 1], r[b, e, 2]
            a0, a1, a2 = Ji[b, e, 0, 0], Ji[b, e, 0, 1], Ji[b, e, 0, 2]
            a3, a4, a5 = Ji[b, e, 1, 0], Ji[b, e, 1, 1], Ji[b, e, 1, 2]
            a6, a7, a8 = Ji[b, e, 2, 0], Ji[b, e, 2, 1], Ji[b, e, 2, 2]
            c0, c1, c2 = Jj[b, e, 0, 0], Jj[b, e, 0, 1], Jj[b, e, 0, 2]
            c3, c4, c5 = Jj[b, e, 1, 0], Jj[b, e, 1, 1], Jj[b, e, 1, 2]
            c6, c7, c8 = Jj[b, e, 2, 0], Jj[b, e, 2, 1], Jj[b, e, 2, 2]
            if same[e]:  # i == j: one diagonal block of J_i + J_j
                a0 += c0
                a1 += c1
                a2 += c2
                a3 += c3
                a4 += c4
                a5 += c5
                a6 += c6
                a7 += c7
                a8 += c8
            _add_gram(Wb[a_s], gs[a_s], a0, a1, a2, a3, a4, a5, a6, a7, a8, r0, r1, r2)
            if same[e]:
                continue
            _add_gram(Wb[c_s], gs[c_s], c0, c1, c2, c3, c4, c5, c6, c7, c8, r0, r1, r2)
            h0 = a0 * c0 + a3 * c3 + a6 * c6
            h1 = a0 * c1 + a3 * c4 + a6 * c7
            h2 = a0 * c2 + a3 * c5 + a6 * c8
            h3 = a1 * c0 + a4 * c3 + a7 * c6
            h4 = a1 * c1 + a4 * c4 + a7 * c7
            h5 = a1 * c2 + a4 * c5 + a7 * c8
            h6 = a2 * c0 + a5 * c3 + a8 * c6
            h7 = a2 * c1 + a5 * c4 + a8 * c7
            h8 = a2 * c2 + a5 * c5 + a8 * c8
            if tr[e]:  # the slot holds (J_iᵀJ_j)ᵀ
                h1, h3 = h3, h1
                h2, h6 = h6, h2
                h5, h7 = h7, h5
            w = Wb[sp[e]]
            w[0] += h0
            w[1] += h1
            w[2] += h2
            w[3] += h3
            w[4] += h4
            w[5] += h5
            w[6] += h6
            w[7] += h7
            w[8] += h8
        for k in range(N):  # the upper triangles of the diagonal blocks
            Wb[k, 1] = Wb[k, 3]
            Wb[k, 2] = Wb[k, 6]
            Wb[k, 5] = Wb[k, 7]
        for k in range(num_slots):
            for p in range(3):
                for q in range(3):
                    W[k, p, q, b] = Wb[k, 3 * p + q]
        for k in range(N):
            for q in range(3):
                g[b, order[k], q] = gs[k, q]
    return W, g
