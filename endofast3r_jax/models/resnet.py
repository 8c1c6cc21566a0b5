"""ResNet-18 encoder for one or several stacked images (AF-SfMLearner's ``ResnetEncoder``).

Module names mirror torchvision's (``conv1``, ``bn1``, ``layer{1..4}_{j}`` with ``conv1``,
``bn1``, ``conv2``, ``bn2``, ``downsample_conv``, ``downsample_bn``), so the importer in
``weights/af_sfmlearner.py`` is a rename. The input is used as is: AF-SfMLearner comments out
Monodepth2's (x − 0.45) / 0.225 normalisation.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

RESNET_STAGES = {18: (2, 2, 2, 2)}
ENCODER_CHANNELS = (64, 64, 128, 256, 512)

# torchvision's ResNet init: kaiming_normal_(mode='fan_out', nonlinearity='relu').
_conv_init = nn.initializers.variance_scaling(2.0, 'fan_out', 'normal')


class BatchNorm(nn.Module):
  """BatchNorm2d with PyTorch semantics on NHWC: eps 1e-5, momentum 0.1 (Flax's 0.9).

  Training normalises with the biased batch variance but, like torch, updates the running
  variance with the unbiased one (n / (n − 1)); Flax's own BatchNorm uses the biased one.
  ``calls`` > 1 says the batch stacks that many equal, independent calls: in training each
  is normalised with its own statistics and the running averages advance once per call, in
  order, exactly as that many successive torch calls would. Params ``scale``/``bias``;
  batch_stats ``mean``/``var``.
  """
  momentum: float = 0.9
  epsilon: float = 1e-5
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False, calls: int = 1) -> jnp.ndarray:
    features = x.shape[-1]
    scale = self.param('scale', nn.initializers.ones, (features,))
    bias = self.param('bias', nn.initializers.zeros, (features,))
    ra_mean = self.variable('batch_stats', 'mean', jnp.zeros, (features,), jnp.float32)
    ra_var = self.variable('batch_stats', 'var', jnp.ones, (features,), jnp.float32)
    if x.shape[0] % calls:
      raise ValueError(f'BatchNorm: batch {x.shape[0]} does not split into {calls} calls')
    x32 = x.astype(jnp.float32).reshape((calls, x.shape[0] // calls) + x.shape[1:])
    if train:
      axes = tuple(range(1, x32.ndim - 1))
      mean = x32.mean(axis=axes, keepdims=True)
      var = jnp.square(x32 - mean).mean(axis=axes, keepdims=True)
      if not self.is_initializing():
        count = x32[0].size // features
        call_means = mean.reshape(calls, features)
        unbiased = var.reshape(calls, features) * (count / max(count - 1, 1))
        for call in range(calls):
          ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * call_means[call]
          ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * unbiased[call]
    else:
      mean, var = ra_mean.value, ra_var.value
    y = (x32 - mean) * (scale * jax.lax.rsqrt(var + self.epsilon)) + bias
    return y.reshape(x.shape).astype(self.dtype or x.dtype)


def _conv(features: int, kernel: int, stride: int, name: str, dtype: Any) -> nn.Conv:
  pad = kernel // 2
  return nn.Conv(features, (kernel, kernel), (stride, stride), padding=((pad, pad), (pad, pad)),
                 use_bias=False, kernel_init=_conv_init, dtype=dtype, name=name)


class BasicBlock(nn.Module):
  """torchvision's BasicBlock: two 3x3 convs with BN, identity or 1x1-conv shortcut."""
  features: int
  stride: int = 1
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False, calls: int = 1) -> jnp.ndarray:
    y = _conv(self.features, 3, self.stride, 'conv1', self.dtype)(x)
    y = nn.relu(BatchNorm(dtype=self.dtype, name='bn1')(y, train, calls))
    y = _conv(self.features, 3, 1, 'conv2', self.dtype)(y)
    y = BatchNorm(dtype=self.dtype, name='bn2')(y, train, calls)
    if self.stride != 1 or x.shape[-1] != self.features:
      x = _conv(self.features, 1, self.stride, 'downsample_conv', self.dtype)(x)
      x = BatchNorm(dtype=self.dtype, name='downsample_bn')(x, train, calls)
    return nn.relu(y + x)


class ResNetEncoder(nn.Module):
  """ResNet-18 features [64 @ H/2, 64 @ H/4, 128 @ H/8, 256 @ H/16, 512 @ H/32].

  ``num_input_images`` images arrive stacked along channels: x [B, H, W, 3·n]. ``calls``:
  the batch stacks that many independent calls (see :class:`BatchNorm`).
  """
  num_layers: int = 18
  num_input_images: int = 1
  base_width: int = ENCODER_CHANNELS[0]  # 64 is ResNet-18; smaller widths are for demos/tests
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False,
               calls: int = 1) -> tuple[jnp.ndarray, ...]:
    if self.num_layers not in RESNET_STAGES:
      raise ValueError(f'ResNetEncoder: num_layers {self.num_layers} not supported '
                       f'(have {sorted(RESNET_STAGES)})')
    if x.ndim != 4 or x.shape[-1] != 3 * self.num_input_images:
      raise ValueError(f'ResNetEncoder: expected [B, H, W, {3 * self.num_input_images}] input, '
                       f'got {x.shape}')
    channels = [c * self.base_width // ENCODER_CHANNELS[0] for c in ENCODER_CHANNELS]
    y = _conv(channels[0], 7, 2, 'conv1', self.dtype)(x)
    y = nn.relu(BatchNorm(dtype=self.dtype, name='bn1')(y, train, calls))
    features = [y]
    y = nn.max_pool(y, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
    for stage, blocks in enumerate(RESNET_STAGES[self.num_layers]):
      width = channels[stage + 1]
      for j in range(blocks):
        stride = 2 if (stage > 0 and j == 0) else 1
        block = BasicBlock(width, stride, dtype=self.dtype, name=f'layer{stage + 1}_{j}')
        y = block(y, train, calls)
      features.append(y)
    return tuple(features)
