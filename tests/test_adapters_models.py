"""Adapters inside the real depth and pose networks: parameter counts (jax.eval_shape, no compute),
placement, and merging into the adapter-free architecture."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import scared
from configs.default import DEPTH_RANKS, POSE_DECODER_RANKS, POSE_ENCODER_RANKS
from configs.ablations import domora, dora, mora, vector_lora
from endofast3r_jax import adapters
from endofast3r_jax.models.depth_anything import depth_model_from_config
from endofast3r_jax.models.endofast3r import build_model
from endofast3r_jax.models.reloc3r import pose_model_from_config
from endofast3r_jax.training import partition
from endofast3r_jax.training.summary import parameter_summary

KEY = jax.random.PRNGKey(0)


def _shapes(config):
  depth = depth_model_from_config(config.model.depth)
  pose = pose_model_from_config(config.model.pose)
  h, w = config.model.pose.image_height, config.model.pose.image_width
  return {
      'depth': jax.eval_shape(depth.init, KEY, jnp.zeros((1, 256, 320, 3)))['params'],
      'pose': jax.eval_shape(pose.init, KEY, jnp.zeros((1, h, w, 3)),
                             jnp.zeros((1, h, w, 3)))['params'],
  }


def test_scared_counts_match_the_paper_and_the_reference():
  config = scared.get_config()
  params = _shapes(config)
  _, stats = parameter_summary(params, config.trainable)
  assert stats['depth_adapter'] == 205_280  # docs/adapters.md
  assert stats['pose_adapter'] == 1_945_828
  # Neck + head (2,728,513 in HF, minus the never-used refinenet4 unit 73,856) + adapters.
  assert stats['depth_trainable_created'] == 2_859_937
  assert stats['depth_trainable'] == 2_933_793  # the paper's 2.93 M
  assert round(100 * stats['depth_trainable'] / stats['depth_total'], 1) == 11.7
  # Pose: adapters + patch_embed (787,456) + dec_norm (1,536) + the Reloc3rX head.
  flat = {partition.path_str(p): x for p, x in
          jax.tree_util.tree_flatten_with_path(params['pose'])[0]}
  head = sum(int(np.prod(x.shape)) for k, x in flat.items() if k.startswith('head/'))
  assert stats['pose_trainable'] == 1_945_828 + 787_456 + 1_536 + head
  adapted = {k.split('/adapter/')[0] for k in flat if '/adapter/' in k}
  assert adapted == {f'enc_blocks_{i}/attn/qkv' for i in range(24)} | {
      f'dec_blocks_{i}/attn/qkv' for i in range(12)}


def _adapter_formula(kind, d_in, d_out, ranks, per_block):
  """(d_in + d_out) r for A and B, 2 d_out for m and the bias (DoRA), r^2 for M (MoRA)."""
  lora = kind in ('vector_lora', 'dora', 'domora')
  extra = 2 * d_out if kind in ('dora', 'domora') else 0
  square = kind in ('mora', 'domora')
  return per_block * sum(lora * ((d_in + d_out) * r + extra) + square * r * r for r in ranks)


@pytest.mark.slow
@pytest.mark.parametrize('module', [vector_lora, dora, mora, domora])
def test_ablation_counts(module):
  """The docs/adapters.md table: adapter parameters of each Table 2 row."""
  config = module.get_config()
  kind = config.model.depth.adapter.kind
  _, stats = parameter_summary(_shapes(config), config.trainable)
  assert stats['depth_adapter'] == _adapter_formula(kind, 384, 384, DEPTH_RANKS, 2)
  assert stats['pose_adapter'] == (
      _adapter_formula(kind, 1024, 3072, POSE_ENCODER_RANKS, 1)
      + _adapter_formula(kind, 768, 2304, POSE_DECODER_RANKS, 1))
  assert stats['depth_trainable_created'] == stats['depth_adapter'] + 2_654_657  # neck + head


def _random_params(model, x, seed):
  """Random values in every leaf, adapters included (a 'trained' model) without running init,
  whose XLA compile is the slow part of a small model."""
  shapes = jax.eval_shape(model.init, KEY, x)['params']
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: jnp.asarray(0.1 * rng.standard_normal(s.shape), jnp.float32),
                      shapes)


def _tiny_depth_config(kind):
  config = scared.get_config()
  d = config.model.depth
  d.width, d.depth, d.num_heads, d.features = 48, 4, 2, 16
  d.out_channels, d.out_indices = (8, 16, 24, 24), (0, 1, 2, 3)
  d.adapter.kind, d.adapter.ranks = kind, (6, 4, 2, 2)
  return d


def test_merged_depth_model_equals_adapted_one():
  x = jax.random.uniform(KEY, (1, 28, 42, 3))
  adapted = depth_model_from_config(_tiny_depth_config('domora'))
  params = _random_params(adapted, x, seed=1)
  plain = depth_model_from_config(_tiny_depth_config('none'))
  merged = adapters.merge_adapters(params)
  assert jax.tree.structure(merged) == jax.tree.structure(
      jax.eval_shape(plain.init, KEY, x)['params'])
  y = jax.jit(adapted.apply)({'params': params}, x)
  y_merged = jax.jit(plain.apply)({'params': merged}, x)
  for a, b in zip(y, y_merged):
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize('fence', (False, True))
def test_precision_gradient_fence_reaches_every_adapter(fence):
  config = scared.get_config()
  config.precision.gradient_fence = fence
  model = build_model(config)
  specs = model.depth.adapters + model.pose.enc_adapters + model.pose.dec_adapters
  assert len(specs) == 12 + 24 + 12
  assert all(spec.gradient_fence is fence for spec in specs)
