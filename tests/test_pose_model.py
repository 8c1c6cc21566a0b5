"""Reloc3r module behaviour: config builder, adapters, symmetry, remat and bfloat16."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import torch
from flax import traverse_util

from configs import default
from endofast3r_jax import adapters as A
from endofast3r_jax.models.reloc3r import Reloc3r, pose_model_from_config
from endofast3r_jax.weights.reloc3r import reloc3r_variables_from_state_dict
from tests.pose_torch_reference import TorchReloc3r, randomize_

TINY = dict(enc_width=64, enc_depth=2, enc_heads=4, dec_width=32, dec_depth=2, dec_heads=2,
            head_width=32)
SMALLER = dict(TINY, enc_depth=1, dec_depth=1)




@pytest.fixture(scope='module')
def variables():
  """Random weights for ``SMALLER`` through the importer (cheaper than compiling an init)."""
  sd = randomize_(TorchReloc3r('reloc3r', **SMALLER), seed=2)
  return reloc3r_variables_from_state_dict(Reloc3r(head='reloc3r', **SMALLER), sd)


def _tiny_pose_config(kind: str) -> ml_collections.ConfigDict:
  cfg = default.get_config().model.pose
  cfg.update(TINY)
  for name, depth in (('adapter_encoder', 2), ('adapter_decoder', 2)):
    cfg[name] = default.adapter_config(kind, (4,) * depth)
  return cfg


@pytest.fixture(scope='module')
def views():
  rng = np.random.default_rng(0)
  return tuple(jnp.asarray(rng.uniform(-1, 1, (2, 32, 48, 3)), jnp.float32) for _ in range(2))


def test_from_config_with_domora_matches_reference_at_init(views):
  """Zero-initialised DoMoRA leaves leave the loaded network exactly Reloc3r."""
  cfg = _tiny_pose_config('domora')
  cfg.head = 'reloc3r'
  model = pose_model_from_config(cfg)
  torch_model = TorchReloc3r('reloc3r', **TINY).eval()
  sd = randomize_(torch_model, seed=5)
  variables = reloc3r_variables_from_state_dict(model, sd)
  flat = traverse_util.flatten_dict(variables['params'], sep='/')
  adapted = sorted({k.split('/adapter/')[0] for k in flat if '/adapter/' in k})
  assert adapted == ['dec_blocks_0/attn/qkv', 'dec_blocks_1/attn/qkv',
                     'enc_blocks_0/attn/qkv', 'enc_blocks_1/attn/qkv']
  with torch.no_grad():
    ref = torch_model(*(torch.from_numpy(np.array(v)).permute(0, 3, 1, 2) for v in views))
  out = jax.jit(model.apply, static_argnames='train')(variables, *views, train=True,
                                                      rngs={'dropout': jax.random.PRNGKey(1)})
  np.testing.assert_allclose(np.asarray(out['tokens'][1]), ref[1].numpy(), atol=2e-5)
  np.testing.assert_allclose(np.asarray(out['pose']), ref[2].numpy(), atol=2e-5)


def test_from_config_rejects_rank_list_of_wrong_length():
  cfg = _tiny_pose_config('none')
  cfg.adapter_encoder = default.adapter_config('none', (4, 4, 4))
  with pytest.raises(ValueError, match='3 entries for 2 blocks'):
    pose_model_from_config(cfg)


def test_swapping_views_swaps_tokens(views, variables):
  """One shared decoder, updated symmetrically: f(v2, v1) tokens = f(v1, v2) tokens swapped."""
  model = Reloc3r(head='reloc3r', **SMALLER)
  apply = jax.jit(model.apply)
  a, b = apply(variables, *views), apply(variables, views[1], views[0])
  np.testing.assert_allclose(np.asarray(a['tokens'][0]), np.asarray(b['tokens'][1]), atol=1e-6)
  np.testing.assert_allclose(np.asarray(a['tokens'][1]), np.asarray(b['tokens'][0]), atol=1e-6)


def _flops(fn, *args) -> float:
  cost = jax.jit(fn).lower(*args).compile().cost_analysis()
  return float((cost[0] if isinstance(cost, (list, tuple)) else cost)['flops'])


def test_pair_poses_encode_each_view_once_and_equal_the_pair_api(views, variables):
  """Four pairs of three distinct views, each view encoded once: the poses and tokens of the
  pair API on the gathered views. Without tokens (view 1's last decoder layer skipped) the
  poses are the same, and XLA counts fewer FLOPs at each step.

  XLA:CPU's matmuls round by their row count, so the values are compared with the distinct
  views padded to the 2 x 4 rows that the pair API encodes (on this project's machine every
  output is then the same to the bit; unpadded, the 3 rows' encoding differed by 4.5e-6 at
  |tokens| <= 3.3 on one CPU and by less than 1e-6 on another)."""
  model = Reloc3r(head='reloc3r', **SMALLER)
  distinct = jnp.concatenate([views[0], views[1][:1]])
  first, second = (0, 1, 2, 0), (2, 2, 0, 1)
  gathered = distinct[np.array(first)], distinct[np.array(second)]
  pair_api = lambda v: model.apply(v, *gathered)
  pairs = lambda frames, tokens: lambda v: model.apply(v, frames, first, second, tokens=tokens,
                                                       method=Reloc3r.pair_poses)
  padded = jnp.concatenate([distinct, jnp.zeros((5,) + distinct.shape[1:])])
  ref, full, lean = (jax.jit(f)(variables) for f in (
      pair_api, pairs(padded, True), pairs(padded, False)))
  assert set(lean) == {'pose'}
  for ours, expected in zip(full['tokens'], ref['tokens']):
    np.testing.assert_allclose(np.asarray(ours), np.asarray(expected), atol=1e-6)
  np.testing.assert_allclose(np.asarray(full['pose']), np.asarray(ref['pose']), atol=1e-6)
  np.testing.assert_allclose(np.asarray(lean['pose']), np.asarray(full['pose']), atol=1e-6)
  flops = [_flops(f, variables) for f in (pair_api, pairs(distinct, True),
                                          pairs(distinct, False))]
  assert flops[0] > flops[1] > flops[2], flops


def test_remat_gives_same_values_and_gradients(views, variables):
  plain = Reloc3r(head='reloc3r', **SMALLER)
  remat = Reloc3r(head='reloc3r', remat=True, **SMALLER)

  def loss(model):
    def fn(params):
      out = model.apply({'params': params}, *views, train=True)
      return jnp.sum(out['pose'][:, :3, 3]) + jnp.mean(out['tokens'][1] ** 2)
    return jax.jit(jax.value_and_grad(fn))(variables['params'])

  (v0, g0), (v1, g1) = loss(plain), loss(remat)
  np.testing.assert_allclose(v0, v1, rtol=1e-6)
  for x, y in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6, rtol=1e-5)


def test_bfloat16_compute_keeps_float32_params_and_head(views, variables):
  model32 = Reloc3r(head='reloc3r', **SMALLER)
  model16 = Reloc3r(head='reloc3r', dtype=jnp.bfloat16, **SMALLER)
  shapes16 = jax.eval_shape(model16.init, jax.random.PRNGKey(0), *views)
  assert {x.dtype for x in jax.tree.leaves(shapes16)} == {jnp.dtype(jnp.float32)}
  out32 = jax.jit(model32.apply)(variables, *views)
  out16 = jax.jit(model16.apply)(variables, *views)
  assert out16['tokens'][1].dtype == jnp.bfloat16 and out16['pose'].dtype == jnp.float32
  ref = np.asarray(out32['tokens'][1])
  err = np.max(np.abs(np.asarray(out16['tokens'][1], np.float32) - ref))
  assert err < 0.05 * np.max(np.abs(ref))


def test_rejects_bad_inputs(views):
  model = Reloc3r(head='reloc3r', **SMALLER)
  with pytest.raises(ValueError, match='multiple of 16'):
    jax.eval_shape(model.init, jax.random.PRNGKey(0), views[0][:, :30], views[1][:, :30])
  with pytest.raises(AssertionError):
    jax.eval_shape(model.init, jax.random.PRNGKey(0), views[0], views[1][:, :16])
  pairs = lambda first, second: jax.eval_shape(
      lambda: model.init(jax.random.PRNGKey(0), views[0], first, second,
                         method=Reloc3r.pair_poses))
  with pytest.raises(ValueError, match='out of range for 2 views'):
    pairs((0, 2), (1, 0))
  with pytest.raises(ValueError, match='equal-length'):
    pairs((0, 1), (1,))


def test_loops_over_equal_blocks_give_the_unrolled_values_and_gradients(views):
  """Three encoder and three decoder blocks with one DoMoRA rank: the encoder's three and the
  decoder's first two (its last layer runs alone) are loops. Plain or rematerialised, looped or
  unrolled, the values and gradients are the same, MoRA's dropout masks (rate 0.5) included."""
  spec = A.AdapterSpec('domora', 4, 8, mora_dropout=0.5)
  sizes = dict(TINY, enc_depth=3, dec_depth=3, enc_adapters=(spec,) * 3,
               dec_adapters=(spec,) * 3)
  unrolled = Reloc3r(head='reloc3rx', loop_blocks=False, **sizes)
  params = jax.jit(unrolled.init)(jax.random.PRNGKey(0), *views)['params']
  params = jax.tree.map(lambda p: p + 0.02 * jnp.cos(jnp.arange(p.size).reshape(p.shape)), params)

  def loss(model):
    def fn(params):
      out = model.apply({'params': params}, *views, train=True,
                        rngs={'dropout': jax.random.PRNGKey(5)})
      return jnp.sum(out['pose'][:, :3]) + jnp.mean(out['tokens'][1] ** 2)
    return jax.jit(jax.value_and_grad(fn))(params)

  v0, g0 = loss(unrolled)
  for remat, loop_blocks in ((False, True), (True, True), (True, False)):
    v, g = loss(Reloc3r(head='reloc3rx', remat=remat, loop_blocks=loop_blocks, **sizes))
    np.testing.assert_allclose(v, v0, rtol=1e-6)
    for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(g0)):
      np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6, rtol=1e-5)
