"""models/attention.py: the per-head CPU attention equals torch's scaled_dot_product_attention
and jax.nn.dot_product_attention, values and gradients, and is what the CPU program runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endofast3r_jax.models import attention

torch = pytest.importorskip('torch')


def _qkv(rng, batch=2, queries=320, keys=300, heads=3, dim=8):
  shape = lambda n: (batch, n, heads, dim)
  return tuple(rng.standard_normal(s).astype(np.float32) * 2.0
               for s in (shape(queries), shape(keys), shape(keys)))


@pytest.mark.parametrize('scale', [None, 0.3])
def test_attention_matches_torch_sdpa_as_closely_as_jax_nn(rng, scale):
  """Against torch's attention in float64: within float32 rounding, and no farther than
  jax.nn.dot_product_attention is."""
  q, k, v = _qkv(rng)
  out = np.asarray(jax.jit(attention.dot_product_attention, static_argnums=3)(q, k, v, scale))
  to_torch = lambda t: torch.from_numpy(t).double().transpose(1, 2)  # [B, heads, N, d]
  ref = torch.nn.functional.scaled_dot_product_attention(
      to_torch(q), to_torch(k), to_torch(v), scale=scale).transpose(1, 2).numpy()
  jax_nn = np.asarray(jax.nn.dot_product_attention(q, k, v, scale=scale))
  error, jax_nn_error = np.abs(out - ref).max(), np.abs(jax_nn - ref).max()
  assert error < 1e-5 and error <= max(2.0 * jax_nn_error, 1e-6), (error, jax_nn_error)


def test_attention_gradients_match_jax_nn(rng):
  q, k, v = _qkv(rng)
  weights = rng.standard_normal(q.shape[:3] + v.shape[-1:]).astype(np.float32)
  loss = lambda fn: (lambda q, k, v: jnp.sum(fn(q, k, v) * weights))
  ours = jax.jit(jax.grad(loss(attention.dot_product_attention), argnums=(0, 1, 2)))(q, k, v)
  ref = jax.grad(loss(jax.nn.dot_product_attention), argnums=(0, 1, 2))(q, k, v)
  for a, b in zip(ours, ref):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_bfloat16_inputs_keep_a_float32_softmax(rng):
  """Against torch's attention in float64 on the same bfloat16 inputs: within bfloat16
  rounding, and no farther than jax.nn.dot_product_attention's bfloat16 path is, at its worst
  and on average."""
  q, k, v = (jnp.asarray(t, jnp.bfloat16) for t in _qkv(rng))
  out = attention.dot_product_attention(q, k, v)
  assert out.dtype == jnp.bfloat16
  to_torch = lambda t: torch.from_numpy(np.asarray(t, np.float32)).double().transpose(1, 2)
  ref = torch.nn.functional.scaled_dot_product_attention(
      to_torch(q), to_torch(k), to_torch(v)).transpose(1, 2).numpy()
  error = np.abs(np.asarray(out, np.float32) - ref)
  jax_nn_error = np.abs(np.asarray(jax.nn.dot_product_attention(q, k, v), np.float32) - ref)
  assert error.max() < 2e-2, error.max()
  assert error.max() <= jax_nn_error.max(), (error.max(), jax_nn_error.max())
  assert error.mean() <= jax_nn_error.mean(), (error.mean(), jax_nn_error.mean())


def test_cpu_program_runs_one_head_at_a_time_when_the_logits_are_large(rng):
  q, k, v = _qkv(rng)
  assert q.shape[0] * q.shape[2] * q.shape[1] * k.shape[1] * 4 >= attention.PER_HEAD_MIN_LOGIT_BYTES
  hlo = jax.jit(attention.dot_product_attention).lower(q, k, v).as_text()
  assert 'while' in hlo  # lax.map over the heads, not one fused [B, heads, Nq, Nk] product
  small = tuple(t[:, :40] for t in (q, k, v))
  small_hlo = jax.jit(attention.dot_product_attention).lower(*small).as_text()
  assert 'while' not in small_hlo  # small logits: jax.nn.dot_product_attention's fused path


def test_training_mode_keeps_the_fused_path(rng):
  """The modules pass inference=not train: a training step's program has no per-head loop
  (whose residuals cost memory under remat), whatever the size."""
  q, k, v = _qkv(rng)
  hlo = jax.jit(lambda q, k, v: attention.dot_product_attention(q, k, v, inference=False)).lower(
      q, k, v).as_text()
  assert 'while' not in hlo


@pytest.mark.parametrize('train', [False, True])
def test_vit_blocks_take_the_per_head_path_only_outside_training(rng, train):
  from endofast3r_jax.models import croco, dinov2  # pylint: disable=g-import-not-at-top
  x = jnp.asarray(rng.standard_normal((1, 400, 32)), jnp.float32)  # 4 heads: 2.4 MiB of logits
  rope = croco.rope_tables(croco.patch_positions(20, 20), head_dim=8)
  for block, args in ((croco.EncoderBlock(4), (x, rope)),
                      (croco.DecoderBlock(4), (x, x, rope, rope)),
                      (dinov2.Attention(4), (x,))):
    params = block.init(jax.random.key(0), *args)
    hlo = jax.jit(lambda p, args: block.apply(p, *args, train=train)).lower(params, args).as_text()
    assert ('while' in hlo) == (not train), type(block).__name__
