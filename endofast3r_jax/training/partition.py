"""The trainable partition: regexes over '/'-joined parameter paths select what an optimizer moves.

A leaf is trainable when any pattern *fully* matches its path (``re.fullmatch``), e.g.
``depth/backbone/encoder/layer_3/attention/query/adapter/lora_a`` matches ``depth/.*/adapter/.*``.
Everything else is frozen: one mask (:func:`trainable_mask`) stops their gradient in the step,
and :func:`partition_optimizer` gives them a zero update and no optimizer state
(``optax.partition`` + ``optax.set_to_zero``). ``optax.masked`` alone would not do: it passes the
raw gradient through as the update of the unmasked leaves (docs/adapters.md).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import jax
import optax

TRAINABLE = 'trainable'
FROZEN = 'frozen'

Patterns = str | Sequence[str] | Mapping[str, Sequence[str]]


def path_str(path: Sequence[Any]) -> str:
  """A jax key path as 'a/b/c' (dict keys, attribute names and sequence indices)."""
  parts = []
  for key in path:
    if isinstance(key, jax.tree_util.DictKey):
      parts.append(str(key.key))
    elif isinstance(key, jax.tree_util.GetAttrKey):
      parts.append(key.name)
    elif isinstance(key, jax.tree_util.SequenceKey):
      parts.append(str(key.idx))
    else:
      parts.append(str(key))
  return '/'.join(parts)


def flatten_patterns(patterns: Patterns) -> tuple[str, ...]:
  """One pattern, a sequence of them, or ``config.trainable`` (a mapping of group -> patterns)."""
  if isinstance(patterns, str):
    return (patterns,)
  if isinstance(patterns, Mapping) or hasattr(patterns, 'items'):  # incl. ml_collections
    return tuple(p for _, group in patterns.items() for p in flatten_patterns(group))
  return tuple(patterns)


def _compile(patterns: Patterns) -> list[re.Pattern]:
  compiled = []
  for p in flatten_patterns(patterns):
    try:
      compiled.append(re.compile(p))
    except re.error as e:
      raise ValueError(f'trainable pattern {p!r} is not a valid regex: {e}') from e
  return compiled


def trainable_mask(params: Any, patterns: Patterns) -> Any:
  """A bool pytree shaped like ``params``: True where some pattern fully matches the path."""
  compiled = _compile(patterns)
  return jax.tree_util.tree_map_with_path(
      lambda path, _: any(c.fullmatch(path_str(path)) for c in compiled), params)


def unmatched_patterns(params: Any, patterns: Patterns) -> tuple[str, ...]:
  """The patterns that select no leaf of ``params`` (usually a typo in the config)."""
  paths = [path_str(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
  return tuple(p for p, c in zip(flatten_patterns(patterns), _compile(patterns))
               if not any(c.fullmatch(s) for s in paths))


def partition_optimizer(tx: optax.GradientTransformation,
                        mask: Any) -> optax.GradientTransformation:
  """``tx`` on the leaves where ``mask`` is True; zero update and no state on the others.

  Anything inside ``tx`` that reduces over the tree (e.g. ``clip_by_global_norm``) sees only
  the trainable leaves, like torch's ``clip_grad_norm_`` over the optimizer's parameters.
  """
  labels = jax.tree_util.tree_map(lambda t: TRAINABLE if t else FROZEN, mask)
  return optax.partition({TRAINABLE: tx, FROZEN: optax.set_to_zero()}, labels)


def count(params: Any, mask: Any | None = None) -> int:
  """Number of scalars in ``params`` (arrays or ShapeDtypeStructs), optionally where ``mask``."""
  leaves = jax.tree_util.tree_leaves(params)
  sizes = [_size(x) for x in leaves]
  if mask is None:
    return sum(sizes)
  return sum(s for s, m in zip(sizes, jax.tree_util.tree_leaves(mask)) if m)


def _size(x: Any) -> int:
  n = 1
  for d in getattr(x, 'shape', ()):
    n *= int(d)
  return n


def trainable_paths(params: Any, patterns: Patterns) -> Iterable[str]:
  """The '/'-joined paths of the trainable leaves, in tree order."""
  flat, _ = jax.tree_util.tree_flatten_with_path(trainable_mask(params, patterns))
  return [path_str(p) for p, t in flat if t]
