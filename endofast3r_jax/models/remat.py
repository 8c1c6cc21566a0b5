"""Rematerialised transformer blocks whose recomputation waits for the block's output cotangent.

``nn.remat`` keeps only a block's inputs and recomputes its activations in the backward pass,
but nothing in the program ties a recomputation to the moment it is needed: its inputs exist
from the forward pass on. On the paper step XLA:CPU's scheduler ran the recomputed ``qkv``
projections of many blocks early and kept them alive together. Tying the inputs alone was not
enough: XLA then merged the recomputation's parameter-only values (activation-sized bias
broadcasts, which YNNPACK's dot fusions take as full arrays) with the forward pass's and kept
one per block from the forward pass to the backward (docs/training.md, "Cost of a step":
14.48 → 7.05 GiB of temporaries).

:func:`call` makes the dependency explicit. Its backward recomputes the block from its saved
inputs, parameters and dropout key each plus ``0 · Σ cotangent`` (not folded, for NaN
semantics), so block i's recomputation cannot start before block i+1's backward has produced
block i's output cotangent, and nothing in it equals a forward-pass value. It differentiates
only the parameters and inputs that carry a gradient (symbolic zeros), as JAX would.

:func:`call_sequence` applies a stack of blocks, each run of neighbouring equal blocks as one
loop over their stacked parameters (``precision.loop_blocks``), rematerialised or not.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.custom_derivatives import CustomVJPPrimal, SymbolicZero
import numpy as np

DROPOUT = 'dropout'


def _is_array_tree(value: Any) -> bool:
  leaves = jax.tree.leaves(value)
  return bool(leaves) and all(isinstance(leaf, (jax.Array, np.ndarray)) for leaf in leaves)


def _is_primal(x: Any) -> bool:
  return isinstance(x, CustomVJPPrimal)


def _kept(values: Sequence[Any], keep: Sequence[bool]) -> list[Any]:
  return [v for v, k in zip(values, keep) if k]


def _filled(kept: Sequence[Any], others: Sequence[Any], keep: Sequence[bool]) -> list[Any]:
  """The inverse of :func:`_kept`: ``kept`` where ``keep`` is set, ``others`` elsewhere."""
  kept = iter(kept)
  return [next(kept) if k else other for other, k in zip(others, keep)]


def _tied(x: jax.Array, tie: jnp.ndarray) -> jax.Array:
  """``x``, computed from ``tie`` = 0 · Σ cotangent (not finite only if the cotangent is not)."""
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
  the rest (RoPE tables, ``train``), which get no gradient. Dropout inside the block draws its
  masks from one ``'dropout'`` key taken here from the caller, so they do not depend on
  ``rematerialise``: the forward pass and the recomputation use the same masks.
  """
  parent = block.parent
  if parent.is_initializing():
    return block(*inputs, **constants)
  arrays, static = _split_constants(constants)
  body = (_rematerialised if rematerialise else _pure)(block, static)
  return body(parent.variables['params'][block.name], _dropout_key(parent), arrays, *inputs)


def _alone(x: jnp.ndarray) -> tuple[jnp.ndarray]:
  return (x,)


def call_sequence(blocks: Sequence[nn.Module], x: jnp.ndarray, *, train: bool,
                  rematerialise: bool = True, loop: bool = True,
                  feed: Callable[[jnp.ndarray], tuple[jnp.ndarray, ...]] = _alone,
                  **constants: Any) -> jnp.ndarray:
  """``x`` through ``blocks`` in order, block i taking ``feed(x)`` (default ``(x,)``) and
  ``train``.

  In training, each run of consecutive blocks with the same definition (a DoMoRA rank shared
  by neighbours) is one ``lax.scan`` over their parameters, stacked as the step runs: the
  program holds one copy of the block for the run, not one per block, which the compile and
  the persistent cache's load grow with (docs/training.md, "Blocks as loops"). A block alone
  goes through :func:`call`; a loop's body is :func:`call`'s, with the same dropout key per
  block, so the values and masks depend on neither ``rematerialise`` nor ``loop``. A plain
  loop's body keeps only its matmul outputs for the backward (:func:`_saving_dots`).
  ``loop=False`` unrolls each scan: the same computation as one program per block, whose XLA
  cost analysis counts every block (it counts a loop's body once).

  With ``train=False`` (inference, validation) the blocks run one by one: the unrolled program
  ran Depth Anything V2 Small 3-6 % faster than the looped one at 1x256x320 on CPU.
  """
  if not blocks:
    return x
  parent = blocks[0].parent
  if parent.is_initializing() or not train:
    for block in blocks:
      x = call(block, *feed(x), rematerialise=rematerialise, train=train, **constants)
    return x
  arrays, static = _split_constants({'train': train, **constants})
  for run in _runs_of_equal_blocks(blocks):
    if len(run) == 1:
      x = call(run[0], *feed(x), rematerialise=rematerialise, train=train, **constants)
      continue
    body = _rematerialised(run[0], static) if rematerialise else _saving_dots(run[0], static)
    params = [parent.variables['params'][block.name] for block in run]
    keys = [_dropout_key(parent) for _ in run]

    def step(x: jnp.ndarray, per_block: tuple[Any, Any]) -> tuple[jnp.ndarray, None]:
      block_params, key = per_block
      return body(block_params, key, arrays, *feed(x)), None

    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *params)
    x, _ = jax.lax.scan(step, x, (stacked, None if keys[0] is None else jnp.stack(keys)),
                        unroll=1 if loop else len(run))
  return x


def _definition(block: nn.Module) -> tuple[Any, ...]:
  return (type(block),) + tuple(getattr(block, field.name) for field in dataclasses.fields(block)
                                if field.name not in ('parent', 'name'))


def _runs_of_equal_blocks(blocks: Sequence[nn.Module]) -> list[list[nn.Module]]:
  runs: list[list[nn.Module]] = []
  for block in blocks:
    if runs and _definition(runs[-1][0]) == _definition(block):
      runs[-1].append(block)
    else:
      runs.append([block])
  return runs


def _split_constants(constants: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
  """The array constants (passed to the custom VJP as arguments) and the static rest."""
  arrays = {k: v for k, v in constants.items() if _is_array_tree(v)}
  return arrays, {k: v for k, v in constants.items() if k not in arrays}


def _dropout_key(parent: nn.Module) -> jax.Array | None:
  return parent.make_rng(DROPOUT) if parent.has_rng(DROPOUT) else None


def _pure(block: nn.Module, static: dict[str, Any]) -> Callable[..., jnp.ndarray]:
  """``block`` as the pure function ``f(params, rng, arrays, *inputs)``."""
  module = block.clone(parent=None)

  def pure(params: Any, rng: jax.Array | None, arrays: dict[str, Any],
           *args: jnp.ndarray) -> jnp.ndarray:
    rngs = {} if rng is None else {DROPOUT: rng}
    return module.apply({'params': params}, *args, rngs=rngs, **arrays, **static)

  return pure


def _saving_dots(block: nn.Module, static: dict[str, Any]) -> Callable[..., jnp.ndarray]:
  """:func:`_pure` ``block`` that keeps only its matmul outputs for the backward pass.

  A loop's residuals are its outputs, one stacked array per value, so XLA cannot fuse the
  elementwise ones into the backward as it does in an unrolled program: a plain loop keeps
  every intermediate and needs more memory than the blocks one by one. Keeping the dot outputs
  alone and recomputing the elementwise rest is what those fusions do (docs/training.md,
  "Plain blocks as loops")."""
  return jax.checkpoint(_pure(block, static), policy=jax.checkpoint_policies.dots_saveable,
                        prevent_cse=False)


def _rematerialised(block: nn.Module, static: dict[str, Any]) -> Callable[..., jnp.ndarray]:
  """:func:`_pure` ``block`` whose backward recomputes it (module docstring)."""
  # Plain JAX below: flax's lifted custom_vjp would close over the caller's key, and a closure
  # over array constants (RoPE tables) would leak them as tracers of the enclosing jit; both
  # are passed in as arguments without a cotangent.
  pure = _pure(block, static)

  perturbed: dict[str, list[bool]] = {}  # which params and inputs carry a gradient, set by forward

  def forward(params: Any, rng: Any, arrays: Any, *args: Any):
    perturbed['params'] = [leaf.perturbed for leaf in jax.tree.leaves(params, is_leaf=_is_primal)]
    perturbed['args'] = [arg.perturbed for arg in args]
    params, rng, arrays, args = jax.tree.map(lambda leaf: leaf.value, (params, rng, arrays, args),
                                             is_leaf=_is_primal)
    return pure(params, rng, arrays, *args), (params, rng, arrays, args)

  def backward(residuals, cotangent: jnp.ndarray):
    params, rng, arrays, args = residuals
    none = lambda tree: jax.tree.map(lambda _: None, tree)
    if isinstance(cotangent, SymbolicZero):
      return (none(params), None, none(arrays), *none(args))
    tie = 0.0 * jnp.sum(cotangent, dtype=jnp.float32)
    params, rng, args = jax.tree.map(lambda a: _tied(a, tie), (params, rng, args))
    leaves, treedef = jax.tree.flatten(params)

    def of_perturbed(trained: list[jnp.ndarray], inputs: list[jnp.ndarray]) -> jnp.ndarray:
      merged = _filled(trained, leaves, perturbed['params'])
      return pure(jax.tree.unflatten(treedef, merged), rng, arrays,
                  *_filled(inputs, args, perturbed['args']))

    _, vjp = jax.vjp(of_perturbed, _kept(leaves, perturbed['params']),
                     _kept(args, perturbed['args']))
    param_cotangents, input_cotangents = vjp(cotangent)
    param_cotangent = jax.tree.unflatten(
        treedef, _filled(param_cotangents, [None] * len(leaves), perturbed['params']))
    inputs_cotangent = _filled(input_cotangents, [None] * len(args), perturbed['args'])
    return (param_cotangent, None, none(arrays), *inputs_cotangent)

  rematerialised = jax.custom_vjp(pure)
  rematerialised.defvjp(forward, backward, symbolic_zeros=True)
  return rematerialised
