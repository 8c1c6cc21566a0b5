"""Adapters: fresh = unadapted, merge parity, MoRA maps vs their formulas, DoMoRA vs an independent
PyTorch implementation of the reference forward (values and gradients), rank rules, import."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import traverse_util

from configs import default
from endofast3r_jax import adapters as A
from endofast3r_jax.weights.errors import CheckpointError

KINDS = ('lora', 'vector_lora', 'dora', 'mora', 'domora')


def _spec(kind, rank=8, mora_rank=14, **kw):
  return A.AdapterSpec(kind, rank, mora_rank if kind in ('mora', 'domora') else 0, **kw)


def _init(layer, x, seed=1):
  return jax.jit(layer.init)(jax.random.PRNGKey(seed), x)['params']


def _apply(layer, params, x, **kwargs):
  return jax.jit(layer.apply, static_argnames='train')({'params': params}, x, **kwargs)


def _randomize(params, seed, scale=0.05):
  """Nonzero values in every adapter leaf (a 'trained' adapter)."""
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map_with_path(
      lambda p, v: v + scale * rng.standard_normal(v.shape, np.float32)
      if 'adapter' in [q.key for q in p] else v, params)


@pytest.mark.parametrize('kind', KINDS)
def test_fresh_adapter_equals_unadapted_for_any_loaded_kernel(kind):
  d_in, d_out = 48, 96
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, d_in))
  layer = A.AdaptedDense(d_out, _spec(kind, rank=6, mora_rank=10))
  params = _init(layer, x)
  # A checkpoint replaces the frozen W0 and b0 after init: still an identity adapter.
  w0 = jax.random.normal(jax.random.PRNGKey(2), (d_in, d_out))
  b0 = jax.random.normal(jax.random.PRNGKey(3), (d_out,))
  if 'lora_a' in params['adapter']:  # torch kaiming_uniform_(a=sqrt(5)): U(-1/sqrt(in), ...)
    assert float(jnp.abs(params['adapter']['lora_a']).max()) <= 1 / math.sqrt(d_in)
    assert float(jnp.abs(params['adapter']['lora_a']).max()) > 0.8 / math.sqrt(d_in)
  params = {**params, 'kernel': w0, 'bias': b0}
  plain = A.AdaptedDense(d_out).apply({'params': {'kernel': w0, 'bias': b0}}, x)
  adapted = _apply(layer, params, x)
  np.testing.assert_array_equal(np.asarray(adapted), np.asarray(plain))


def test_unadapted_is_a_dense():
  x = jax.random.normal(jax.random.PRNGKey(0), (3, 7))
  params = A.AdaptedDense(5).init(jax.random.PRNGKey(1), x)['params']
  assert set(params) == {'kernel', 'bias'} and params['kernel'].shape == (7, 5)
  np.testing.assert_allclose(A.AdaptedDense(5).apply({'params': params}, x),
                             x @ params['kernel'] + params['bias'], rtol=1e-6)


@pytest.mark.parametrize('kind,mora_type', [(k, 6) for k in KINDS] + [('mora', 1), ('domora', 1)])
def test_merge_parity(kind, mora_type):
  d_in, d_out = 96, 288  # pad 4 for r_hat 10, L = 100, decompression tiles 3 times
  spec = _spec(kind, rank=6, mora_rank=10, mora_type=mora_type, lora_alpha=12.0)
  x = jax.random.normal(jax.random.PRNGKey(0), (4, d_in))
  layer = A.AdaptedDense(d_out, spec)
  params = _randomize(_init(layer, x), 2)
  merged = A.merge_adapters({'blk': {'qkv': params}}, mora_type=mora_type, lora_alpha=12.0)
  assert set(merged['blk']['qkv']) == {'kernel', 'bias'}
  y = _apply(layer, params, x)
  y_merged = A.AdaptedDense(d_out).apply({'params': merged['blk']['qkv']}, x)
  assert float(jnp.abs(y - y_merged).max()) < 1e-5
  assert float(jnp.abs(y - A.AdaptedDense(d_out).apply({'params': params}, x)).max()) > 1e-3


def _formula_compress(x, r):
  """Type 6 from the formulas, float64, element by element."""
  d = x.shape[-1]
  n = math.ceil(d / r)
  padded = np.array([x[k % d] for k in range(n * r)], np.float64)
  h = r // 2
  out = np.zeros((n, r))
  for t in range(n):
    c = padded[t * r:(t + 1) * r]
    for j in range(r):
      angle = t * 10000.0 ** (-2 * (j % h) / r)
      partner = -c[j + h] if j < h else c[j - h]
      out[t, j] = c[j] * math.cos(angle) + partner * math.sin(angle)
  return padded, out


@pytest.mark.parametrize('d_in,d_out,r,pad,n,tiles', [(384, 384, 14, 8, 28, 1),
                                                      (1024, 3072, 20, 16, 52, 3)])
def test_mora_type6_maps_match_formulas(d_in, d_out, r, pad, n, tiles):
  x = np.random.default_rng(0).normal(size=d_in).astype(np.float32)
  padded = np.asarray(A.cyclic_extend(jnp.asarray(x), n * r))
  np.testing.assert_array_equal(padded[:d_in], x)
  np.testing.assert_array_equal(padded[d_in:], x[:pad])  # wrap-padding with the first features
  ref_padded, ref_chunks = _formula_compress(x.astype(np.float64), r)
  chunks = np.asarray(A.mora_compress(jnp.asarray(x), r, 6))
  assert chunks.shape == (n, r)
  np.testing.assert_allclose(chunks, ref_chunks, atol=2e-5, rtol=1e-5)
  np.testing.assert_array_equal(chunks[0], padded[:r])  # chunk 0: angle 0
  # Decompression: flatten (L = n r), truncate, or tile then truncate.
  y = np.random.default_rng(1).normal(size=(n, r)).astype(np.float32)
  out = np.asarray(A.mora_decompress(jnp.asarray(y), d_out, 6))
  flat = y.reshape(-1)
  assert out.shape == (d_out,) and math.ceil(d_out / flat.size) == tiles
  np.testing.assert_array_equal(out, flat[np.arange(d_out) % flat.size])
  if tiles == 1:
    np.testing.assert_array_equal(out, flat[:d_out])
  else:  # q, k and v receive the same vector, cyclically shifted
    np.testing.assert_array_equal(out[flat.size:2 * flat.size], flat)
  # The whole branch with M = I is decompress(compress(x)).
  delta = A.mora_delta(jnp.asarray(x), jnp.eye(r), d_out, 6)
  np.testing.assert_allclose(delta, ref_chunks.reshape(-1)[np.arange(d_out) % (n * r)],
                             atol=2e-5, rtol=1e-5)


def test_mora_type1_sharing_matches_formula():
  d_in, d_out, r = 100, 70, 16  # pad 12, G = 7 groups, out tiles y 5 times
  rng = np.random.default_rng(0)
  x = rng.normal(size=(3, d_in)).astype(np.float32)
  m = rng.normal(size=(r, r)).astype(np.float32)
  padded = x[:, np.arange(7 * r) % d_in]
  comp = padded.reshape(3, 7, r).sum(1)
  want = (comp @ m)[:, np.arange(d_out) % r]
  got = A.mora_delta(jnp.asarray(x), jnp.asarray(m), d_out, mora_type=1)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _torch_reference(x, weight_v, weight_m, bias, lora_a, lora_b, m, r_hat, d_out):
  """The reference's DoRA + Vector_MoRA forward, written from docs/adapters.md."""
  v = weight_v + lora_b @ lora_a
  w = weight_m / torch.linalg.norm(v, dim=1, keepdim=True) * v
  y = x @ w.T + bias
  d_in = x.shape[-1]
  n = -(-d_in // r_hat)
  xp = torch.cat([x, x[..., :n * r_hat - d_in]], dim=-1)
  c = xp.reshape(*x.shape[:-1], n, r_hat)
  inv_freq = 1.0 / (10000 ** (torch.arange(0, r_hat, 2).float() / r_hat))
  ang = torch.outer(torch.arange(n).float(), inv_freq)
  emb = torch.cat([ang, ang], dim=-1)
  half = r_hat // 2
  c = c * emb.cos() + torch.cat([-c[..., half:], c[..., :half]], dim=-1) * emb.sin()
  o = (c @ m.T).reshape(*x.shape[:-1], -1)
  o = torch.cat([o] * -(-d_out // o.shape[-1]), dim=-1)[..., :d_out]
  return y + o


@pytest.mark.parametrize('d_in,d_out,r', [(384, 384, 14), (96, 288, 10)])
def test_domora_matches_torch_reference_values_and_gradients(d_in, d_out, r):
  rng = np.random.default_rng(0)
  f32 = lambda *s, scale=1.0: (scale * rng.normal(size=s)).astype(np.float32)
  sd = {'p.base_layer.weight_v': f32(d_out, d_in, scale=0.05),
        'p.base_layer.bias': f32(d_out, scale=0.1),
        'p.base_layer.lora_A': f32(r, d_in, scale=0.05),
        'p.base_layer.lora_B': f32(d_out, r, scale=0.05),
        'p.lora_A.weight': f32(r, r, scale=0.1)}
  sd['p.base_layer.weight_m'] = (np.linalg.norm(sd['p.base_layer.weight_v'], axis=1, keepdims=True)
                                 * (1 + f32(d_out, 1, scale=0.1)))
  x = f32(2, 9, d_in)
  t = {k: torch.tensor(v, requires_grad=True) for k, v in sd.items()}
  y_t = _torch_reference(torch.tensor(x), t['p.base_layer.weight_v'], t['p.base_layer.weight_m'],
                         t['p.base_layer.bias'], t['p.base_layer.lora_A'],
                         t['p.base_layer.lora_B'], t['p.lora_A.weight'], r, d_out)
  cot = f32(*y_t.shape)
  (y_t * torch.tensor(cot)).sum().backward()

  flat = A.convert_adapter_state(sd, 'p', 'qkv')
  tree = jax.tree.map(jnp.asarray, traverse_util.unflatten_dict(flat, sep='/')['qkv'])
  layer = A.AdaptedDense(d_out, A.AdapterSpec('domora', r, r))
  y, vjp = jax.vjp(lambda p: layer.apply({'params': p}, jnp.asarray(x)), tree)
  np.testing.assert_allclose(y, y_t.detach().numpy(), rtol=1e-5, atol=2e-5)
  (g,) = jax.jit(vjp)(jnp.asarray(cot))
  ga = g['adapter']
  tol = dict(rtol=1e-4, atol=1e-4)
  # Trainables of the reference: weight_m, bias, lora_A, lora_B, MoRA M.
  np.testing.assert_allclose(ga['magnitude_delta'], t['p.base_layer.weight_m'].grad[:, 0], **tol)
  np.testing.assert_allclose(ga['bias_delta'], t['p.base_layer.bias'].grad, **tol)
  np.testing.assert_allclose(ga['lora_a'], t['p.base_layer.lora_A'].grad.T, **tol)
  np.testing.assert_allclose(ga['lora_b'], t['p.base_layer.lora_B'].grad.T, **tol)
  np.testing.assert_allclose(ga['mora_m'], t['p.lora_A.weight'].grad.T, **tol)


def test_dora_detached_norm_changes_gradients_not_values():
  x = jax.random.normal(jax.random.PRNGKey(0), (4, 32))
  base = A.AdaptedDense(24, _spec('dora', rank=4))
  params = _randomize(_init(base, x), 2, 0.3)
  detached = A.AdaptedDense(24, _spec('dora', rank=4, dora_detach_norm=True))

  def grad(layer):
    return jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(layer.apply({'params': p}, x)))))(params)

  np.testing.assert_array_equal(_apply(base, params, x),
                                _apply(detached, params, x))
  g_ref, g_det = grad(base)['adapter'], grad(detached)['adapter']
  for name in ('lora_a', 'lora_b'):
    assert float(jnp.abs(g_ref[name] - g_det[name]).max()) > 1e-4
  np.testing.assert_allclose(g_ref['bias_delta'], g_det['bias_delta'], rtol=1e-6)


def test_mora_dropout_only_in_training_and_only_on_its_branch():
  x = jax.random.normal(jax.random.PRNGKey(0), (8, 64))
  layer = A.AdaptedDense(64, _spec('domora', rank=4, mora_rank=16, mora_dropout=0.5))
  rngs = {'dropout': jax.random.PRNGKey(3)}
  train = jax.jit(lambda p: layer.apply({'params': p}, x, train=True, rngs=rngs))
  evaluate = jax.jit(lambda p: layer.apply({'params': p}, x))
  params = _init(layer, x)
  # M = 0: dropout on the MoRA input cannot change the output.
  np.testing.assert_array_equal(train(params), evaluate(params))
  params = _randomize(params, 2)
  assert float(jnp.abs(train(params) - evaluate(params)).max()) > 1e-4
  no_mora = {**params, 'adapter': {**params['adapter'], 'mora_m': jnp.zeros((16, 16))}}
  np.testing.assert_array_equal(train(no_mora), evaluate(no_mora))


def test_gradient_fence_is_an_identity_whose_input_cotangent_waits_for_the_params():
  x = jax.random.normal(jax.random.PRNGKey(0), (4, 8))
  params = {'a': jnp.ones((3,)), 'b': jnp.ones((2, 2))}
  out, vjp = jax.vjp(A.gradient_fence, x, params)
  np.testing.assert_array_equal(out[0], x)
  dx = jax.random.normal(jax.random.PRNGKey(1), x.shape)
  dparams = {'a': jnp.arange(3.0), 'b': -jnp.ones((2, 2))}
  got_dx, got_dparams = jax.jit(vjp)((dx, dparams))
  np.testing.assert_array_equal(got_dx, dx)
  np.testing.assert_array_equal(got_dparams['a'], dparams['a'])
  np.testing.assert_array_equal(got_dparams['b'], dparams['b'])
  # The data dependence is real: a non-finite parameter gradient reaches x's cotangent.
  got_dx, _ = jax.jit(vjp)((dx, {**dparams, 'a': jnp.array([0.0, jnp.inf, 0.0])}))
  assert not np.isfinite(np.asarray(got_dx)).any()


@pytest.mark.parametrize('kind', ('lora', 'domora'))
def test_fenced_adapter_gives_the_same_values_and_gradients(kind):
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 6, 32))
  plain = A.AdaptedDense(48, _spec(kind, rank=4, mora_rank=8))
  fenced = A.AdaptedDense(48, _spec(kind, rank=4, mora_rank=8, gradient_fence=True))
  params = _randomize(_init(plain, x), 2, 0.3)
  rngs = {'dropout': jax.random.PRNGKey(3)}

  def value_and_grads(layer):
    def loss(p, x):
      return jnp.sum(jnp.sin(layer.apply({'params': p}, x, train=True, rngs=rngs)))
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, x)

  (v_plain, (gp_plain, gx_plain)), (v_fenced, (gp_fenced, gx_fenced)) = (
      value_and_grads(plain), value_and_grads(fenced))
  np.testing.assert_allclose(v_fenced, v_plain, rtol=1e-6)
  np.testing.assert_allclose(gx_fenced, gx_plain, rtol=1e-5, atol=1e-6)
  for name, g in gp_plain['adapter'].items():
    np.testing.assert_allclose(gp_fenced['adapter'][name], g, rtol=1e-5, atol=1e-6)


def test_bfloat16_compute_keeps_float32_params():
  x = jnp.ones((2, 32))
  layer = A.AdaptedDense(16, _spec('domora', rank=4, mora_rank=8), dtype=jnp.bfloat16)
  params = _init(layer, x)
  assert all(v.dtype == jnp.float32 for v in jax.tree_util.tree_leaves(params))
  assert _apply(layer, params, x).dtype == jnp.bfloat16


def test_block_specs_ranks_and_rules():
  cfg = default.adapter_config('domora', default.DEPTH_RANKS)
  specs = A.block_specs(384, 384, num_blocks=12, **cfg)
  assert [s.rank for s in specs] == list(default.DEPTH_RANKS)
  assert [s.mora_rank for s in specs] == list(default.DEPTH_RANKS)  # 'same', the reference
  cfg.mora_rank_rule = 'budget'  # MoRA paper table (docs/adapters.md)
  budget = {s.rank: s.mora_rank for s in A.block_specs(384, 384, **cfg)}
  assert budget == {14: 104, 12: 96, 10: 88, 8: 78}
  assert A.mora_rank_for('budget', 10, 384, 384, mora_type=1) == 88
  assert A.mora_rank_for('budget', 14, 384, 384, mora_type=1) == 104
  assert A.mora_rank_for('budget', 8, 1024, 3072, mora_type=6) == 180
  assert A.block_specs(8, 8, **default.adapter_config('none', (4, 4))) == (None, None)
  lora = A.block_specs(8, 8, **default.adapter_config('vector_lora', (6, 2)))
  assert [(s.kind, s.rank, s.mora_rank) for s in lora] == [('vector_lora', 6, 0),
                                                           ('vector_lora', 2, 0)]
  with pytest.raises(ValueError, match='3 entries for 12 blocks'):
    A.block_specs(8, 8, num_blocks=12, **default.adapter_config('lora', (4, 4, 4)))
  with pytest.raises(ValueError, match="'loha'"):
    A.block_specs(8, 8, **default.adapter_config('loha', (4,)))
  with pytest.raises(ValueError, match='even'):
    A.AdapterSpec('mora', 8, 7)


def test_adapter_parameter_counts_match_the_reference_table():
  """docs/adapters.md: 2 d_out + (d_in + d_out) r + r^2 per DoMoRA Linear."""
  def adapter_count(d_in, d_out, ranks, per_block=1):
    total = 0
    for spec in A.block_specs(d_in, d_out, **default.adapter_config('domora', ranks)):
      shapes = jax.eval_shape(A.AdaptedDense(d_out, spec).init, jax.random.PRNGKey(0),
                              jnp.zeros((1, d_in)))['params']['adapter']
      total += per_block * sum(int(np.prod(s.shape)) for s in jax.tree_util.tree_leaves(shapes))
    return total
  assert adapter_count(384, 384, default.DEPTH_RANKS, per_block=2) == 205_280
  enc = adapter_count(1024, 3072, default.POSE_ENCODER_RANKS)
  dec = adapter_count(768, 2304, default.POSE_DECODER_RANKS)
  assert (enc, dec, enc + dec) == (1_520_628, 425_200, 1_945_828)


def test_convert_adapter_state_layouts_and_errors():
  rng = np.random.default_rng(0)
  w, b = rng.normal(size=(6, 4)).astype(np.float32), np.zeros(6, np.float32)
  plain = A.convert_adapter_state({'l.weight': w, 'l.bias': b, 'other.weight': w}, 'l', 'x/q')
  assert set(plain) == {'x/q/kernel', 'x/q/bias'}
  np.testing.assert_array_equal(plain['x/q/kernel'], w.T)
  mora = A.convert_adapter_state({'l.base_layer.weight': w, 'l.base_layer.bias': b,
                                  'l.lora_A.weight': np.eye(2, dtype=np.float32)}, 'l', 'q')
  assert set(mora) == {'q/kernel', 'q/bias', 'q/adapter/mora_m'}
  assert A.adapter_param_paths(mora) == ('q/adapter/mora_m',)
  g = np.linalg.norm(w, axis=1, keepdims=True) + 0.5
  lora_a, lora_b = np.ones((2, 4), np.float32), np.zeros((6, 2), np.float32)
  dora = A.convert_adapter_state({'l.weight_m': g, 'l.weight_v': w, 'l.bias': b,
                                  'l.lora_A': lora_a, 'l.lora_B': lora_b}, 'l', 'q')
  np.testing.assert_allclose(dora['q/adapter/magnitude_delta'], 0.5, rtol=1e-6)
  assert dora['q/adapter/lora_a'].shape == (4, 2) and dora['q/adapter/lora_b'].shape == (2, 6)
  np.testing.assert_array_equal(dora['q/adapter/bias_delta'], 0.0)
  with pytest.raises(CheckpointError, match=r"l: unrecognised .*'lora_down'"):
    A.convert_adapter_state({'l.weight': w, 'l.lora_down': w}, 'l', 'q')
  with pytest.raises(CheckpointError, match='no keys under'):
    A.convert_adapter_state({'m.weight': w}, 'l', 'q')
  with pytest.raises(CheckpointError, match='square'):
    A.convert_adapter_state({'l.base_layer.weight': w, 'l.base_layer.bias': b,
                             'l.lora_A.weight': w}, 'l', 'q')
