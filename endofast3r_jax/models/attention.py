"""Scaled dot-product attention for the two ViTs (DINOv2 and CroCo), one head at a time on CPU.

jax.nn.dot_product_attention's XLA path materialises the [B, heads, Nq, Nk] logits and reads
them back for the max, the exponential, the sum, the division and the product with v. At
Reloc3r's 800 tokens that is 82 MB per pass, and on CPU each pass is bound by memory
bandwidth: a ViT-L attention took 130 ms against 22 ms for torch's fused kernel. Run one head
at a time (``lax.map``), each head's logits stay in cache: 42–50 ms, and its gradient 201 ms
instead of 367 (docs/training.md, "CPU kernel libraries"). Training steps, other platforms
and logits small enough for the cache keep jax.nn.dot_product_attention.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def _one_head_at_a_time(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray,
                        scale: float) -> jnp.ndarray:
  def head(qkv: tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]) -> jnp.ndarray:
    q1, k1, v1 = qkv
    logits = jnp.einsum('bnd,bmd->bnm', q1, k1, preferred_element_type=jnp.float32) * scale
    weights = jnp.exp(logits - logits.max(axis=-1, keepdims=True))
    # The softmax's division moves after the product with v: [Nq, d] divisions instead of a
    # pass over the [Nq, Nk] probabilities (12-24 % faster at the ViTs' sizes, docs/training.md).
    out = jnp.einsum('bnm,bmd->bnd', weights.astype(v1.dtype), v1,
                     preferred_element_type=jnp.float32)
    return (out / weights.sum(axis=-1, keepdims=True)).astype(v1.dtype)

  by_head = (jnp.moveaxis(t, 2, 0) for t in (q, k, v))
  return jnp.moveaxis(jax.lax.map(head, tuple(by_head)), 0, 2)


# Below this size the logits already fit in cache, and the per-head loop only adds overhead
# (at 1.8 MiB, the demo's largest: 1.34 ms fused against 1.76 ms per head).
PER_HEAD_MIN_LOGIT_BYTES = 2 << 20


def dot_product_attention(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray,
                          scale: float | None = None, *, inference: bool = True) -> jnp.ndarray:
  """softmax(q kᵀ · scale) v on ``[B, N, heads, d]`` (``scale`` defaults to d^-1/2), the
  softmax in float32 whatever the compute dtype, as jax.nn.dot_product_attention's XLA path.

  ``inference=False`` (the modules' ``train=True``) always takes the fused path: under ``grad``
  and ``remat`` the per-head loop's residuals raised the paper step's XLA temporaries from
  7.7 to 18.4 GiB, more than this project's CPU machine holds, and XLA's cost analysis counts
  a loop body once, so the step's FLOP count would read low.
  """
  scale = q.shape[-1] ** -0.5 if scale is None else scale
  fused = functools.partial(jax.nn.dot_product_attention, scale=scale)
  batch, queries, heads, _ = q.shape
  if not inference or batch * heads * queries * k.shape[1] * 4 < PER_HEAD_MIN_LOGIT_BYTES:
    return fused(q, k, v)
  return jax.lax.platform_dependent(
      q, k, v, cpu=functools.partial(_one_head_at_a_time, scale=scale), default=fused)
