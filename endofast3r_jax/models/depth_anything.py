"""Depth Anything V2 (DINOv2 + DPT) with the zero-shot and the Endo-FASt3r heads.

``DepthAnythingV2`` has three parameter groups, ``backbone`` (DINOv2), ``neck`` (DPT) and
``head`` (conv1/conv2/conv3, the same weights for both heads):

- ``head='relative'``: ``x [B,H,W,3] -> [B, 14*P_h, 14*P_w]`` relative disparity, exactly HF
  ``DepthAnythingForDepthEstimation(...).predicted_depth`` (ReLU output, max_depth 1).
- ``head='endofast3r'``: a tuple of four disparities in (0, 1), index s = scale s with shape
  [B, H//2^s, W//2^s, 1]; scale s is the shared head applied to fused map 3 - s (the finest
  fused map gives full resolution; docs/depth.md).

The caller normalises the input: Endo-FASt3r feeds raw [0, 1] RGB at 256x320, the zero-shot
model expects :func:`preprocess_for_depth_anything`.
"""

from __future__ import annotations

import dataclasses

import chex
import cv2
import flax.linen as nn
import jax.numpy as jnp
import ml_collections
import numpy as np

from endofast3r_jax import adapters, resize
from endofast3r_jax.geometry import disp_to_depth  # re-exported: the depth head's output rule
from endofast3r_jax.adapters import AdapterSpec
from endofast3r_jax.models.dinov2 import VARIANTS, DinoV2, ViTConfig
from endofast3r_jax.models.dpt import DPTNeck, DepthHead

HEADS = ('relative', 'endofast3r')
NUM_SCALES = 4
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# DPT sizes per backbone variant (Depth-Anything-V2 run.py).
DPT_SIZES = {
    'vits': (64, (48, 96, 192, 384)),
    'vitb': (128, (96, 192, 384, 768)),
    'vitl': (256, (256, 512, 1024, 1024)),
}


class DepthAnythingV2(nn.Module):
  """DINOv2 backbone + DPT neck + one depth head; see the module docstring for the outputs."""
  backbone_config: ViTConfig
  features: int
  out_channels: tuple[int, int, int, int]
  head: str = 'relative'
  pos_embed_interpolation: str = 'hf'
  adapters: tuple[AdapterSpec | None, ...] = ()
  dtype: jnp.dtype | None = None
  remat: bool = False
  loop_blocks: bool = True

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False):
    if self.head not in HEADS:
      raise ValueError(f'depth head must be one of {HEADS}, got {self.head!r}')
    chex.assert_rank(x, 4)
    chex.assert_axis_dimension(x, 3, 3)
    maps = DinoV2(self.backbone_config, self.pos_embed_interpolation, self.adapters, self.dtype,
                  self.remat, self.loop_blocks, name='backbone')(x, train=train)
    fused = DPTNeck(self.features, self.out_channels, self.dtype, name='neck')(maps)
    activation = 'relu' if self.head == 'relative' else 'sigmoid'
    head = DepthHead(activation=activation, dtype=self.dtype, name='head')
    if self.head == 'relative':
      patch = self.backbone_config.patch_size
      size = (maps[0].shape[1] * patch, maps[0].shape[2] * patch)
      return head(fused[-1], size)[..., 0].astype(jnp.float32)
    height, width = x.shape[1:3]
    return tuple(
        head(fused[NUM_SCALES - 1 - s], (height // 2 ** s, width // 2 ** s)).astype(jnp.float32)
        for s in range(NUM_SCALES))


def build_depth_anything(variant: str = 'vits', head: str = 'relative',
                         pos_embed_interpolation: str = 'hf',
                         adapter_specs: tuple[AdapterSpec | None, ...] = (),
                         dtype: jnp.dtype = jnp.float32, remat: bool = False,
                         loop_blocks: bool = True, width: int | None = None,
                         depth: int | None = None,
                         num_heads: int | None = None, features: int | None = None,
                         out_channels: tuple[int, ...] | None = None,
                         out_indices: tuple[int, ...] | None = None) -> DepthAnythingV2:
  """A ``DepthAnythingV2`` of a named variant; the keyword sizes override it (tests)."""
  if variant not in VARIANTS:
    raise ValueError(f'depth variant must be one of {sorted(VARIANTS)}, got {variant!r}')
  overrides = {k: v for k, v in dict(width=width, depth=depth, num_heads=num_heads).items()
               if v is not None}
  if out_indices is not None:
    overrides['out_indices'] = tuple(int(i) for i in out_indices)
  vit = dataclasses.replace(VARIANTS[variant], **overrides)
  if len(vit.out_indices) != NUM_SCALES or max(vit.out_indices) >= vit.depth:
    raise ValueError(f'out_indices {vit.out_indices} must name {NUM_SCALES} of the '
                     f'{vit.depth} blocks')
  default_features, default_channels = DPT_SIZES[variant]
  channels = tuple(int(c) for c in (out_channels or default_channels))
  if len(channels) != NUM_SCALES:
    raise ValueError(f'out_channels must have {NUM_SCALES} entries, got {channels}')
  return DepthAnythingV2(backbone_config=vit, features=int(features or default_features),
                         out_channels=channels, head=head,
                         pos_embed_interpolation=pos_embed_interpolation,
                         adapters=tuple(adapter_specs), dtype=dtype, remat=remat,
                         loop_blocks=loop_blocks)


def depth_model_from_config(depth_cfg: ml_collections.ConfigDict, dtype: jnp.dtype = jnp.float32,
                            remat: bool = False, gradient_fence: bool = False,
                            loop_blocks: bool = True) -> DepthAnythingV2:
  """The depth network described by ``config.model.depth`` (adapters on query and value)."""
  width = depth_cfg.width or VARIANTS[depth_cfg.variant].width
  specs = adapters.block_specs(width, width, gradient_fence=gradient_fence, **depth_cfg.adapter)
  blocks = depth_cfg.depth or VARIANTS[depth_cfg.variant].depth
  if all(s is None for s in specs):
    specs = ()
  elif len(specs) != blocks:
    raise ValueError(f'model.depth.adapter.ranks has {len(specs)} entries for {blocks} blocks')
  return build_depth_anything(
      depth_cfg.variant, depth_cfg.head, depth_cfg.pos_embed_interpolation, specs, dtype, remat,
      loop_blocks, width=depth_cfg.width, depth=depth_cfg.depth, num_heads=depth_cfg.num_heads,
      features=depth_cfg.features, out_channels=depth_cfg.out_channels,
      out_indices=depth_cfg.out_indices)


def zero_shot_input_size(height: int, width: int, input_size: int = 518,
                         multiple: int = 14) -> tuple[int, int]:
  """The original ``Resize(keep_aspect_ratio, 'lower_bound', ensure_multiple_of=14)`` size.

  scale = max(input_size / h, input_size / w); each side becomes round(scale * side / 14) * 14
  (numpy's round-half-even), or the ceil multiple if that falls below ``input_size``.
  """
  scale = max(input_size / height, input_size / width)

  def constrain(side: float) -> int:
    y = int(np.round(side / multiple) * multiple)
    return int(np.ceil(side / multiple) * multiple) if y < input_size else y

  return constrain(scale * height), constrain(scale * width)


def imagenet_normalize(image_rgb01):
  """DA V2's input normalisation of [..., 3] RGB in [0, 1] (numpy or jax arrays)."""
  return (image_rgb01 - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD,
                                                                             np.float32)


def preprocess_for_depth_anything(image_rgb01: np.ndarray, input_size: int = 518) -> np.ndarray:
  """Zero-shot input of the original repository: [H,W,3] RGB in [0,1] -> [1,h,w,3] float32.

  cv2 INTER_CUBIC keep-aspect resize (:func:`zero_shot_input_size`) in float64, then ImageNet
  normalisation, as ``DepthAnythingV2.image2tensor`` (BGR->RGB and /255 are the caller's).
  """
  image = np.asarray(image_rgb01, dtype=np.float64)
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f'expected one [H, W, 3] RGB image, got shape {image.shape}')
  height, width = zero_shot_input_size(image.shape[0], image.shape[1], input_size)
  image = cv2.resize(image, (width, height), interpolation=cv2.INTER_CUBIC)
  image = (image - np.asarray(IMAGENET_MEAN)) / np.asarray(IMAGENET_STD)
  return image.astype(np.float32)[None]


def postprocess_relative_depth(disparity: jnp.ndarray, image_hw: tuple[int, int]) -> jnp.ndarray:
  """[B,h,w] network disparity -> [B,H,W] at the image size (bilinear, align_corners=True)."""
  chex.assert_rank(disparity, 3)
  return resize.resize_bilinear(disparity[..., None], image_hw, align_corners=True)[..., 0]
