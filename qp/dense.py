"""Batched dense Cholesky factorization and solves for the interior point's Newton matrices.

The factorization is LAPACK's batched ``potrf`` (``jnp.linalg.cholesky``: one custom call for the
whole batch; a non-positive-definite matrix gives NaN, which the interior point flags as a stalled
step); the inverses of the factor's diagonal blocks (forward substitution) and the solves (a
short loop of matrix-vector products) are plain XLA ops. jaxlib's batched LAPACK triangular solve
and QR deadlocked on a 2-core CPU when two of them ran concurrently at batch >= 128, so no
triangular solve goes through LAPACK here
(``tests/test_qp_core.py::test_large_batch_does_not_hang`` runs the interior point with 128
matrices per factorization).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["BLOCK", "Factor", "cholesky", "lower_inverse", "solve"]

BLOCK = 28
"""Block size (the matrix is padded to a multiple with an identity block)."""


class Factor(NamedTuple):
    """``A = L L^T`` of ``n x n`` matrices padded to ``N = nb BLOCK``."""

    lower: jax.Array  # [B, N, N] L
    inv_diag: jax.Array  # [B, nb, BLOCK, BLOCK] inverses of L's diagonal blocks
    n: int  # size before padding


def _pad_identity(a: jax.Array, size: int) -> jax.Array:
    """``a [B, n, n]`` padded to ``[B, size, size]`` with an identity block."""
    n = a.shape[-1]
    if size == n:
        return a
    pad = jnp.concatenate([jnp.zeros(n, a.dtype), jnp.ones(size - n, a.dtype)])
    return jnp.pad(a, ((0, 0), (0, size - n), (0, size - n))) + jnp.diag(pad)


def lower_inverse(low: jax.Array) -> jax.Array:
    """``L^-1`` of lower-triangular blocks ``low [B, n, n]`` by forward substitution, one row of
    the inverse per step (``X_i = (e_i - L_i X) / L_ii``, a batched matrix-vector product: the
    rows ``>= i`` of ``X`` are still zero). Measured on 448 blocks of 28: 2.3
    ms against 10.3 ms for a log-depth block inversion (batched products of ever smaller blocks),
    same accuracy."""
    n = low.shape[-1]
    eye = jnp.eye(n, dtype=low.dtype)

    def row(i, x):
        li = jax.lax.dynamic_index_in_dim(low, i, axis=1, keepdims=False)  # [B, n]
        lii = jax.lax.dynamic_index_in_dim(li, i, axis=1)  # [B, 1]
        acc = jnp.einsum("bj,bjk->bk", li, x)
        xi = (jax.lax.dynamic_index_in_dim(eye, i, keepdims=False) - acc) / lii
        return jax.lax.dynamic_update_index_in_dim(x, xi, i, axis=1)

    return jax.lax.fori_loop(0, n, row, jnp.zeros_like(low))


def cholesky(a: jax.Array) -> Factor:
    """Cholesky factor of SPD matrices ``a [B, n, n]``: LAPACK's ``potrf`` (one custom call for
    the batch), then the inverses of the diagonal blocks in plain XLA ops."""
    b, n, _ = a.shape
    nb = -(-n // BLOCK)
    low = jnp.linalg.cholesky(_pad_identity(a, nb * BLOCK))
    k = jnp.arange(nb)
    diag = low.reshape(b, nb, BLOCK, nb, BLOCK)[:, k, :, k, :]  # [nb, B, BLOCK, BLOCK]
    inv = lower_inverse(jnp.swapaxes(diag, 0, 1).reshape(b * nb, BLOCK, BLOCK))
    return Factor(low, inv.reshape(b, nb, BLOCK, BLOCK), n)


def solve(f: Factor, rhs: jax.Array) -> jax.Array:
    """``A^-1 rhs`` for ``rhs [B, n]`` from ``f = cholesky(A)``."""
    b = rhs.shape[0]
    size = f.lower.shape[-1]
    nb = f.inv_diag.shape[1]
    r = jnp.pad(rhs, ((0, 0), (0, size - f.n)))

    def forward(j, y):  # L y = r; entries of y from block j on are still zero
        rows = jax.lax.dynamic_slice(f.lower, (0, j * BLOCK, 0), (b, BLOCK, size))
        rj = jax.lax.dynamic_slice(r, (0, j * BLOCK), (b, BLOCK)) - jnp.einsum(
            "bkn,bn->bk", rows, y
        )
        yj = jnp.einsum("bkl,bl->bk", f.inv_diag[:, j], rj)
        return jax.lax.dynamic_update_slice(y, yj, (0, j * BLOCK))

    y = jax.lax.fori_loop(0, nb, forward, jnp.zeros_like(r))

    def backward(i, x):  # L^T x = y, last block first; entries of x up to block j are zero
        j = nb - 1 - i
        cols = jax.lax.dynamic_slice(f.lower, (0, 0, j * BLOCK), (b, size, BLOCK))
        rj = jax.lax.dynamic_slice(y, (0, j * BLOCK), (b, BLOCK)) - jnp.einsum(
            "bnk,bn->bk", cols, x
        )
        xj = jnp.einsum("blk,bl->bk", f.inv_diag[:, j], rj)
        return jax.lax.dynamic_update_slice(x, xj, (0, j * BLOCK))

    return jax.lax.fori_loop(0, nb, backward, jnp.zeros_like(r))[:, : f.n]
