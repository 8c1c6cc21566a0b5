"""DPT neck and depth heads of Depth Anything V2, NHWC, in ``flax.linen``.

Neck (``DPTNeck``), for the four backbone maps at the patch grid P:
  reassemble: 1x1 projection, then x4 / x2 transposed convs (kernel = stride), identity, and a
  stride-2 3x3 conv with explicit padding 1 (``'SAME'`` pads (0, 1) on even sizes and differs),
  giving 4P, 2P, P and ceil(P/2); a 3x3 bias-free conv to ``features`` channels each;
  fusion: four FeatureFusion blocks from coarse to fine, each pre-activation residual units, a
  bilinear align_corners=True resize (to the next map's size, the last one x2) and a 1x1 conv.
It returns the fused maps coarse to fine: P, 2P, 4P, 8P (HF's ``fusion_stage`` order).

The deepest fusion block receives one input, so its first residual unit is never used (in HF and
the original alike); it is not created here and its checkpoint keys are dropped on import.

Heads (``DepthHead``): conv1 (3x3, features/2) -> bilinear align_corners=True resize -> conv2
(3x3, 32) -> ReLU -> conv3 (1x1, 1) -> ReLU ('relative', DA-V2 zero-shot) or sigmoid
('endofast3r', the disparity head of Endo-FASt3r, docs/depth.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from endofast3r_jax import resize

REASSEMBLE_FACTORS = (4, 2, 1, 0.5)
_PAD1 = ((1, 1), (1, 1))


def _conv(features: int, kernel: int, dtype, name: str, use_bias: bool = True,
          strides: int = 1) -> nn.Conv:
  padding = _PAD1 if kernel == 3 else 'VALID'
  return nn.Conv(features, (kernel, kernel), strides=strides, padding=padding,
                 use_bias=use_bias, dtype=dtype, name=name)


class PatchUpsample(nn.Module):
  """ConvTranspose2d with kernel == stride and no padding: one k x k patch per input pixel.

  The kernel is stored (k, k, in, out), torch's (in, out, k, k) permuted by (2, 3, 0, 1)
  (``weights.common.conv_transpose``); the patches do not overlap, so the op is an einsum
  followed by depth-to-space.
  """
  features: int
  factor: int
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    k = self.factor
    kernel = self.param('kernel', nn.initializers.lecun_normal(in_axis=2, out_axis=3),
                        (k, k, x.shape[-1], self.features))
    bias = self.param('bias', nn.initializers.zeros, (self.features,))
    dtype = self.dtype or x.dtype
    y = jnp.einsum('bhwc,pqco->bhpwqo', x.astype(dtype), kernel.astype(dtype))
    batch, height, _, width, _, _ = y.shape
    return y.reshape(batch, height * k, width * k, self.features) + bias.astype(dtype)


class ResidualConvUnit(nn.Module):
  """x + conv2(relu(conv1(relu(x)))), 3x3 convs with bias."""
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    features = x.shape[-1]
    y = _conv(features, 3, self.dtype, 'conv1')(nn.relu(x))
    y = _conv(features, 3, self.dtype, 'conv2')(nn.relu(y))
    return x + y


class FeatureFusion(nn.Module):
  """(x + residual_1(skip)) -> residual_2 -> bilinear resize (align_corners=True) -> 1x1 conv."""
  has_skip: bool
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, skip: jnp.ndarray | None,
               size: Sequence[int] | None) -> jnp.ndarray:
    if self.has_skip:
      chex.assert_equal_shape((x, skip))
      x = x + ResidualConvUnit(self.dtype, name='residual_1')(skip)
    x = ResidualConvUnit(self.dtype, name='residual_2')(x)
    size = tuple(size) if size is not None else (2 * x.shape[1], 2 * x.shape[2])
    x = resize.resize_bilinear(x, size, align_corners=True)
    return _conv(x.shape[-1], 1, self.dtype, 'projection')(x)


class DPTNeck(nn.Module):
  """Reassemble + fuse four [B, P_h, P_w, D] token maps into four ``features``-channel maps."""
  features: int
  out_channels: tuple[int, int, int, int]
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, maps: Sequence[jnp.ndarray]) -> tuple[jnp.ndarray, ...]:
    if len(maps) != len(REASSEMBLE_FACTORS):
      raise ValueError(f'the DPT neck takes {len(REASSEMBLE_FACTORS)} maps, got {len(maps)}')
    chex.assert_rank(list(maps), 4)
    pyramid = []
    for i, (x, channels, factor) in enumerate(zip(maps, self.out_channels, REASSEMBLE_FACTORS)):
      x = _conv(channels, 1, self.dtype, f'projects_{i}')(x)
      if factor > 1:
        x = PatchUpsample(channels, int(factor), self.dtype, name=f'resize_{i}')(x)
      elif factor < 1:
        x = _conv(channels, 3, self.dtype, f'resize_{i}', strides=int(1 / factor))(x)
      pyramid.append(_conv(self.features, 3, self.dtype, f'layer_rn_{i}', use_bias=False)(x))

    coarse_to_fine = pyramid[::-1]
    fused, x = [], None
    for j, skip in enumerate(coarse_to_fine):
      size = coarse_to_fine[j + 1].shape[1:3] if j + 1 < len(coarse_to_fine) else None
      block = FeatureFusion(has_skip=j > 0, dtype=self.dtype, name=f'fusion_{j}')
      x = block(skip, None, size) if x is None else block(x, skip, size)
      fused.append(x)
    return tuple(fused)


class DepthHead(nn.Module):
  """conv1 -> resize to ``size`` -> conv2 -> ReLU -> conv3 -> activation, [B, h, w, 1].

  ``activation`` is 'relu' (DA-V2 relative disparity) or 'sigmoid' (Endo-FASt3r disparity).
  """
  hidden: int = 32
  activation: str = 'relu'
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, size: Sequence[int]) -> jnp.ndarray:
    chex.assert_rank(x, 4)
    x = _conv(x.shape[-1] // 2, 3, self.dtype, 'conv1')(x)
    x = resize.resize_bilinear(x, tuple(size), align_corners=True)
    x = nn.relu(_conv(self.hidden, 3, self.dtype, 'conv2')(x))
    x = _conv(1, 1, self.dtype, 'conv3')(x)
    if self.activation == 'relu':
      return nn.relu(x)
    if self.activation == 'sigmoid':
      return jax.nn.sigmoid(x)
    raise ValueError(f"DepthHead activation must be 'relu' or 'sigmoid', got {self.activation!r}")
