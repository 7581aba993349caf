"""``Phi X`` over the nonzero blocks of ``Phi``: the bank's prediction at large N, the same bits.

A bank predicts all its filters with one product ``Phi X`` (:mod:`agents.bank`), ``Phi``
(n, n) the closed loop of the whole swarm (n = 2N plus the extra states), ``X`` (n, k) the
estimates. ``Phi`` is sparse: a node's rows couple it to its neighbours only (circulant:1,2
at N = 100: 10 nonzeros in a row of 200), so the dense product spends ~95 % of its work on
zeros. :class:`BlockedProduct` cuts ``Phi``'s rows into blocks of ``r`` rows, keeps of each
block the columns where it has a nonzero (ascending, padded to a common count ``c`` with
zero coefficients) and computes every block as one small dense product, all blocks in one
stacked ``matmul``: (B, r, c) x (B, c, k), ``X``'s rows gathered by one ``take``.

The same bits as the dense product, up to a size: BLAS forms each entry of a product as
one chain of fused multiply-adds over the inner index in ascending order, so the terms
with a zero coefficient leave the chain as it was (``fma(0, x, s) = s`` for finite ``x``;
``s`` never becomes ``-0`` from ``+0``) and only the nonzero terms, in the same order,
count. Past some inner length a BLAS no longer sums one chain (in panels, presumably),
and the dense product's last bits then differ from the blocks' (this VM's OpenBLAS:
``Phi`` of 300 and 400 rows, N = 150 and 200 agents; not of 200 rows).
:func:`blocked_product` checks on random data whether the blocks give the dense product's
bits on the BLAS at hand (:attr:`BlockedProduct.dense_bits`) and uses them either way
where they save work: where
they differ, the blocks' one-chain sums are the bank's prediction (the same on its fast
and general paths, on every host of a run and in a replay on the same machine), at
less cost (N = 200, cycle: the whole agent-tick in process 609-731 -> 279-304 us); the
golden cases (N <= 24) and every swarm up to N = 100 keep the dense bits, checked. None
(the dense product) only where the blocks would not save work. A non-finite ``X`` (0 x inf
is NaN: the dense product spreads it to every row) is the caller's to send to the dense
product (:meth:`BlockedProduct.finite`). ``tests/test_agents_fastpath.py`` pins it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

BLOCK_COST = 1500
"""The overhead of one block in the stacked product, in multiply-adds (~0.3 us of the stacked
matmul's per-matrix call against a few GFLOP/s): the block size minimises
``blocks * (r c k + BLOCK_COST)``."""
MIN_SAVING = 2.0
"""The blocks are used when they cost at most ``1 / MIN_SAVING`` of the dense product (the
gather and the finiteness check cost a few microseconds more)."""
CHECK_TRIALS = 4
"""Random right-hand sides :func:`blocked_product` compares with the dense product."""

_take, _matmul, _add_reduce, _isfinite = np.take, np.matmul, np.add.reduce, math.isfinite


@dataclass(frozen=True, eq=False)
class BlockedProduct:
    """``Phi X`` as a stacked product over ``Phi``'s nonzero blocks (module docstring).

    Attributes
    ----------
    rows : int  n, the rows (and columns) of ``Phi``.
    block_rows : int  r, rows per block (the last block padded with zero rows).
    cols : (B, c) the columns of ``Phi`` each block keeps (ascending, then padding).
    blocks : (B, r, c) ``Phi``'s entries there (zero at the padding).
    """

    rows: int
    block_rows: int
    cols: IntArray
    blocks: FloatArray
    dense_bits: bool = True
    """The dense product's bits on this BLAS (checked on random data; else the blocks' own
    one-chain sums, see the module docstring)."""

    @property
    def padded_rows(self) -> int:
        """``B r``: the rows of the output buffer :meth:`into` writes (``>= rows``)."""
        return int(self.blocks.shape[0]) * self.block_rows

    def gather_buffer(self, k: int) -> FloatArray:
        """A (B, c, k) buffer for :meth:`into`."""
        return np.empty((self.cols.shape[0], self.cols.shape[1], k))

    def into(self, x: FloatArray, out: FloatArray, gathered: FloatArray) -> None:
        """``out[:rows] = Phi x``; ``x`` (n, k) C-contiguous and finite, ``out``
        (B, r, k) C-contiguous (rows past ``rows`` get zeros), ``gathered`` from
        :meth:`gather_buffer`."""
        _take(x, self.cols, 0, gathered)
        _matmul(self.blocks, gathered, out)

    @staticmethod
    def finite(x: FloatArray) -> bool:
        """Every entry of ``x`` is finite (one sum; an overflow of it to inf says False,
        which only sends a finite ``x`` to the dense product: the same bits)."""
        return _isfinite(_add_reduce(x, None))


def blocked_product(phi: FloatArray, k: int) -> BlockedProduct | None:
    """The blocked form of ``phi`` (n, n) for right-hand sides of ``k`` columns, or None
    where the dense product is to be used (the blocks would not save :data:`MIN_SAVING`
    of its work); :attr:`BlockedProduct.dense_bits` says whether it gives the dense
    product's bits on this BLAS."""
    n = phi.shape[0]
    if phi.ndim != 2 or phi.shape[1] != n or n == 0 or k <= 0:
        raise ValueError(f"phi must be square and nonempty, k > 0; got {phi.shape}, k={k}")
    nonzero = phi != 0.0
    best: tuple[float, int, int] | None = None
    for r in range(1, n + 1):
        nb = -(-n // r)
        padded = np.zeros((nb * r, n), dtype=bool)
        padded[:n] = nonzero
        width = int(padded.reshape(nb, r, n).any(axis=1).sum(axis=1).max())
        cost = nb * (r * max(width, 1) * k + BLOCK_COST)
        if best is None or cost < best[0]:
            best = (cost, r, width)
        if r * 8 > n:  # blocks of more than 1/8 of the rows save little more
            break
    assert best is not None
    cost, r, width = best
    if cost * MIN_SAVING > n * n * k + BLOCK_COST:
        return None
    nb = -(-n // r)
    cols = np.zeros((nb, max(width, 1)), dtype=np.intp)
    blocks = np.zeros((nb, r, max(width, 1)))
    for s in range(nb):
        rows = phi[s * r:(s + 1) * r]
        keep = np.flatnonzero(nonzero[s * r:(s + 1) * r].any(axis=0))
        if keep.size:
            cols[s, :keep.size] = keep
            cols[s, keep.size:] = keep[-1]  # padding: a column again, coefficient 0
        blocks[s, :rows.shape[0], :keep.size] = rows[:, keep]
    product = BlockedProduct(n, r, cols, blocks)
    for arr in (cols, blocks):
        arr.setflags(write=False)
    return replace(product, dense_bits=_same_bits(phi, product, k))


def _same_bits(phi: FloatArray, product: BlockedProduct, k: int) -> bool:
    """The blocked product gives the dense product's bits on random right-hand sides of
    magnitudes spread over twelve decades."""
    rng = np.random.default_rng(20260)
    n = product.rows
    out = np.empty((product.blocks.shape[0], product.block_rows, k))
    gathered = product.gather_buffer(k)
    for _ in range(CHECK_TRIALS):
        x = rng.standard_normal((n, k)) * 10.0 ** rng.uniform(-6.0, 6.0, (n, k))
        product.into(x, out, gathered)
        if out.reshape(-1, k)[:n].tobytes() != (phi @ x).tobytes():
            return False
    return True
