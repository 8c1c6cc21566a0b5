"""Rematerialised transformer blocks whose recomputation waits for the block's output cotangent.

``nn.remat`` keeps only a block's inputs and recomputes its activations in the backward pass,
but nothing in the program ties a recomputation to the moment it is needed: its inputs exist
from the forward pass on. XLA:CPU's memory scheduler is then free to run the recomputations of
many blocks early and keep their activations alive together, and on the paper step it does
(docs/training.md, "Cost of a step": 14.5 GiB of temporaries, a third of them recomputed
``qkv`` projections of blocks whose backward had not started). :func:`call` makes the
dependency explicit: its backward adds ``0 · Σ cotangent`` to the saved inputs before it
recomputes, so block i's recomputation cannot start before block i+1's backward has produced
block i's output cotangent. The same term keeps XLA from merging the recomputation with the
forward pass (``0 · s`` is not folded, for NaN semantics).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

DROPOUT = 'dropout'


def _is_array_tree(value: Any) -> bool:
  leaves = jax.tree.leaves(value)
  return bool(leaves) and all(isinstance(leaf, (jax.Array, np.ndarray)) for leaf in leaves)


def _tied(x: jax.Array, tie: jnp.ndarray) -> jax.Array:
  """``x``, computed from ``tie`` = 0 · Σ cotangent (not finite only where the cotangent is not)."""
  if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
    return jax.random.wrap_key_data(_tied(jax.random.key_data(x), tie),
                                    impl=jax.random.key_impl(x))
  if jnp.issubdtype(x.dtype, jnp.inexact):
    return x + tie.astype(x.dtype)
  return x + (tie != 0).astype(x.dtype)


def call(block: nn.Module, *inputs: jnp.ndarray, rematerialise: bool = True,
         **constants: Any) -> jnp.ndarray:
  """``block(*inputs, **constants)``; with ``rematerialise``, only ``inputs`` and the parameters
  are kept for the backward pass, which recomputes the block once its output's cotangent exists.

  ``inputs`` are the arrays gradients flow to (tokens, a decoder's memory); ``constants`` are
  the rest (RoPE tables, ``train``), closed over. Dropout inside a rematerialised block draws
  its masks from one ``'dropout'`` key taken here, the same in the forward pass and the
  recomputation (the masks differ from the plain block's, not their distribution).
  """
  parent = block.parent
  if not rematerialise or parent.is_initializing():
    return block(*inputs, **constants)
  # Plain JAX below: flax's lifted custom_vjp would close over the caller's key, and a closure
  # over array constants (RoPE tables) would leak them as tracers of the enclosing jit; both
  # are passed in as arguments without a cotangent.
  params = parent.variables['params'][block.name]
  rng = parent.make_rng(DROPOUT) if parent.has_rng(DROPOUT) else None
  arrays = {k: v for k, v in constants.items() if _is_array_tree(v)}
  static = {k: v for k, v in constants.items() if k not in arrays}
  module = block.clone(parent=None)

  def pure(params: Any, rng: jax.Array | None, arrays: dict[str, Any],
           *args: jnp.ndarray) -> jnp.ndarray:
    rngs = {} if rng is None else {DROPOUT: rng}
    return module.apply({'params': params}, *args, rngs=rngs, **arrays, **static)

  def forward(params: Any, rng: jax.Array | None, arrays: dict[str, Any], *args: jnp.ndarray):
    return pure(params, rng, arrays, *args), (params, rng, arrays, args)

  def backward(residuals, cotangent: jnp.ndarray):
    params, rng, arrays, args = residuals
    tie = 0.0 * jnp.sum(cotangent, dtype=jnp.float32)
    params, rng, args = jax.tree.map(lambda a: _tied(a, tie), (params, rng, args))
    _, vjp = jax.vjp(lambda p, *a: pure(p, rng, arrays, *a), params, *args)
    param_cotangent, *input_cotangents = vjp(cotangent)
    return (param_cotangent, None, jax.tree.map(jnp.zeros_like, arrays), *input_cotangents)

  rematerialised = jax.custom_vjp(pure)
  rematerialised.defvjp(forward, backward)
  return rematerialised(params, rng, arrays, *inputs)
