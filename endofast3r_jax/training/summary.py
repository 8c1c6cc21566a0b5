"""Parameter counts of the four networks under the trainable partition (``train.py --summary``).

``parameter_summary(params, patterns)`` takes the full tree ``{'depth', 'pose', 'optical_flow',
'appearance_flow'}`` (arrays or the ``jax.ShapeDtypeStruct``s of ``jax.eval_shape``, so no
compute is needed) and returns a printable table plus a JSON-able dict:

- ``{module}_total``, ``{module}_trainable``, ``{module}_adapter`` (leaves under ``adapter/``)
  for each top-level module, and ``total``, ``trainable``, ``adapter`` over all of them;
- ``depth_total`` / ``depth_trainable`` count the depth model the way the paper's Table 1 does
  (2.93 M trainable, 11.7 %): they include the checkpoint's refinenet4 ``resConfUnit1``
  (:func:`unused_checkpoint_params`), which the reference optimizer holds as trainable but no
  forward pass uses, so this model does not create it. ``depth_total_created`` /
  ``depth_trainable_created`` count only the parameters this model creates and updates;
  ``total`` / ``trainable`` / ``adapter`` sum what is created;
- ``unmatched_patterns``: trainable patterns that select nothing (usually a config typo).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import jax

from endofast3r_jax.adapters import ADAPTER
from endofast3r_jax.training import partition

MODULES = ('depth', 'pose', 'optical_flow', 'appearance_flow')


def unused_checkpoint_params(depth_params: Mapping[str, Any]) -> int:
  """Size of the DPT checkpoint's refinenet4 ``resConfUnit1`` that this model does not create.

  The deepest fusion block gets a single input, so its first residual unit never runs (HF and
  the original). The checkpoint still holds it and the reference optimizer holds it as trainable
  (the neck is never frozen), so the paper's count includes it. It has the shapes of the same
  block's second unit (``neck/fusion_0/residual_2``); 0 when the tree has no such block.
  """
  fusion = depth_params.get('neck', {}).get('fusion_0', {})
  if 'residual_2' not in fusion or 'residual_1' in fusion:
    return 0
  return partition.count(fusion['residual_2'])


def _group(name: str) -> str:
  """Block stacks collapse into one row: enc_blocks_7 -> enc_blocks_*."""
  return re.sub(r'_\d+$', '_*', name)


def _counts(tree: Any, patterns: partition.Patterns, prefix: str) -> tuple[int, int, int]:
  wrapped = {prefix: tree}
  mask = partition.trainable_mask(wrapped, patterns)
  flat, _ = jax.tree_util.tree_flatten_with_path(wrapped)
  total = trainable = adapter = 0
  for (path, leaf), is_trainable in zip(flat, jax.tree_util.tree_leaves(mask)):
    n = partition.count(leaf)
    total += n
    trainable += n if is_trainable else 0
    adapter += n if ADAPTER in partition.path_str(path).split('/') else 0
  return total, trainable, adapter


def parameter_summary(params: Mapping[str, Any],
                      patterns: partition.Patterns) -> tuple[str, dict[str, Any]]:
  """(table, counts) for the params tree under the trainable ``patterns`` (``config.trainable``)."""
  modules = [m for m in MODULES if m in params] + sorted(m for m in params if m not in MODULES)
  stats: dict[str, Any] = {}
  rows = []
  for module in modules:
    total, trainable, adapter = _counts(params[module], patterns, module)
    stats.update({f'{module}_total': total, f'{module}_trainable': trainable,
                  f'{module}_adapter': adapter})
    rows.append((module, total, trainable, adapter))
    children: dict[str, list[tuple[int, int, int]]] = {}
    if isinstance(params[module], Mapping):
      for child, sub in params[module].items():
        children.setdefault(_group(child), []).append(
            _counts({child: sub}, patterns, module))
    for group, parts in children.items():
      rows.append(('  ' + group, *(sum(p[i] for p in parts) for i in range(3))))
  for key in ('total', 'trainable', 'adapter'):
    stats[key] = sum(stats[f'{m}_{key}'] for m in modules)
  rows.append(('all', stats['total'], stats['trainable'], stats['adapter']))

  notes = []
  if 'depth' in params:
    unused = unused_checkpoint_params(params['depth'])
    stats['depth_total_created'] = stats['depth_total']
    stats['depth_trainable_created'] = stats['depth_trainable']
    stats['depth_total'] += unused
    stats['depth_trainable'] += unused
    if unused:
      notes.append(f'depth as the paper counts it (depth_total/depth_trainable): '
                   f'{stats["depth_trainable"]:,} trainable of {stats["depth_total"]:,} '
                   f'({100 * stats["depth_trainable"] / stats["depth_total"]:.1f} %), incl. '
                   f'{unused:,} in the checkpoint\'s refinenet4 resConfUnit1, which no forward '
                   'pass uses and this model does not create')
  stats['unmatched_patterns'] = list(partition.unmatched_patterns(params, patterns))
  if stats['unmatched_patterns']:
    notes.append(f'patterns matching no parameter: {stats["unmatched_patterns"]}')
  return _table(rows, notes), stats


def _table(rows: list[tuple[str, int, int, int]], notes: list[str]) -> str:
  header = ('module', 'total', 'trainable', 'adapter', 'trainable %')
  lines = [(name, f'{t:,}', f'{tr:,}', f'{ad:,}', f'{100 * tr / t:.1f}' if t else '-')
           for name, t, tr, ad in rows]
  widths = [max(len(r[i]) for r in [header, *lines]) for i in range(len(header))]
  fmt = lambda r: '  '.join([r[0].ljust(widths[0])] + [c.rjust(w) for c, w in
                                                        zip(r[1:], widths[1:])])
  rule = '-' * len(fmt(header))
  return '\n'.join([fmt(header), rule, *(fmt(r) for r in lines[:-1]), rule, fmt(lines[-1]),
                    *notes])


def depth_and_pose_shapes(config: Any) -> dict[str, Any]:
  """Parameter shapes of the depth and pose networks of ``config`` (``jax.eval_shape``)."""
  import jax.numpy as jnp

  from endofast3r_jax.models.depth_anything import depth_model_from_config
  from endofast3r_jax.models.reloc3r import pose_model_from_config

  key = jax.random.PRNGKey(0)
  image = jnp.zeros((1, config.data.height, config.data.width, 3))
  pose_image = jnp.zeros((1, config.model.pose.image_height, config.model.pose.image_width, 3))
  depth = depth_model_from_config(config.model.depth)
  pose = pose_model_from_config(config.model.pose)
  return {'depth': jax.eval_shape(depth.init, key, image)['params'],
          'pose': jax.eval_shape(pose.init, key, pose_image, pose_image)['params']}


def ablation_table(config_paths: list[str]) -> str:
  """A markdown table of the adapter and trainable counts of each config file (depth, pose)."""
  import importlib.util

  rows = ['| config | kind | depth adapter | depth trainable (as the paper counts) '
          '| pose adapter | pose trainable |', '|---|---|---:|---:|---:|---:|']
  for path in config_paths:
    spec = importlib.util.spec_from_file_location('_summary_config', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config()
    _, s = parameter_summary(depth_and_pose_shapes(config), config.trainable)
    rows.append(f'| `{path}` | {config.model.depth.adapter.kind} | {s["depth_adapter"]:,} '
                f'| {s["depth_trainable_created"]:,} ({s["depth_trainable"]:,}) '
                f'| {s["pose_adapter"]:,} | {s["pose_trainable"]:,} |')
  return '\n'.join(rows)


if __name__ == '__main__':
  import sys

  print(ablation_table(sys.argv[1:]))
