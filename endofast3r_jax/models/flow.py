"""AF-SfMLearner's optical-flow ("position") and appearance-flow ("transform") networks.

Both are a two-image ResNet-18 encoder followed by a Monodepth2-style U-Net decoder
(``PositionDecoder`` / ``TransformDecoder``). For i = 4..0 the decoder applies
ConvBlock (ReflectionPad(1) + 3x3 conv + ELU) → nearest ×2 → concat skip feature i−1 (i > 0) →
ConvBlock, and emits a head at scales 0..3 (resolution H/2^s):
- optical flow: a zero-padded 3x3 conv, 2 channels (dy, dx) in full-resolution pixels, no
  activation, initialised with N(0, 1e-5) weights and zero bias;
- appearance flow: a reflection-padded 3x3 conv, 3 channels, tanh.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from endofast3r_jax.models.resnet import ENCODER_CHANNELS, ResNetEncoder

DECODER_CHANNELS = (16, 32, 64, 128, 256)
NUM_SCALES = 4

# torch's default Conv2d init (kaiming_uniform_(a=√5) and the matching bias bound).
_torch_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, 'fan_in', 'uniform')


def _torch_bias_init(fan_in: int):
  bound = 1.0 / fan_in**0.5

  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


class Conv3x3(nn.Module):
  """Reflection (or zero) pad by 1, then a 3x3 conv with bias (Monodepth2's ``Conv3x3``)."""
  features: int
  reflect: bool = True
  kernel_init: Any = None
  zero_bias: bool = False
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    mode = 'reflect' if self.reflect else 'constant'
    x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode=mode)
    fan_in = 9 * x.shape[-1]
    return nn.Conv(self.features, (3, 3), padding='VALID', dtype=self.dtype,
                   kernel_init=self.kernel_init or _torch_kernel_init,
                   bias_init=nn.initializers.zeros if self.zero_bias else _torch_bias_init(fan_in),
                   name='conv')(x)


def upsample_nearest2(x: jnp.ndarray) -> jnp.ndarray:
  """F.interpolate(scale_factor=2, mode='nearest') on NHWC."""
  return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


class FlowDecoder(nn.Module):
  """Monodepth2 U-Net decoder with ``num_outputs`` channels per scale.

  kind 'optical_flow': zero-padded head, no activation (``PositionDecoder``);
  kind 'appearance_flow': reflection-padded head, tanh (``TransformDecoder``).
  Returns a tuple indexed by scale s of [B, H/2^s, W/2^s, num_outputs].
  """
  kind: str
  decoder_channels: Sequence[int] = DECODER_CHANNELS
  dtype: Any = None

  @nn.compact
  def __call__(self, features: Sequence[jnp.ndarray]) -> tuple[jnp.ndarray, ...]:
    if self.kind not in ('optical_flow', 'appearance_flow'):
      raise ValueError(f"FlowDecoder: kind must be 'optical_flow' or 'appearance_flow', "
                       f'got {self.kind!r}')
    if len(features) != 5:
      raise ValueError(f'FlowDecoder: expected 5 encoder features, got {len(features)}')
    outputs = {}
    x = features[-1]
    for i in range(4, -1, -1):
      x = nn.elu(Conv3x3(self.decoder_channels[i], dtype=self.dtype, name=f'upconv_{i}_0')(x))
      x = upsample_nearest2(x)
      if i > 0:
        x = jnp.concatenate([x, features[i - 1].astype(x.dtype)], axis=-1)
      x = nn.elu(Conv3x3(self.decoder_channels[i], dtype=self.dtype, name=f'upconv_{i}_1')(x))
      if i < NUM_SCALES:
        if self.kind == 'optical_flow':
          outputs[i] = Conv3x3(2, reflect=False, kernel_init=nn.initializers.normal(1e-5),
                               zero_bias=True, dtype=self.dtype, name=f'head_{i}')(x)
        else:
          outputs[i] = jnp.tanh(Conv3x3(3, dtype=self.dtype, name=f'head_{i}')(x))
    return tuple(outputs[s].astype(jnp.float32) for s in range(NUM_SCALES))


class FlowNet(nn.Module):
  """Two-image ResNet encoder + FlowDecoder: ``(source, target) -> 4 scales``.

  The encoder sees concat([source, target]) along channels, the reference's input order for
  both the optical-flow net (source f, target 0) and the appearance-flow net
  (registration, target 0). ``calls``: the batch stacks that many independent calls, each
  with its own BatchNorm statistics in training (see ``resnet.BatchNorm``). Params
  ``encoder`` / ``decoder``; BN stats under ``encoder``.
  """
  kind: str
  num_layers: int = 18
  decoder_channels: Sequence[int] = DECODER_CHANNELS
  encoder_width: int = ENCODER_CHANNELS[0]
  dtype: Any = None

  @nn.compact
  def __call__(self, source: jnp.ndarray, target: jnp.ndarray, train: bool = False,
               calls: int = 1) -> tuple[jnp.ndarray, ...]:
    if source.shape != target.shape or source.ndim != 4:
      raise ValueError(f'FlowNet({self.kind}): source {source.shape} and target {target.shape} '
                       'must both be [B, H, W, 3]')
    height, width = source.shape[1:3]
    if height % 32 or width % 32:
      raise ValueError(f'FlowNet({self.kind}): height and width must be multiples of 32, '
                       f'got {height}x{width}')
    x = jnp.concatenate([source, target], axis=-1)
    features = ResNetEncoder(self.num_layers, num_input_images=2, base_width=self.encoder_width,
                             dtype=self.dtype, name='encoder')(x, train, calls)
    return FlowDecoder(self.kind, tuple(self.decoder_channels), dtype=self.dtype,
                       name='decoder')(features)


def flow_net_from_config(flow_cfg, kind: str, dtype=jnp.float32) -> FlowNet:
  """``config.model.flow`` -> the optical-flow or appearance-flow network."""
  return FlowNet(kind, num_layers=int(flow_cfg.resnet_layers),
                 decoder_channels=tuple(flow_cfg.decoder_channels),
                 encoder_width=int(flow_cfg.resnet_width), dtype=dtype)


__all__ = ['ENCODER_CHANNELS', 'DECODER_CHANNELS', 'FlowDecoder', 'FlowNet',
           'flow_net_from_config', 'upsample_nearest2']
