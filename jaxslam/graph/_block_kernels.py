"""Compiled (numba) kernels of the batched host block Cholesky (:class:`._sparse._BlockCholesky`).

Optional: used when ``numba`` is importable (the ``fast`` extra) and ``JAXSLAM_BLOCK_CHOLESKY``
is not ``numpy``; the NumPy implementation in :mod:`._sparse` is the fallback and the oracle the
tests compare these kernels with. Same schedule and storage as the NumPy code (levels of the
elimination tree, factor storage ``W (num_slots, 3, 3, B)`` with the batch last, diagonal slots
holding ``L_kk⁻¹``), written as loops: the NumPy version's cost is per-level call overhead (74
levels, a few dozen NumPy calls each, on FR079), not arithmetic, and here the whole factorisation
is one call whose inner loops run over the batch (contiguous, vectorised by LLVM).

Single systems (the default host factorisation of ``solve_direct`` outside ``vmap``, see
``_sparse._host_solver``) use kernels of their own on storage ``W (num_slots, 9)`` with the 3x3
operations unrolled: the batch kernels with a batch of one ran 4-10x slower.

:meth:`Schedule.assemble` (the ``assemble`` kernel) builds the factor storage straight from the
edges' residuals and Jacobian blocks, summing ``JᵀJ`` and ``Jᵀr`` per edge (the sparse solvers'
loops, through ``_edge_solve``), so that XLA need not assemble the normal equations.

Kernels are compiled on first use and cached on disk (``cache=True``: numba's ``__pycache__``
next to ``_block_kernels_numba.py``), so a fresh install pays the compilation once.
"""

from __future__ import annotations

import os

import numpy as np

_ENV = "JAXSLAM_BLOCK_CHOLESKY"
_MIN_PER_THREAD = 8  # members per thread below which one thread does the whole batch
#: Factor storage per kernel call (bytes): a batch is factorised in chunks whose ``W`` stays about
#: this size, so that the chunks of both threads sit in the shared L3 cache (FR079, 64 systems on
#: 2 threads: chunks of 16 took 6-9 ms against 11-12 ms for halves of 32, 2026-12-20).
_CHUNK_BYTES = 4 << 20


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def importable() -> bool:
    """Whether ``numba`` (the ``fast`` extra) is installed, whatever ``JAXSLAM_BLOCK_CHOLESKY``
    says (the assembly from edges, :meth:`Schedule.assemble`, needs it)."""
    return _kernels() is not None


def available() -> bool:
    """Whether the numba kernels are used (``numba`` importable and not disabled by
    ``JAXSLAM_BLOCK_CHOLESKY=numpy``)."""
    if os.environ.get(_ENV, "").lower() == "numpy":
        return False
    return _kernels() is not None


_CACHE: dict = {}


def _kernels():
    if "k" not in _CACHE:
        try:
            from . import _block_kernels_numba as nbk
        except ImportError:
            _CACHE["k"] = None
        else:
            _CACHE["k"] = {
                "scatter": nbk.scatter,
                "factor": nbk.factor,
                "solve": nbk.solve,
                "residual": nbk.residual,
                "scatter1": nbk.scatter1,
                "factor1": nbk.factor1,
                "solve1": nbk.solve1,
                "assemble": nbk.assemble,
            }
    return _CACHE["k"]


class Schedule:
    """The level schedule of a :class:`._sparse._BlockCholesky` as flat int64 arrays: per level
    its columns (``lptr``), its off-diagonal blocks (slot, row, column; ``optr``) and its Schur
    updates between two of them (``uptr``)."""

    def __init__(self, bc):
        cols, lptr, offs, orow, ocol, optr = [], [0], [], [], [], [0]
        ua, ub, ut, uptr = [], [], [], [0]
        for lv in bc.levels:
            lc = np.asarray(lv.cols, np.int64)
            cols.append(lc)
            lptr.append(lptr[-1] + lc.size)
            osl = np.asarray(lv.off_slots, np.int64)
            offs.append(osl)
            orow.append(np.asarray(lv.off_row, np.int64))
            ocol.append(lc[np.asarray(lv.off_col, np.int64)])
            optr.append(optr[-1] + osl.size)
            n = 0
            for a, b, t in lv.upd_rounds:
                ua.append(osl[np.asarray(a, np.int64)])
                ub.append(osl[np.asarray(b, np.int64)])
                ut.append(np.asarray(t, np.int64))
                n += len(t)
            uptr.append(uptr[-1] + n)
        cat = lambda xs: np.concatenate(xs).astype(np.int64) if xs else np.zeros(0, np.int64)
        self.cols, self.offs, self.orow, self.ocol = cat(cols), cat(offs), cat(orow), cat(ocol)
        self.ua, self.ub, self.ut = cat(ua), cat(ub), cat(ut)
        self.lptr = np.asarray(lptr, np.int64)
        self.optr = np.asarray(optr, np.int64)
        self.uptr = np.asarray(uptr, np.int64)
        self.order = np.asarray(bc.order, np.int64)
        self.pair_slot = np.asarray(bc.pair_slot, np.int64)
        self.pair_flip = np.asarray(bc.pair_flip, np.bool_)
        self.rows = np.asarray(bc.pattern.rows, np.int64)
        self.pcols = np.asarray(bc.pattern.cols, np.int64)
        self.num_slots = int(bc.num_slots)
        # per edge, for the assembly from edges: i == j, diagonal slots, pair slot and whether
        # that slot holds (J_iᵀJ_j)ᵀ (the pair stores block (min, max), the slot its lower one)
        p = bc.pattern
        self.num_poses = int(p.num_poses)
        self.inv = np.asarray(bc.inv, np.int64)
        ei, ej = np.asarray(p.edge_i, np.int64), np.asarray(p.edge_j, np.int64)
        self.esame = ei == ej
        pslot = np.concatenate([self.pair_slot, np.zeros(1, np.int64)])  # i == j: no pair
        pflip = np.concatenate([self.pair_flip, np.zeros(1, np.bool_)])
        ep = np.asarray(p.edge_pair, np.int64)
        self.esi, self.esj, self.esp = self.inv[ei], self.inv[ej], pslot[ep]
        self.etr = (ei > ej) != pflip[ep]

    def solve_batch(self, diag, off, b, check=True):
        """As :meth:`._sparse._BlockCholesky.solve_batch`, compiled: ``(x, ‖Hx − b‖₂, ok)``
        (``check=False``: no backward-error test, the norms NaN where ``ok``).

        The batch is split into equal contiguous pieces of at most about ``_CHUNK_BYTES`` of
        factor storage each (one member at a time, with the single-system kernels, when even two
        would exceed it). With at least ``2 · _MIN_PER_THREAD`` members the pieces, at least one
        per thread, are shared among threads (up to the usable cores; the kernels release the
        GIL, and the XLA computation waits for this callback, so the cores are otherwise
        idle)."""
        diag = np.ascontiguousarray(diag, np.float64)
        off = np.ascontiguousarray(off, np.float64)
        b = np.ascontiguousarray(b, np.float64)
        if off.shape[1] == 0:
            off = np.zeros((diag.shape[0], 0, 3, 3))
        run = lambda lo, hi: self._solve_part(diag[lo:hi], off[lo:hi], b[lo:hi], check)
        return self._chunked(diag.shape[0], run)

    def _chunked(self, B, run):
        """``run(lo, hi)`` over equal contiguous pieces of a batch of ``B`` (see
        :meth:`solve_batch`), on threads where the batch is large enough; the pieces' outputs
        concatenated."""
        threads = max(1, min(_cores(), B // _MIN_PER_THREAD))
        per_chunk = max(1, _CHUNK_BYTES // (72 * self.num_slots))  # members per chunk at most
        pieces = max(threads, -(-B // per_chunk))  # equal pieces, at least one per thread
        bounds = np.linspace(0, B, pieces + 1).round().astype(int)
        spans = [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]
        if threads < 2:
            outs = [run(*lh) for lh in spans]
        else:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(threads) as ex:
                outs = list(ex.map(lambda lh: run(*lh), spans))
        return tuple(np.concatenate(z) for z in zip(*outs))

    def assemble(self, r, Ji, Jj, mask, add_idx, add_H, add_g, fixed, lam):
        """``B`` systems from their edges, in the factor storage: ``(W (num_slots, 3, 3, B), g
        (B, N, 3))`` of ``H + λI`` and ``g``, where ``H = Σ JᵀJ`` and ``g = Σ Jᵀr`` over the
        edges with ``mask`` (the sums of ``_sparse.normal_equations``), plus ``add_H``/
        ``add_g`` at the poses ``add_idx`` (distinct) and an identity block with a zero
        gradient at the poses with ``fixed``. Inputs with a leading batch axis: ``r (B, E,
        3)``, ``Ji``/``Jj (B, E, 3, 3)``, ``mask (B, E)``, ``add_H (B, K, 3, 3)``, ``add_g (B,
        K, 3)``, ``fixed (B, N)``, ``lam (B,)``."""
        f64 = lambda a: np.ascontiguousarray(a, np.float64)
        mask, fixed = np.ascontiguousarray(mask, np.bool_), np.asarray(fixed, np.bool_)
        geo = (self.order, self.esi, self.esj, self.esp, self.etr, self.esame)
        W, g = _kernels()["assemble"](f64(r), f64(Ji), f64(Jj), mask, *geo, self.num_slots)
        add_idx, d = np.asarray(add_idx, np.int64), np.arange(3)
        W[self.inv[add_idx]] += np.moveaxis(np.asarray(add_H, np.float64), 0, -1)
        g[:, add_idx] += add_g
        F = fixed[:, self.order].T.astype(np.float64)  # (N, B) in slot order
        W[: self.num_poses, d, d, :] += (F + np.asarray(lam, np.float64)[None, :])[:, None, :]
        g[fixed] = 0.0
        return W, g

    def unpack(self, W):
        """``(diag (B, N, 3, 3), off (B, P, 3, 3))`` in the pattern's layout from the storage
        ``W`` of :meth:`assemble` (before :func:`factor`)."""
        diag = np.moveaxis(W[self.inv], -1, 0)
        off = np.moveaxis(W[self.pair_slot], -1, 0)
        off = np.where(self.pair_flip[None, :, None, None], np.swapaxes(off, -1, -2), off)
        return np.ascontiguousarray(diag), np.ascontiguousarray(off)

    def solve_edges_batch(self, r, Ji, Jj, mask, add_idx, add_H, add_g, fixed, lam):
        """Assemble (:meth:`assemble`) and solve ``(H + λI) x = −g`` for ``B`` systems; ``(x
        (B, N, 3), gᵀx (B,), ok (B,))``: ``ok`` where the assembled system was finite and every
        pivot positive (no backward-error test: the loops' setting, see
        ``_sparse._solve_direct``), ``x = 0`` and ``gᵀx = 0`` elsewhere. Chunked and threaded
        as :meth:`solve_batch`; a part of one member uses the single-system kernels."""
        args = (r, Ji, Jj, mask, add_H, add_g, fixed, lam)
        run = lambda lo, hi: self.solve_edges_part(add_idx, *(a[lo:hi] for a in args))
        return self._chunked(np.shape(r)[0], run)

    def solve_edges_part(self, add_idx, r, Ji, Jj, mask, add_H, add_g, fixed, lam):
        """:meth:`solve_edges_batch` of a batch in one piece, on the calling thread."""
        k = _kernels()
        W, g = self.assemble(r, Ji, Jj, mask, add_idx, add_H, add_g, fixed, lam)
        sched = (self.cols, self.lptr, self.offs, self.orow, self.ocol, self.optr)
        upd = (self.ua, self.ub, self.ut, self.uptr)
        ok = np.all(np.isfinite(W), axis=(0, 1, 2)) & np.all(np.isfinite(g), axis=(1, 2))
        if g.shape[0] == 1:  # one member: the single-system kernels on (num_slots, 9) storage
            W1 = W.reshape(-1, 9)
            ok[0] = ok[0] and bool(k["factor1"](W1, *sched, *upd))
            x = k["solve1"](W1, -g[0], self.order, *sched)[None] if ok[0] else np.zeros_like(g)
        else:
            ok &= k["factor"](W, *sched, *upd)
            x = k["solve"](W, -g, self.order, *sched)
        ok &= np.all(np.isfinite(x), axis=(1, 2))
        x = np.where(ok[:, None, None], x, 0.0)
        gd = np.sum(np.where(ok[:, None, None], g, 0.0) * x, axis=(1, 2))  # g may be NaN
        return x, gd, ok

    def factor_one(self, diag, off):
        """Factorise one system, ``diag (N, 3, 3)``, ``off (P, 3, 3)``: ``(W, ok)`` with ``W``
        the single-system factor storage ``(num_slots, 9)`` and ``ok`` whether every pivot was
        positive and finite (and the input finite)."""
        k = _kernels()
        diag = np.ascontiguousarray(diag, np.float64)
        off = np.ascontiguousarray(off, np.float64).reshape(-1, 3, 3)
        W = k["scatter1"](diag, off, self.order, self.pair_slot, self.pair_flip, self.num_slots)
        ok = k["factor1"](
            W, self.cols, self.lptr, self.offs, self.orow, self.ocol, self.optr,
            self.ua, self.ub, self.ut, self.uptr,
        )  # fmt: skip
        ok = bool(ok) and bool(np.all(np.isfinite(diag))) and bool(np.all(np.isfinite(off)))
        return W, ok

    def solve_one(self, W, b):
        """``x (N, 3)`` with ``H x = b`` from :meth:`factor_one`'s storage."""
        return _kernels()["solve1"](
            W, np.ascontiguousarray(b, np.float64), self.order, self.cols, self.lptr,
            self.offs, self.orow, self.ocol, self.optr,
        )  # fmt: skip

    def solve_checked(self, W, ok, diag, off, b, check=True):
        """``(x, ‖Hx − b‖₂, ok)`` for one right-hand side ``b (N, 3)`` from :meth:`factor_one`'s
        ``(W, ok)``, with the normwise backward-error test of the batch path (``x = 0`` and an
        infinite norm where it fails; ``check=False``: without it, the norm NaN where ``ok``)."""
        x = self.solve_one(W, b) if ok else np.zeros(np.shape(b))
        ok = ok and bool(np.all(np.isfinite(x)))
        x = x if ok else np.zeros_like(x)
        if not check:
            return x, (np.nan if ok else np.inf), ok
        rn, denom = self.residual_one(diag, off, x, b)
        ok = ok and rn <= 1e-8 * max(denom, np.finfo(float).tiny)
        return (x if ok else np.zeros_like(x)), (rn if ok else np.inf), ok

    def residual_one(self, diag, off, x, b):
        """``(‖H x − b‖₂, ‖H‖₁ ‖x‖₁ + ‖b‖₁)`` of one system (the backward-error test's terms)."""
        rn, denom = _kernels()["residual"](
            np.ascontiguousarray(diag, np.float64)[None],
            np.ascontiguousarray(off, np.float64).reshape(1, -1, 3, 3),
            self.rows, self.pcols,
            np.ascontiguousarray(x, np.float64)[None],
            np.ascontiguousarray(b, np.float64)[None],
        )  # fmt: skip
        return float(rn[0]), float(denom[0])

    def _solve_part(self, diag, off, b, check=True):
        if diag.shape[0] == 1:  # one member: the single-system kernels
            W, ok = self.factor_one(diag[0], off[0])
            x, rn, ok = self.solve_checked(W, ok, diag[0], off[0], b[0], check)
            return x[None], np.array([rn]), np.array([ok])
        k = _kernels()
        W = k["scatter"](diag, off, self.order, self.pair_slot, self.pair_flip, self.num_slots)
        ok = k["factor"](
            W, self.cols, self.lptr, self.offs, self.orow, self.ocol, self.optr,
            self.ua, self.ub, self.ut, self.uptr,
        )  # fmt: skip
        ok &= np.all(np.isfinite(diag), axis=(1, 2, 3)) & np.all(np.isfinite(off), axis=(1, 2, 3))
        x = k["solve"](
            W, b, self.order, self.cols, self.lptr, self.offs, self.orow, self.ocol, self.optr
        )
        ok &= np.all(np.isfinite(x), axis=(1, 2))
        x = np.where(ok[:, None, None], x, 0.0)
        if not check:
            return x, np.where(ok, np.nan, np.inf), ok
        rn, denom = k["residual"](diag, off, self.rows, self.pcols, x, b)
        ok &= rn <= 1e-8 * np.maximum(denom, np.finfo(float).tiny)
        x = np.where(ok[:, None, None], x, 0.0)
        return x, np.where(ok, rn, np.inf), ok
