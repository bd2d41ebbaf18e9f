"""Array helpers shared by the world and the scenarios, shaped for many small worlds on CPU."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def sq_length(v: jax.Array) -> jax.Array:
    """``[...]`` squared length of 2-D vectors ``v [..., 2]``, written per component: a reduction
    over a trailing axis of 2 is several times slower than the elementwise form on CPU once
    ``vmap`` has put the worlds in front."""
    return v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1]


def only_where(pred: jax.Array, fn: Callable[..., Any], *operands: Any) -> Any:
    """``fn(*operands)`` where the boolean scalar ``pred`` holds, zeros (of ``fn``'s output
    shapes) where it does not, and ``fn`` is not computed at all when ``pred`` is false.

    A ``lax.while_loop`` of at most one iteration. Under ``vmap`` the batched loop runs its body
    once, for the whole batch, if ``pred`` holds for any element, and not at all otherwise
    (``lax.cond`` under ``vmap`` becomes a select that computes both branches for every element
    on every call). The operands travel through the loop and an optimization barrier, so that
    XLA cannot hoist the work out of the loop as loop-invariant; ``fn`` should take the values
    its cost depends on (e.g. the PRNG key) as operands. Nothing flows from the loop to the caller
    but ``fn``'s result, so ``jnp.where(pred, out, other)`` keeps ``other`` differentiable.
    """
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *operands))

    def body(carry):
        pred, ops, _ = carry
        pred, ops = jax.lax.optimization_barrier((pred, ops))
        return jnp.zeros_like(pred), ops, fn(*ops)

    _, _, out = jax.lax.while_loop(
        lambda carry: carry[0], body, (jnp.asarray(pred, bool), operands, zeros)
    )
    return out
