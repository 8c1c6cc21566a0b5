"""Depth Anything V2 Flax modules: shapes, heads, config wiring, dtype, remat, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from configs import default
from endofast3r_jax import adapters as A
from endofast3r_jax.models import depth_anything as da

TINY = dict(width=32, depth=2, num_heads=2, features=8, out_channels=(8, 8, 8, 8),
            out_indices=(0, 0, 1, 1))


def _tiny(**kw):
  return da.build_depth_anything('vits', **{**TINY, **kw})


def _variables(model, x, seed=0):
  """Seeded numpy values in the model's tree (cheaper to build than compiling ``init``)."""
  gen = np.random.default_rng(seed)
  shapes = jax.eval_shape(model.init, jax.random.key(0), x)
  return jax.tree.map(lambda s: jnp.asarray(0.2 * gen.standard_normal(s.shape), s.dtype), shapes)


def test_real_vits_parameter_count():
  """24,785,089 (README) minus the never-used refinenet4 first residual unit (73,856)."""
  model = da.build_depth_anything('vits')
  shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 28, 28, 3)))
  count = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
  assert count == 24_785_089 - 2 * (64 * 64 * 9 + 64)
  assert set(shapes['params']) == {'backbone', 'neck', 'head'}


def test_endofast3r_head_scales(rng):
  model = _tiny(head='endofast3r')
  x = jnp.asarray(rng.uniform(0, 1, (2, 64, 80, 3)), jnp.float32)
  variables = _variables(model, x)
  disps = jax.jit(model.apply)(variables, x)
  assert [d.shape for d in disps] == [(2, 64 // 2 ** s, 80 // 2 ** s, 1) for s in range(4)]
  for d in disps:
    assert d.dtype == jnp.float32
    assert bool(jnp.all((d > 0) & (d < 1)))


def test_relative_head_floors_to_patches(rng):
  model = _tiny()
  x = jnp.asarray(rng.standard_normal((1, 60, 45, 3)), jnp.float32)
  variables = _variables(model, x)
  out = jax.jit(model.apply)(variables, x)
  assert out.shape == (1, 56, 42)
  assert bool(jnp.all(out >= 0))


def test_disp_to_depth_range():
  scaled, depth = da.disp_to_depth(jnp.array([0.0, 0.5, 1.0]))
  np.testing.assert_allclose(np.asarray(depth)[[0, 2]], [150.0, 0.1], rtol=1e-6)
  np.testing.assert_allclose(np.asarray(scaled), 1 / 150 + (10 - 1 / 150) * np.array([0, .5, 1]),
                             rtol=1e-6)
  np.testing.assert_allclose(np.asarray(scaled * depth), 1.0, rtol=1e-6)


def test_model_from_config_honours_overrides():
  cfg = default.get_config().model.depth
  cfg.adapter.kind = 'none'
  cfg.update(TINY)
  model = da.depth_model_from_config(cfg)
  assert model.head == 'endofast3r' and model.pos_embed_interpolation == 'hf'
  assert model.backbone_config.width == 32 and model.backbone_config.depth == 2
  assert model.features == 8 and model.adapters == ()


def test_model_from_config_threads_adapters_to_query_and_value():
  cfg = default.get_config().model.depth
  cfg.update(TINY)
  cfg.adapter.ranks = (4, 2)
  model = da.depth_model_from_config(cfg)
  x = jnp.zeros((1, 28, 28, 3))
  params = jax.eval_shape(model.init, jax.random.key(0), x)['params']
  flat = traverse_util.flatten_dict(params, sep='/')
  adapted = {k.split('/adapter/')[0] for k in flat if '/adapter/' in k}
  assert adapted == {f'backbone/blocks_{i}/attn/{p}' for i in (0, 1) for p in ('query', 'value')}
  assert flat['backbone/blocks_1/attn/query/adapter/mora_m'].shape == (2, 2)


def test_bfloat16_compute_keeps_float32_params(rng):
  x = jnp.asarray(rng.uniform(0, 1, (1, 42, 42, 3)), jnp.float32)
  f32, bf16 = _tiny(head='endofast3r'), _tiny(head='endofast3r', dtype=jnp.bfloat16)
  variables = _variables(f32, x)
  assert {l.dtype for l in jax.tree.leaves(jax.eval_shape(bf16.init, jax.random.key(0), x))} == {
      np.dtype('float32')}
  ref, out = jax.jit(f32.apply)(variables, x), jax.jit(bf16.apply)(variables, x)
  assert out[0].dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(out[0]), np.asarray(ref[0]), atol=2e-2)


def test_remat_matches_and_gradients_reach_neck_and_head(rng):
  x = jnp.asarray(rng.uniform(0, 1, (1, 42, 42, 3)), jnp.float32)
  plain, remat = _tiny(head='endofast3r'), _tiny(head='endofast3r', remat=True)
  variables = _variables(plain, x)

  def loss(params, model):
    return sum(jnp.mean(d) for d in model.apply({'params': params}, x, train=True))

  g_plain = jax.jit(jax.grad(loss), static_argnums=1)(variables['params'], plain)
  g_remat = jax.jit(jax.grad(loss), static_argnums=1)(variables['params'], remat)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
               g_plain, g_remat)
  for group in ('backbone', 'neck', 'head'):
    assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(g_plain[group])) > 0


def test_unknown_head_is_an_error(rng):
  with pytest.raises(ValueError, match='depth head'):
    _tiny(head='metric').init(jax.random.key(0), jnp.zeros((1, 28, 28, 3)))


def test_zero_shot_size_rule():
  assert da.zero_shot_input_size(480, 640) == (518, 686)
  assert da.zero_shot_input_size(256, 320) == (518, 644)


def test_loops_over_equal_blocks_give_the_unrolled_gradients(rng):
  """Four adapted blocks with one rank and DPT outputs after blocks 1 and 3: two loops of two.
  Plain or rematerialised, looped or unrolled: the same gradients, MoRA's dropout masks (rate
  0.5) included."""
  x = jnp.asarray(rng.uniform(0, 1, (1, 42, 42, 3)), jnp.float32)
  spec = A.AdapterSpec('domora', 4, 8, mora_dropout=0.5)
  sizes = dict(head='endofast3r', depth=4, out_indices=(1, 1, 3, 3), adapter_specs=(spec,) * 4)
  unrolled = _tiny(loop_blocks=False, **sizes)
  variables = _variables(unrolled, x)

  def loss(params, model):
    depths = model.apply({'params': params}, x, train=True,
                         rngs={'dropout': jax.random.PRNGKey(5)})
    return sum(jnp.mean(d) for d in depths)

  grad = lambda model: jax.jit(jax.grad(loss), static_argnums=1)(variables['params'], model)
  g_unrolled = grad(unrolled)
  for remat, loop_blocks in ((False, True), (True, True), (True, False)):
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                 grad(_tiny(remat=remat, loop_blocks=loop_blocks, **sizes)), g_unrolled)
  adapters = [g for path, g in jax.tree_util.tree_leaves_with_path(g_unrolled)
              if 'adapter' in str(path)]
  assert adapters and all(float(jnp.abs(g).max()) > 0 for g in adapters)
