"""CroCo transformer parts used by Reloc3r: RoPE2D, the encoder block and the decoder block.

Token layout is ``[B, N, C]`` with N patches in row-major order; attention heads are kept as
``[B, N, heads, head_dim]`` so no transposes are needed. Patch positions are integer
``(y, x)`` pairs (``patch_positions``). Parameter names follow the CroCo/Reloc3r checkpoints
(``norm1``, ``attn/qkv``, ``attn/proj``, ``cross_attn/projq``, ``mlp/fc1``, ...), so importing a
state dict is a rename. The self-attention's fused ``qkv`` is an :class:`AdaptedDense`, the one
projection Endo-FASt3r adapts with DoMoRA (docs/adapters.md).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from endofast3r_jax.adapters import AdaptedDense, AdapterSpec
from endofast3r_jax.models.attention import dot_product_attention

LAYER_NORM_EPS = 1e-6  # every norm of Reloc3r (docs/pose.md); torch's default 1e-5 is unused
ROPE_BASE = 100.0  # pos_embed='RoPE100'

# The reference initialises every Linear with xavier_uniform and a zero bias.
dense_kernel_init = nn.initializers.xavier_uniform()


def patch_positions(grid_h: int, grid_w: int) -> np.ndarray:
  """Integer ``(y, x)`` of each patch in row-major order, ``[grid_h * grid_w, 2]`` int32."""
  y, x = np.meshgrid(np.arange(grid_h), np.arange(grid_w), indexing='ij')
  return np.stack([y.reshape(-1), x.reshape(-1)], axis=-1).astype(np.int32)


def _rope_1d(x: jnp.ndarray, pos: jnp.ndarray, base: float) -> jnp.ndarray:
  """Rotate-half RoPE on the last axis of ``x [B, N, H, D]`` at positions ``pos [B|1, N]``."""
  dim = x.shape[-1]
  # inv_freq_k = 1 / base^(2k / dim), computed in float32 as croco's pos_embed.RoPE2D does.
  inv_freq = 1.0 / (base ** (np.arange(0, dim, 2, dtype=np.float32) / np.float32(dim)))
  angle = pos.astype(jnp.float32)[..., None] * jnp.asarray(inv_freq, jnp.float32)  # [B, N, D/2]
  angle = jnp.concatenate([angle, angle], axis=-1)[:, :, None, :]  # broadcast over heads
  cos, sin = jnp.cos(angle).astype(x.dtype), jnp.sin(angle).astype(x.dtype)
  first, second = jnp.split(x, 2, axis=-1)
  rotated = jnp.concatenate([-second, first], axis=-1)
  return x * cos + rotated * sin


def rope_2d(x: jnp.ndarray, positions: jnp.ndarray, base: float = ROPE_BASE) -> jnp.ndarray:
  """CroCo RoPE2D: the first half of each head vector rotates with y, the second half with x.

  Args:
    x: ``[B, N, heads, head_dim]`` queries or keys; head_dim divisible by 4.
    positions: ``[N, 2]`` or ``[B, N, 2]`` integer ``(y, x)`` patch coordinates.
    base: the RoPE frequency base (100 for Reloc3r).
  """
  if x.ndim != 4 or x.shape[-1] % 4:
    raise ValueError(f'rope_2d expects [B, N, heads, head_dim % 4 == 0], got {x.shape}')
  positions = jnp.asarray(positions)
  if positions.ndim == 2:
    positions = positions[None]
  if positions.shape[-2:] != (x.shape[1], 2):
    raise ValueError(f'rope_2d: positions {positions.shape} do not match tokens {x.shape}')
  y_half, x_half = jnp.split(x, 2, axis=-1)
  return jnp.concatenate([_rope_1d(y_half, positions[..., 0], base),
                          _rope_1d(x_half, positions[..., 1], base)], axis=-1)


def _split_heads(x: jnp.ndarray, num_heads: int) -> jnp.ndarray:
  return x.reshape(x.shape[:-1] + (num_heads, x.shape[-1] // num_heads))


def _attend(q: jnp.ndarray, k: jnp.ndarray, v: jnp.ndarray, train: bool) -> jnp.ndarray:
  """softmax(q kᵀ / sqrt(d)) v on ``[B, N, heads, d]``; the softmax runs in float32."""
  out = dot_product_attention(q, k, v, inference=not train)
  return out.reshape(out.shape[:2] + (-1,))


class Attention(nn.Module):
  """Self-attention with a fused ``qkv`` (split [q; k; v], heads contiguous) and RoPE on q, k."""
  num_heads: int
  adapter: AdapterSpec | None = None
  rope_base: float = ROPE_BASE
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, positions: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    width = x.shape[-1]
    qkv = AdaptedDense(3 * width, adapter=self.adapter, dtype=self.dtype, name='qkv')(
        x, train=train)
    q, k, v = jnp.split(qkv, 3, axis=-1)
    q, k, v = (_split_heads(t, self.num_heads) for t in (q, k, v))
    q = rope_2d(q, positions, self.rope_base)
    k = rope_2d(k, positions, self.rope_base)
    out = _attend(q, k, v, train)
    return nn.Dense(width, dtype=self.dtype, kernel_init=dense_kernel_init, name='proj')(out)


class CrossAttention(nn.Module):
  """Attention of ``query`` tokens over a memory; RoPE with each side's own positions."""
  num_heads: int
  rope_base: float = ROPE_BASE
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, query: jnp.ndarray, memory: jnp.ndarray, query_positions: jnp.ndarray,
               memory_positions: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    width = query.shape[-1]
    dense = lambda name: nn.Dense(width, dtype=self.dtype, kernel_init=dense_kernel_init,
                                  name=name)
    q = _split_heads(dense('projq')(query), self.num_heads)
    k = _split_heads(dense('projk')(memory), self.num_heads)
    v = _split_heads(dense('projv')(memory), self.num_heads)
    q = rope_2d(q, query_positions, self.rope_base)
    k = rope_2d(k, memory_positions, self.rope_base)
    return dense('proj')(_attend(q, k, v, train))


class Mlp(nn.Module):
  """fc1 -> exact (erf) GELU -> fc2."""
  hidden: int
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    width = x.shape[-1]
    x = nn.Dense(self.hidden, dtype=self.dtype, kernel_init=dense_kernel_init, name='fc1')(x)
    x = jax.nn.gelu(x, approximate=False)
    return nn.Dense(width, dtype=self.dtype, kernel_init=dense_kernel_init, name='fc2')(x)


def _norm(dtype: jnp.dtype | None, name: str) -> nn.LayerNorm:
  return nn.LayerNorm(epsilon=LAYER_NORM_EPS, dtype=dtype, name=name)


class EncoderBlock(nn.Module):
  """Pre-norm ViT block (croco ``Block``): x += attn(norm1 x); x += mlp(norm2 x)."""
  num_heads: int
  mlp_ratio: float = 4.0
  adapter: AdapterSpec | None = None
  rope_base: float = ROPE_BASE
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, positions: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    width = x.shape[-1]
    x = x + Attention(self.num_heads, self.adapter, self.rope_base, self.dtype, name='attn')(
        _norm(self.dtype, 'norm1')(x), positions, train)
    mlp = Mlp(int(width * self.mlp_ratio), self.dtype, name='mlp')
    return x + mlp(_norm(self.dtype, 'norm2')(x))


class DecoderBlock(nn.Module):
  """croco ``DecoderBlock``: self-attention, cross-attention on ``norm_y(memory)``, MLP."""
  num_heads: int
  mlp_ratio: float = 4.0
  adapter: AdapterSpec | None = None
  rope_base: float = ROPE_BASE
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, memory: jnp.ndarray, positions: jnp.ndarray,
               memory_positions: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    width = x.shape[-1]
    x = x + Attention(self.num_heads, self.adapter, self.rope_base, self.dtype, name='attn')(
        _norm(self.dtype, 'norm1')(x), positions, train)
    memory = _norm(self.dtype, 'norm_y')(memory)
    x = x + CrossAttention(self.num_heads, self.rope_base, self.dtype, name='cross_attn')(
        _norm(self.dtype, 'norm2')(x), memory, positions, memory_positions, train)
    mlp = Mlp(int(width * self.mlp_ratio), self.dtype, name='mlp')
    return x + mlp(_norm(self.dtype, 'norm3')(x))
