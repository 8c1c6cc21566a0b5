"""DINOv2 vision transformer (patch 14) as used by Depth Anything V2, in ``flax.linen``.

Pre-norm blocks with LayerScale, exact (erf) GELU and LayerNorm eps 1e-6. Attention keeps
separate ``query``/``key``/``value`` projections (each an :class:`AdaptedDense`) so that PEFT
adapters can target q and v; the original fused ``qkv`` weight is split on import.

Learned position embeddings live on a 37x37 grid (518 px) and are resampled to the patch grid
of the input with one of two rules (``pos_embed_interpolation``):

- ``'hf'``: HF transformers' Dinov2 (>= 4.45, after PR #33226), which Endo-FASt3r runs:
  bicubic to the explicit size (P_h, P_w), so the coordinate scale is 37 / P.
- ``'original'``: the Depth-Anything-V2 repository: bicubic with
  ``scale_factor = (P + 0.1) / 37``; torch then samples with the scale 37 / (P + 0.1), so an axis
  with P = 37 is still resampled when the other differs.

Both skip the resampling only when the grid has 37*37 patches and the input is square, and both
use PyTorch's bicubic (A = -0.75, clamped taps, no antialias) from :mod:`endofast3r_jax.resize`.
Inputs whose sides are not multiples of 14 are floored to whole patches by the stride-14 patch
convolution, as HF does (256x320 -> 18x22 patches).
"""

from __future__ import annotations

import dataclasses
import chex
import flax.linen as nn
import jax.numpy as jnp

from endofast3r_jax import resize
from endofast3r_jax.adapters import AdaptedDense, AdapterSpec
from endofast3r_jax.models.activations import exact_gelu
from endofast3r_jax.models.attention import dot_product_attention
from endofast3r_jax.models import remat

POS_EMBED_INTERPOLATIONS = ('hf', 'original')
_ORIGINAL_OFFSET = 0.1  # the Depth-Anything-V2 / DINOv2 `interpolate_offset`


@dataclasses.dataclass(frozen=True)
class ViTConfig:
  """Sizes of one DINOv2 backbone."""
  width: int
  depth: int
  num_heads: int
  out_indices: tuple[int, ...]  # 0-based blocks whose outputs feed the DPT neck
  mlp_ratio: int = 4
  patch_size: int = 14
  pos_grid: int = 37  # the pretrained position-embedding grid (518 / 14)


VARIANTS = {
    'vits': ViTConfig(width=384, depth=12, num_heads=6, out_indices=(2, 5, 8, 11)),
    'vitb': ViTConfig(width=768, depth=12, num_heads=12, out_indices=(2, 5, 8, 11)),
    'vitl': ViTConfig(width=1024, depth=24, num_heads=16, out_indices=(4, 11, 17, 23)),
}


def interpolate_pos_embed(pos_embed: jnp.ndarray, grid_hw: tuple[int, int],
                          image_hw: tuple[int, int], rule: str = 'hf') -> jnp.ndarray:
  """Resample ``pos_embed`` [1, 1 + G*G, D] (CLS first) to a ``grid_hw`` patch grid.

  ``image_hw`` is the input size in pixels; it only decides the square-518 shortcut that both
  references take. The interpolation runs in float32 and returns float32.
  """
  if rule not in POS_EMBED_INTERPOLATIONS:
    raise ValueError(f'pos_embed_interpolation must be one of {POS_EMBED_INTERPOLATIONS}, '
                     f'got {rule!r}')
  num_positions = pos_embed.shape[1] - 1
  grid = int(round(num_positions ** 0.5))
  if grid * grid != num_positions:
    raise ValueError(f'pos_embed has {num_positions} patch positions, not a square grid')
  ph, pw = grid_hw
  if ph * pw == num_positions and image_hw[0] == image_hw[1]:
    return pos_embed.astype(jnp.float32)
  cls_pos = pos_embed[:, :1].astype(jnp.float32)
  patch_pos = pos_embed[:, 1:].astype(jnp.float32).reshape(1, grid, grid, -1)
  if rule == 'hf':
    patch_pos = resize.resize_bicubic(patch_pos, size=(ph, pw))
  else:
    factors = ((ph + _ORIGINAL_OFFSET) / grid, (pw + _ORIGINAL_OFFSET) / grid)
    patch_pos = resize.resize_bicubic(patch_pos, scale_factor=factors)
    if patch_pos.shape[1:3] != (ph, pw):  # the original asserts the same
      raise ValueError(f'pos-embed resampled to {patch_pos.shape[1:3]}, expected {(ph, pw)}')
  return jnp.concatenate([cls_pos, patch_pos.reshape(1, ph * pw, -1)], axis=1)


class LayerScale(nn.Module):
  """Per-channel learned scale ``gamma`` (DINOv2 ``ls1``/``ls2``)."""
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    gamma = self.param('gamma', nn.initializers.ones, (x.shape[-1],))
    return x * gamma.astype(self.dtype or x.dtype)


class Attention(nn.Module):
  """Multi-head self-attention with separate (optionally adapted) q/k/v projections."""
  num_heads: int
  query_adapter: AdapterSpec | None = None
  value_adapter: AdapterSpec | None = None
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    batch, tokens, width = x.shape
    head_dim = width // self.num_heads
    split = lambda t: t.reshape(batch, tokens, self.num_heads, head_dim)
    q = split(AdaptedDense(width, self.query_adapter, self.dtype, name='query')(x, train=train))
    k = split(AdaptedDense(width, None, self.dtype, name='key')(x, train=train))
    v = split(AdaptedDense(width, self.value_adapter, self.dtype, name='value')(x, train=train))
    out = dot_product_attention(q, k, v, scale=head_dim ** -0.5, inference=not train)
    return AdaptedDense(width, None, self.dtype, name='proj')(out.reshape(batch, tokens, width))


class Mlp(nn.Module):
  hidden: int
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    y = AdaptedDense(self.hidden, None, self.dtype, name='fc1')(x)
    y = exact_gelu(y)
    return AdaptedDense(x.shape[-1], None, self.dtype, name='fc2')(y)


class Block(nn.Module):
  """x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x)))."""
  num_heads: int
  mlp_ratio: int = 4
  query_adapter: AdapterSpec | None = None
  value_adapter: AdapterSpec | None = None
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    norm = lambda name: nn.LayerNorm(epsilon=1e-6, dtype=self.dtype, name=name)
    y = Attention(self.num_heads, self.query_adapter, self.value_adapter, self.dtype,
                  name='attn')(norm('norm1')(x), train=train)
    x = x + LayerScale(self.dtype, name='ls1')(y)
    y = Mlp(x.shape[-1] * self.mlp_ratio, self.dtype, name='mlp')(norm('norm2')(x))
    return x + LayerScale(self.dtype, name='ls2')(y)


class DinoV2(nn.Module):
  """DINOv2 backbone returning the normalised patch tokens of ``config.out_indices``.

  ``adapters`` holds one spec (or None) per block, applied to that block's query and value
  projections; empty means no adapters anywhere.
  """
  config: ViTConfig
  pos_embed_interpolation: str = 'hf'
  adapters: tuple[AdapterSpec | None, ...] = ()
  dtype: jnp.dtype | None = None
  remat: bool = False
  loop_blocks: bool = True  # equal neighbours as one loop (remat.call_sequence)

  @nn.compact
  def __call__(self, x: jnp.ndarray, masks: jnp.ndarray | None = None,
               train: bool = False) -> tuple[jnp.ndarray, ...]:
    """x [B,H,W,3] -> one [B, H//14, W//14, D] map per out index (CLS dropped).

    ``masks`` [B, P_h*P_w] bool optionally replaces patch tokens by the learned mask token, as
    in DINOv2 masked-image pretraining.
    """
    cfg = self.config
    chex.assert_rank(x, 4)
    if self.adapters and len(self.adapters) != cfg.depth:
      raise ValueError(f'got {len(self.adapters)} adapter specs for {cfg.depth} blocks')
    batch, height, width = x.shape[:3]
    dtype = self.dtype or x.dtype
    grid_hw = (height // cfg.patch_size, width // cfg.patch_size)
    if min(grid_hw) < 1:
      raise ValueError(f'input {height}x{width} is smaller than one {cfg.patch_size}px patch')

    tokens = nn.Conv(cfg.width, (cfg.patch_size, cfg.patch_size), strides=cfg.patch_size,
                     padding='VALID', dtype=self.dtype, name='patch_embed')(x)
    tokens = tokens.reshape(batch, grid_hw[0] * grid_hw[1], cfg.width)
    mask_token = self.param('mask_token', nn.initializers.zeros, (1, cfg.width))
    if masks is not None:
      chex.assert_shape(masks, (batch, tokens.shape[1]))
      tokens = jnp.where(masks[..., None], mask_token.astype(dtype), tokens)
    cls_token = self.param('cls_token', nn.initializers.normal(1e-6), (1, 1, cfg.width))
    pos_embed = self.param('pos_embed', nn.initializers.normal(0.02),
                           (1, 1 + cfg.pos_grid ** 2, cfg.width))
    tokens = jnp.concatenate([jnp.broadcast_to(cls_token.astype(dtype), (batch, 1, cfg.width)),
                              tokens], axis=1)
    tokens = tokens + interpolate_pos_embed(pos_embed, grid_hw, (height, width),
                                            self.pos_embed_interpolation).astype(dtype)

    norm = nn.LayerNorm(epsilon=1e-6, dtype=self.dtype, name='norm')
    specs = self.adapters or (None,) * cfg.depth
    blocks = [Block(cfg.num_heads, cfg.mlp_ratio, spec, spec, self.dtype, name=f'blocks_{i}')
              for i, spec in enumerate(specs)]
    taken, start = {}, 0
    # Every block runs (and so has parameters), those after the last out index too.
    for end in sorted(set(cfg.out_indices) | {cfg.depth - 1}):
      tokens = remat.call_sequence(blocks[start:end + 1], tokens, rematerialise=self.remat,
                                   loop=self.loop_blocks, train=train)
      if end in cfg.out_indices:
        taken[end] = norm(tokens)[:, 1:].reshape(batch, *grid_hw, cfg.width)
      start = end + 1
    return tuple(taken[i] for i in cfg.out_indices)

