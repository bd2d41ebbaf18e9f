"""Batched dense Cholesky factorization and solves in plain XLA ops (no LAPACK custom calls).

jaxlib's batched LAPACK kernels (QR, triangular solve) deadlocked on a 2-core CPU when two of them
ran concurrently at batch >= 128 (each blocks a pool thread waiting for its own batch tasks), so
the interior-point solver factors its Newton matrices with these. Blocked right-looking Cholesky
``A = L L^T`` as a loop over block columns (the program size does not grow with the matrix;
measured: a 196 x 196 batch of 48 compiles in 0.7 s and factors in 2.3x the time of LAPACK, an
unrolled version in 1x but 30 s of compilation), keeping the inverses of the diagonal blocks so a
solve is a short loop of matrix-vector products.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["BLOCK", "Factor", "cholesky", "solve"]

BLOCK = 28
"""Block size (the matrix is padded to a multiple with an identity block)."""


class Factor(NamedTuple):
    """``A = L L^T`` of ``n x n`` matrices padded to ``N = nb BLOCK``."""

    lower: jax.Array  # [B, N, N] L
    inv_diag: jax.Array  # [B, nb, BLOCK, BLOCK] inverses of L's diagonal blocks
    n: int  # size before padding


def _small_cholesky(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``L`` and ``L^-1`` of SPD blocks ``a [B, n, n]``, column by column (``n`` steps each)."""
    n = a.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)
    idx = jnp.arange(n)

    def col(j, carry):
        a, low = carry
        d = jnp.sqrt(jnp.maximum(a[:, j, j], 1e-30))  # [B]
        c = a[:, :, j] / d[:, None] * (idx >= j)  # column j of L (zero above j)
        return a - c[:, :, None] * c[:, None, :], low.at[:, :, j].set(c)

    _, low = jax.lax.fori_loop(0, n, col, (a, jnp.zeros_like(a)))

    def inv_row(i, inv):  # forward substitution on the identity: row i of L^-1
        acc = jnp.einsum("bk,bkj->bj", low[:, i, :] * (idx < i), inv)
        return inv.at[:, i, :].set((eye[i] - acc) / low[:, i, i][:, None])

    return low, jax.lax.fori_loop(0, n, inv_row, jnp.zeros_like(a))


def cholesky(a: jax.Array) -> Factor:
    """Cholesky factor of SPD matrices ``a [B, n, n]``."""
    b, n, _ = a.shape
    nb = -(-n // BLOCK)
    size = nb * BLOCK
    if size > n:
        pad = jnp.concatenate([jnp.zeros(n, a.dtype), jnp.ones(size - n, a.dtype)])
        a = jnp.pad(a, ((0, 0), (0, size - n), (0, size - n))) + jnp.diag(pad)
    block_of = jnp.arange(size) // BLOCK

    def step(j, carry):
        a, low, inv = carry  # a: the Schur complement (meaningful from block j on)
        d = jax.lax.dynamic_slice(a, (0, j * BLOCK, j * BLOCK), (b, BLOCK, BLOCK))
        ld, li = _small_cholesky(d)
        col = jax.lax.dynamic_slice(a, (0, 0, j * BLOCK), (b, size, BLOCK))
        panel = jnp.where((block_of > j)[None, :, None], jnp.einsum("bik,bjk->bij", col, li), 0.0)
        a = a - jnp.einsum("bik,bjk->bij", panel, panel)
        low = jax.lax.dynamic_update_slice(
            low, jax.lax.dynamic_update_slice(panel, ld, (0, j * BLOCK, 0)), (0, 0, j * BLOCK)
        )
        return a, low, jax.lax.dynamic_update_slice(inv, li[:, None], (0, j, 0, 0))

    init = (a, jnp.zeros_like(a), jnp.zeros((b, nb, BLOCK, BLOCK), a.dtype))
    _, low, inv = jax.lax.fori_loop(0, nb, step, init)
    return Factor(low, inv, n)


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
