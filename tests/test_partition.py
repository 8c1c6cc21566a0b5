"""Trainable partition (regex labels, optax.partition) and the parameter summary."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import default
from endofast3r_jax.training import optim, partition, summary

PATTERNS = default.get_config().trainable


def _tree():
  """A miniature of the real tree; every leaf has its own shape, to trace it in opt states."""
  z = lambda *s: jnp.full(s, 0.5, jnp.float32)
  return {
      'depth': {
          'backbone': {'layer_0': {'query': {'kernel': z(4, 3), 'bias': z(3),
                                             'adapter': {'lora_a': z(4, 2), 'lora_b': z(2, 3)}}},
                       'pos_embed': z(1, 5, 4)},
          'neck': {'fusion_0': {'residual_2': {'conv1': {'kernel': z(3, 3, 2, 2), 'bias': z(2)},
                                               'conv2': {'kernel': z(3, 3, 2, 2), 'bias': z(2)}}}},
          'head': {'conv3': {'kernel': z(1, 1, 6, 1)}},
      },
      'pose': {
          'patch_embed': {'proj': {'kernel': z(2, 2, 3, 7)}},
          'enc_blocks_0': {'attn': {'qkv': {'kernel': z(7, 21), 'bias': z(21),
                                            'adapter': {'mora_m': z(6, 6)}},
                                    'proj': {'kernel': z(7, 9)}}},
          'decoder_embed': {'kernel': z(7, 8)},
          'dec_norm': {'scale': z(8)},
          'head': {'fc_t': {'kernel': z(8, 3)}},
      },
      'optical_flow': {'encoder': {'conv1': {'kernel': z(5, 5)}}},
      'appearance_flow': {'decoder': {'conv': {'kernel': z(5, 6)}}},
  }


FROZEN = ('depth/backbone/layer_0/query/kernel', 'depth/backbone/layer_0/query/bias',
          'depth/backbone/pos_embed', 'pose/enc_blocks_0/attn/qkv/kernel',
          'pose/enc_blocks_0/attn/qkv/bias', 'pose/enc_blocks_0/attn/proj/kernel',
          'pose/decoder_embed/kernel')


def _flat(tree):
  return {partition.path_str(p): v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_mask_is_a_full_match_of_the_config_patterns():
  mask = _flat(partition.trainable_mask(_tree(), PATTERNS))
  assert sorted(k for k, v in mask.items() if not v) == sorted(FROZEN)
  # Full match, not search: 'neck/.*' alone selects nothing under 'depth/'.
  assert not any(_flat(partition.trainable_mask(_tree(), [r'neck/.*'])).values())
  assert partition.unmatched_patterns(_tree(), [r'neck/.*', r'pose/head/.*']) == (r'neck/.*',)
  with pytest.raises(ValueError, match='not a valid regex'):
    partition.trainable_mask(_tree(), ['depth/('])


def test_partitioned_adam_freezes_bitwise_and_keeps_no_frozen_state():
  params = _tree()
  tx = partition.partition_optimizer(
      optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-2)),
      partition.trainable_mask(params, PATTERNS))
  state = tx.init(params)
  frozen_shapes = {tuple(v.shape) for k, v in _flat(params).items() if k in FROZEN}
  state_shapes = {tuple(x.shape) for x in jax.tree_util.tree_leaves(state) if hasattr(x, 'shape')}
  assert not state_shapes & frozen_shapes

  def loss(p):
    return sum(jnp.sum(jnp.sin(x) * x) for x in jax.tree_util.tree_leaves(p))

  @jax.jit
  def step(p, s):
    updates, s = tx.update(jax.grad(loss)(p), s, p)
    return optax.apply_updates(p, updates), s

  new = params
  for _ in range(4):
    new, state = step(new, state)
  before, after = _flat(params), _flat(new)
  for key in before:
    if key in FROZEN:
      np.testing.assert_array_equal(after[key], before[key], err_msg=key)
    else:
      assert float(jnp.abs(after[key] - before[key]).min()) > 1e-4, key


def test_global_norm_clip_sees_only_trainable_leaves():
  params = {'a': jnp.ones(3), 'frozen': jnp.ones(2)}
  grads = {'a': jnp.full(3, 0.1), 'frozen': jnp.full(2, 1e3)}
  tx = partition.partition_optimizer(optax.chain(optax.clip_by_global_norm(1.0), optax.sgd(1.0)),
                                     partition.trainable_mask(params, ['a']))
  updates, _ = tx.update(grads, tx.init(params), params)
  np.testing.assert_allclose(updates['a'], -grads['a'], rtol=1e-6)  # norm 0.17 < 1: unclipped
  np.testing.assert_array_equal(updates['frozen'], 0.0)


def test_parameter_summary_counts_table_and_json():
  table, stats = summary.parameter_summary(_tree(), PATTERNS)
  json.dumps(stats)
  # depth: query 12 + 3 + adapter 8 + 6, pos_embed 20, two 3x3 2->2 convs 2 x 38, conv3 6.
  assert (stats['depth_total_created'], stats['depth_trainable_created'],
          stats['depth_adapter']) == (12 + 3 + 14 + 20 + 76 + 6, 14 + 76 + 6, 14)
  assert (stats['pose_total'], stats['pose_trainable'], stats['pose_adapter']) == (
      84 + 147 + 21 + 36 + 63 + 56 + 8 + 24, 84 + 36 + 8 + 24, 36)
  assert stats['optical_flow_trainable'] == stats['optical_flow_total'] == 25
  assert stats['trainable'] == stats['depth_trainable_created'] + sum(
      stats[f'{m}_trainable'] for m in summary.MODULES if m != 'depth')
  # The tree has neck/fusion_0/residual_2 but no residual_1: the paper's count adds its size.
  assert stats['depth_trainable'] == stats['depth_trainable_created'] + 76
  assert stats['depth_total'] == stats['depth_total_created'] + 76
  assert stats['unmatched_patterns'] == []
  lines = table.splitlines()
  assert lines[0].split() == ['module', 'total', 'trainable', 'adapter', 'trainable', '%']
  assert any(line.split()[:3] == ['enc_blocks_*', '267', '36'] for line in lines)
  assert 'refinenet4' in table


def _numpy_adam(grads, lr, b1=0.9, b2=0.999, eps=1e-8):
  """Adam's updates for a sequence of gradients of one leaf, written out."""
  m, v, out = 0.0, 0.0, []
  for t, g in enumerate(grads, start=1):
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    out.append(-lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps))
  return out


def test_held_leaves_wait_while_their_adam_moments_accumulate():
  """optim.hold_steps: the held network's trainable leaves get zero updates for the first
  `steps` updates, then Adam's update from moments that saw every gradient; the others
  train from the first update; frozen leaves stay frozen."""
  params = _tree()
  mask = partition.trainable_mask(params, PATTERNS)
  hold = partition.trainable_mask(params, PATTERNS.depth)
  tx = optim.phase_optimizer(mask, None, 1e-2, holds=((hold, 2),))
  state = tx.init(params)
  rng = np.random.default_rng(0)
  grads = [jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params)
           for _ in range(4)]
  updates = []
  for g in grads:
    u, state = tx.update(g, state, params)
    updates.append(_flat(u))
  held = [k for k, m in _flat(hold).items() if m and _flat(mask)[k]]
  assert held and all(k.startswith('depth/') for k in held)
  for key, trainable in _flat(mask).items():
    expected = _numpy_adam([np.asarray(_flat(g)[key], np.float64) for g in grads], 1e-2)
    if not trainable:
      expected = [np.zeros_like(e) for e in expected]
    elif key in held:
      expected = [np.zeros_like(e) for e in expected[:2]] + expected[2:]
    for t in range(4):
      np.testing.assert_allclose(updates[t][key], expected[t], rtol=1e-4, atol=1e-7,
                                 err_msg=f'{key} update {t}')


def test_phase_holds_read_the_networks_patterns():
  config = default.get_config()
  assert optim.phase_holds(config) == {'flow': (), 'main': ()}
  config.optim.hold_steps.depth = 100
  config.optim.hold_steps.optical_flow = 5
  assert optim.phase_holds(config) == {'flow': ((tuple(config.trainable.optical_flow), 5),),
                                       'main': ((tuple(config.trainable.depth), 100),)}
  config.optim.hold_steps.pose = -1
  with pytest.raises(ValueError, match='optim.hold_steps.pose'):
    optim.phase_holds(config)
