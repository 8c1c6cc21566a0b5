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
from endofast3r_jax.models.activations import exact_gelu
from endofast3r_jax.models.attention import dot_product_attention

LAYER_NORM_EPS = 1e-6  # every norm of Reloc3r (docs/pose.md); torch's default 1e-5 is unused
ROPE_BASE = 100.0  # pos_embed='RoPE100'

# The reference initialises every Linear with xavier_uniform and a zero bias.
dense_kernel_init = nn.initializers.xavier_uniform()


def patch_positions(grid_h: int, grid_w: int) -> np.ndarray:
  """Integer ``(y, x)`` of each patch in row-major order, ``[grid_h * grid_w, 2]`` int32."""
  y, x = np.meshgrid(np.arange(grid_h), np.arange(grid_w), indexing='ij')
  return np.stack([y.reshape(-1), x.reshape(-1)], axis=-1).astype(np.int32)


RopeTables = tuple[jnp.ndarray, jnp.ndarray]  # cos, sin: [B|1, N, 1, head_dim]


def _rope_1d_angles(pos: np.ndarray, dim: int, base: float) -> np.ndarray:
  """Rotate-half RoPE angles ``[B, N, dim]`` at integer positions ``pos [B, N]``, float32."""
  # inv_freq_k = 1 / base^(2k / dim), in float32 as croco's pos_embed.RoPE2D computes it.
  inv_freq = 1.0 / (base ** (np.arange(0, dim, 2, dtype=np.float32) / np.float32(dim)))
  angle = pos.astype(np.float32)[..., None] * inv_freq
  return np.concatenate([angle, angle], axis=-1)


def rope_tables(positions: np.ndarray, head_dim: int, base: float = ROPE_BASE) -> RopeTables:
  """The cos and sin of CroCo's RoPE2D for each patch: the first half of a head vector rotates
  with y, the second half with x.

  They are computed on the host, once per position, as croco caches them. Computed in the graph,
  XLA fuses them into the rotation's product and evaluates them again for every head and every
  block (docs/pose.md, "RoPE2D").

  Args:
    positions: ``[N, 2]`` or ``[B, N, 2]`` integer ``(y, x)`` patch coordinates
      (``patch_positions``); host values, not traced arrays.
    head_dim: the attention head width, divisible by 4.
    base: the RoPE frequency base (100 for Reloc3r).

  Returns:
    ``(cos, sin)``, each ``[B|1, N, 1, head_dim]`` float32, broadcasting over the heads.
  """
  if head_dim % 4:
    raise ValueError(f'rope_tables: head_dim {head_dim} is not divisible by 4')
  try:
    positions = np.asarray(positions)
  except jax.errors.TracerArrayConversionError as e:
    raise TypeError('rope_tables: positions must be host (numpy) patch coordinates, not a traced '
                    'array; pass croco.patch_positions(grid_h, grid_w)') from e
  if positions.ndim == 2:
    positions = positions[None]
  if positions.ndim != 3 or positions.shape[-1] != 2:
    raise ValueError(f'rope_tables: positions must be [N, 2] or [B, N, 2], got {positions.shape}')
  angle = np.concatenate([_rope_1d_angles(positions[..., 0], head_dim // 2, base),
                          _rope_1d_angles(positions[..., 1], head_dim // 2, base)], axis=-1)
  angle = angle[:, :, None, :].astype(np.float64)
  return (jnp.asarray(np.cos(angle), jnp.float32), jnp.asarray(np.sin(angle), jnp.float32))


def _rotate_half(x: jnp.ndarray) -> jnp.ndarray:
  first, second = jnp.split(x, 2, axis=-1)
  return jnp.concatenate([-second, first], axis=-1)


def apply_rope(x: jnp.ndarray, rope: RopeTables) -> jnp.ndarray:
  """RoPE2D on ``x [B, N, heads, head_dim]`` with the tables of :func:`rope_tables`."""
  cos, sin = rope
  if x.ndim != 4 or cos.shape[1:] != (x.shape[1], 1, x.shape[-1]):
    raise ValueError(f'apply_rope: tables {cos.shape} do not match [B, N, heads, head_dim] '
                     f'{x.shape}')
  y_half, x_half = jnp.split(x, 2, axis=-1)
  rotated = jnp.concatenate([_rotate_half(y_half), _rotate_half(x_half)], axis=-1)
  return x * cos.astype(x.dtype) + rotated * sin.astype(x.dtype)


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
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, rope: RopeTables, train: bool = False) -> jnp.ndarray:
    width = x.shape[-1]
    qkv = AdaptedDense(3 * width, adapter=self.adapter, dtype=self.dtype, name='qkv')(
        x, train=train)
    q, k, v = jnp.split(qkv, 3, axis=-1)
    q, k, v = (_split_heads(t, self.num_heads) for t in (q, k, v))
    out = _attend(apply_rope(q, rope), apply_rope(k, rope), v, train)
    return nn.Dense(width, dtype=self.dtype, kernel_init=dense_kernel_init, name='proj')(out)


class CrossAttention(nn.Module):
  """Attention of ``query`` tokens over a memory; RoPE with each side's own tables."""
  num_heads: int
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, query: jnp.ndarray, memory: jnp.ndarray, query_rope: RopeTables,
               memory_rope: RopeTables, train: bool = False) -> jnp.ndarray:
    width = query.shape[-1]
    dense = lambda name: nn.Dense(width, dtype=self.dtype, kernel_init=dense_kernel_init,
                                  name=name)
    q = _split_heads(dense('projq')(query), self.num_heads)
    k = _split_heads(dense('projk')(memory), self.num_heads)
    v = _split_heads(dense('projv')(memory), self.num_heads)
    return dense('proj')(_attend(apply_rope(q, query_rope), apply_rope(k, memory_rope), v, train))


class Mlp(nn.Module):
  """fc1 -> exact (erf) GELU -> fc2."""
  hidden: int
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    width = x.shape[-1]
    x = nn.Dense(self.hidden, dtype=self.dtype, kernel_init=dense_kernel_init, name='fc1')(x)
    x = exact_gelu(x)
    return nn.Dense(width, dtype=self.dtype, kernel_init=dense_kernel_init, name='fc2')(x)


def _norm(dtype: jnp.dtype | None, name: str) -> nn.LayerNorm:
  return nn.LayerNorm(epsilon=LAYER_NORM_EPS, dtype=dtype, name=name)


class EncoderBlock(nn.Module):
  """Pre-norm ViT block (croco ``Block``): x += attn(norm1 x); x += mlp(norm2 x)."""
  num_heads: int
  mlp_ratio: float = 4.0
  adapter: AdapterSpec | None = None
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, rope: RopeTables, train: bool = False) -> jnp.ndarray:
    width = x.shape[-1]
    x = x + Attention(self.num_heads, self.adapter, self.dtype, name='attn')(
        _norm(self.dtype, 'norm1')(x), rope, train)
    mlp = Mlp(int(width * self.mlp_ratio), self.dtype, name='mlp')
    return x + mlp(_norm(self.dtype, 'norm2')(x))


class DecoderBlock(nn.Module):
  """croco ``DecoderBlock``: self-attention, cross-attention on ``norm_y(memory)``, MLP."""
  num_heads: int
  mlp_ratio: float = 4.0
  adapter: AdapterSpec | None = None
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, memory: jnp.ndarray, rope: RopeTables,
               memory_rope: RopeTables, train: bool = False) -> jnp.ndarray:
    width = x.shape[-1]
    x = x + Attention(self.num_heads, self.adapter, self.dtype, name='attn')(
        _norm(self.dtype, 'norm1')(x), rope, train)
    memory = _norm(self.dtype, 'norm_y')(memory)
    x = x + CrossAttention(self.num_heads, self.dtype, name='cross_attn')(
        _norm(self.dtype, 'norm2')(x), memory, rope, memory_rope, train)
    mlp = Mlp(int(width * self.mlp_ratio), self.dtype, name='mlp')
    return x + mlp(_norm(self.dtype, 'norm3')(x))
