"""Batched dense Cholesky factorization and solves in plain XLA ops (no LAPACK custom calls).

jaxlib's batched LAPACK kernels (QR, triangular solve) deadlocked on a 2-core CPU when two of them
ran concurrently at batch >= 128 (each blocks a pool thread waiting for its own batch tasks), so
the interior-point solver factors its Newton matrices with these. Blocked right-looking Cholesky:
``A = L L^T`` with ``L`` stored with the inverses of its diagonal blocks, so that a solve is a
short sequence of matrix-vector products.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Factor", "cholesky", "solve"]

BLOCK = 24
"""Block size of the factorization."""


class Factor(NamedTuple):
    """``A = L L^T``: the blocks of ``L`` and the inverses of its diagonal blocks."""

    lower: tuple[tuple[jax.Array, ...], ...]  # lower[i][j] [B, b_i, b_j] for j <= i (i = block row)
    inv_diag: tuple[jax.Array, ...]  # [B, b_i, b_i] inverses of the diagonal blocks


def _small_cholesky(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``L`` and ``L^-1`` of SPD blocks ``a [B, n, n]``, column by column (``n`` steps each)."""
    n = a.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)

    def col(j, carry):
        a, low = carry
        d = jnp.sqrt(jnp.maximum(a[:, j, j], 1e-30))  # [B]
        c = a[:, :, j] / d[:, None] * (jnp.arange(n) >= j)  # column j of L (zero above j)
        low = low.at[:, :, j].set(c)
        a = a - c[:, :, None] * c[:, None, :]  # trailing update (rows/cols < j stay untouched)
        return a, low

    _, low = jax.lax.fori_loop(0, n, col, (a, jnp.zeros_like(a)))

    def inv_row(i, inv):
        # Forward substitution on the identity: row i of L^-1.
        row = (eye[i] - jnp.einsum("bk,bkj->bj", low[:, i, :] * (jnp.arange(n) < i), inv)) / low[
            :, i, i
        ][:, None]
        return inv.at[:, i, :].set(row)

    inv = jax.lax.fori_loop(0, n, inv_row, jnp.zeros_like(a))
    return low, inv


def cholesky(a: jax.Array) -> Factor:
    """Cholesky factor of SPD matrices ``a [B, n, n]`` (blocks of ``BLOCK``)."""
    n = a.shape[-1]
    edges = list(range(0, n, BLOCK)) + [n]
    nb = len(edges) - 1
    blk = [
        [a[:, edges[i] : edges[i + 1], edges[j] : edges[j + 1]] for j in range(nb)]
        for i in range(nb)
    ]
    lower = [[None] * nb for _ in range(nb)]
    inv_diag = []
    for j in range(nb):
        d = blk[j][j]
        for k in range(j):
            d = d - jnp.einsum("bik,bjk->bij", lower[j][k], lower[j][k])
        low, inv = _small_cholesky(d)
        lower[j][j] = low
        inv_diag.append(inv)
        for i in range(j + 1, nb):
            s = blk[i][j]
            for k in range(j):
                s = s - jnp.einsum("bik,bjk->bij", lower[i][k], lower[j][k])
            lower[i][j] = jnp.einsum("bik,bjk->bij", s, inv)  # S L_jj^-T
    return Factor(tuple(tuple(r[: i + 1]) for i, r in enumerate(lower)), tuple(inv_diag))


def solve(f: Factor, b: jax.Array) -> jax.Array:
    """``A^-1 b`` for ``b [B, n]`` from ``f = cholesky(A)``."""
    nb = len(f.inv_diag)
    sizes = [m.shape[-1] for m in f.inv_diag]
    edges = [0]
    for s in sizes:
        edges.append(edges[-1] + s)
    parts = [b[:, edges[i] : edges[i + 1]] for i in range(nb)]
    y = []
    for i in range(nb):  # L y = b
        r = parts[i]
        for k in range(i):
            r = r - jnp.einsum("bij,bj->bi", f.lower[i][k], y[k])
        y.append(jnp.einsum("bij,bj->bi", f.inv_diag[i], r))
    x = [None] * nb
    for i in reversed(range(nb)):  # L^T x = y
        r = y[i]
        for k in range(i + 1, nb):
            r = r - jnp.einsum("bji,bj->bi", f.lower[k][i], x[k])
        x[i] = jnp.einsum("bji,bj->bi", f.inv_diag[i], r)
    return jnp.concatenate(x, -1)
