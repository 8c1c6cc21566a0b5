"""Reloc3r relative-pose network (CroCo ViT-L encoder, shared ViT-B decoder) and its pose heads.

``Reloc3r()(view1, view2)`` takes two NHWC views in [-1, 1] of the same size (multiples of 16)
and returns ``{'pose': T [B, 4, 4], 'tokens': (dec1_last, dec2_last)}`` where T maps view-2
camera coordinates into view-1 camera coordinates (T_{2→1} = inv(c2w₁)·c2w₂, docs/pose.md).
``Reloc3r().pair_poses(views, first, second)`` poses the pairs (views[first[p]],
views[second[p]]) of a set of distinct views, each encoded once, and skips the work that only
the tokens need (view 1's last decoder layer) unless ``tokens=True``.
Heads:
- ``reloc3r``: the original head (9-D rotation, SVD orthogonalisation with det +1);
- ``reloc3rx``: Endo-FASt3r's head (axis-angle and translation, both ×0.001, Rodrigues;
  docs/pose.md). Its fresh init is PyTorch's default Linear/Conv init, as the
  reference constructs a new ``PoseHead`` after loading Reloc3r.

Preprocessing: ``preprocess_for_reloc3r`` is the jit-able float version of Endo-FASt3r's
``prepare_images``; ``reloc3r_input_geometry`` and ``preprocess_reloc3r_image`` give Reloc3r's
own 224 / 512 zero-shot rules on the host (PIL, as the reference).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from endofast3r_jax import adapters, geometry
from endofast3r_jax.adapters import AdapterSpec
from endofast3r_jax.models import croco, remat
from endofast3r_jax.resize import resize_bicubic

HEADS = ('reloc3r', 'reloc3rx')
RELOC3RX_OUTPUT_SCALE = 0.001  # convert_pose_to_4x4: out_r, out_t = 0.001 * out_r, 0.001 * out_t


# ------------------------------------------------------------------ initialisers
def _torch_kernel_init() -> nn.initializers.Initializer:
  """torch Linear/Conv default weight init: kaiming_uniform(a=√5) = U(±1/sqrt(fan_in))."""
  return nn.initializers.variance_scaling(1.0 / 3.0, 'fan_in', 'uniform')


def _torch_bias_init(fan_in: int) -> nn.initializers.Initializer:
  """torch Linear/Conv default bias init: U(±1/sqrt(fan_in))."""
  bound = 1.0 / math.sqrt(fan_in)

  def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
    return jax.random.uniform(key, shape, dtype, -bound, bound)

  return init


# ------------------------------------------------------------------ rotations
def svd_orthogonalize(m: jnp.ndarray) -> jnp.ndarray:
  """Reloc3r's 9-D → SO(3): unit-normalise the rows, R = U diag(1, 1, det(U Vᵀ)) Vᵀ.

  The reference runs ``torch.svd`` on the transpose (which returns V, not Vᴴ); the result
  is the same rotation (docs/pose.md).
  """
  chex.assert_shape(m, (..., 3, 3))
  m = m / jnp.maximum(jnp.linalg.norm(m, axis=-1, keepdims=True), 1e-12)
  u, _, vh = jnp.linalg.svd(m)
  det = jnp.linalg.det(u @ vh)
  u = u.at[..., :, 2].multiply(det[..., None])
  return u @ vh


def _pose_matrix(rotation: jnp.ndarray, translation: jnp.ndarray) -> jnp.ndarray:
  top = jnp.concatenate([rotation, translation[..., :, None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


# ------------------------------------------------------------------ pose head
class ResConvBlock(nn.Module):
  """Three 1×1 convs with ReLU and an identity skip: r + relu(c3(relu(c2(relu(c1 r)))))."""
  kernel_init: nn.initializers.Initializer

  @nn.compact
  def __call__(self, r: jnp.ndarray) -> jnp.ndarray:
    channels = r.shape[-1]
    x = r
    for i in (1, 2, 3):
      x = nn.relu(nn.Conv(channels, (1, 1), kernel_init=self.kernel_init,
                          bias_init=_torch_bias_init(channels), name=f'res_conv{i}')(x))
    return r + x


class PoseHead(nn.Module):
  """marepo/Reloc3r pose regression head on the final decoder tokens of one view.

  proj → patch grid → 2 ResConvBlocks → mean over tokens → more_mlps → fc_t, fc_rot.
  Runs in float32 whatever the backbone dtype (the reference disables autocast for the head).
  """
  kind: str = 'reloc3r'
  width: int = 1024  # 4·patch²
  num_res_blocks: int = 2
  output_scale: float = RELOC3RX_OUTPUT_SCALE  # reloc3rx only

  @nn.compact
  def __call__(self, tokens: jnp.ndarray, grid: tuple[int, int]) -> jnp.ndarray:
    if self.kind not in HEADS:
      raise ValueError(f'unknown pose head {self.kind!r}; expected one of {HEADS}')
    batch, num_tokens, dec_width = tokens.shape
    if num_tokens != grid[0] * grid[1]:
      raise ValueError(f'PoseHead: {num_tokens} tokens do not fill a {grid[0]}x{grid[1]} grid')
    if self.kind == 'reloc3r':
      # Reloc3r._init_weights: xavier Linears with zero bias; its Conv2ds keep torch's default.
      linear_init, linear_bias = croco.dense_kernel_init, (lambda _: nn.initializers.zeros)
    else:  # a freshly constructed torch PoseHead: default init everywhere
      linear_init, linear_bias = _torch_kernel_init(), _torch_bias_init
    dense = lambda features, fan_in, name: nn.Dense(
        features, kernel_init=linear_init, bias_init=linear_bias(fan_in), name=name)

    x = dense(self.width, dec_width, 'proj')(tokens.astype(jnp.float32))
    x = x.reshape(batch, grid[0], grid[1], self.width)  # tokens are row-major over the grid
    for i in range(self.num_res_blocks):
      x = ResConvBlock(_torch_kernel_init(), name=f'res_conv_{i}')(x)
    x = jnp.mean(x, axis=(1, 2))
    x = nn.relu(dense(self.width, self.width, 'more_mlps_0')(x))
    x = nn.relu(dense(self.width, self.width, 'more_mlps_2')(x))
    translation = dense(3, self.width, 'fc_t')(x)
    if self.kind == 'reloc3r':
      rotation = svd_orthogonalize(dense(9, self.width, 'fc_rot')(x).reshape(batch, 3, 3))
      return _pose_matrix(rotation, translation)
    axis_angle = dense(3, self.width, 'fc_rot')(x)
    return geometry.pose_from_axis_angle(self.output_scale * axis_angle,
                                         self.output_scale * translation)


# ------------------------------------------------------------------ the network
class PatchEmbed(nn.Module):
  """Conv(3 → width, k = s = patch) flattened row-major (ManyAR_PatchEmbed)."""
  width: int
  patch_size: int = 16
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, images: jnp.ndarray) -> jnp.ndarray:
    fan_in = 3 * self.patch_size ** 2
    # PatchEmbed._init_weights: xavier_uniform on the weight viewed as [out, in·k·k].
    kernel_init = nn.initializers.variance_scaling(1.0, 'fan_avg', 'uniform', in_axis=(0, 1, 2),
                                                   out_axis=-1)
    x = nn.Conv(self.width, (self.patch_size, self.patch_size), strides=self.patch_size,
                padding='VALID', dtype=self.dtype, kernel_init=kernel_init,
                bias_init=_torch_bias_init(fan_in), name='proj')(images)
    return x.reshape(x.shape[0], -1, self.width)


class Reloc3r(nn.Module):
  """Reloc3r / Reloc3rX. Param names: patch_embed, enc_blocks_{i}, enc_norm, decoder_embed,
  dec_blocks_{i}, dec_norm, head.

  ``enc_adapters`` / ``dec_adapters`` hold one ``AdapterSpec | None`` per block for the fused
  self-attention ``qkv`` (empty = no adapters). ``remat`` rematerialises each transformer block;
  ``loop_blocks`` runs each stretch of equal blocks as one loop (``remat.call_sequence``).
  ``dtype`` is the backbone compute dtype; params and the head stay float32.
  """
  enc_width: int = 1024
  enc_depth: int = 24
  enc_heads: int = 16
  dec_width: int = 768
  dec_depth: int = 12
  dec_heads: int = 12
  mlp_ratio: float = 4.0
  patch_size: int = 16
  head: str = 'reloc3rx'
  head_width: int = 1024
  head_output_scale: float = RELOC3RX_OUTPUT_SCALE
  enc_adapters: tuple[AdapterSpec | None, ...] = ()
  dec_adapters: tuple[AdapterSpec | None, ...] = ()
  rope_base: float = croco.ROPE_BASE
  remat: bool = False
  loop_blocks: bool = True
  dtype: jnp.dtype | None = None

  def _adapter(self, specs: tuple[AdapterSpec | None, ...], i: int, depth: int,
               what: str) -> AdapterSpec | None:
    if not specs:
      return None
    if len(specs) != depth:
      raise ValueError(f'Reloc3r: {len(specs)} {what} adapter specs for {depth} blocks')
    return specs[i]

  def encode(self, images: jnp.ndarray, train: bool = False) -> tuple[jnp.ndarray, np.ndarray]:
    """``[B, H, W, 3]`` → encoder tokens ``[B, N, enc_width]`` (after enc_norm), positions."""
    p = self.patch_size
    _, height, width, _ = images.shape
    if height % p or width % p:
      raise ValueError(f'Reloc3r: image size {height}x{width} is not a multiple of {p}')
    positions = croco.patch_positions(height // p, width // p)
    rope = croco.rope_tables(positions, self.enc_width // self.enc_heads, self.rope_base)
    x = PatchEmbed(self.enc_width, p, self.dtype, name='patch_embed')(images)
    blocks = [croco.EncoderBlock(self.enc_heads, self.mlp_ratio,
                                 self._adapter(self.enc_adapters, i, self.enc_depth, 'encoder'),
                                 self.dtype, name=f'enc_blocks_{i}')
              for i in range(self.enc_depth)]
    x = remat.call_sequence(blocks, x, rematerialise=self.remat, loop=self.loop_blocks,
                            rope=rope, train=train)
    x = nn.LayerNorm(epsilon=croco.LAYER_NORM_EPS, dtype=self.dtype, name='enc_norm')(x)
    return x, positions

  def decode(self, x1: jnp.ndarray, x2: jnp.ndarray, positions: np.ndarray, train: bool = False,
             view1_last: bool = True) -> tuple[jnp.ndarray | None, jnp.ndarray]:
    """Symmetric decoder, shared weights, on ``decoder_embed``-ed tokens: layer l maps
    (x1, x2) → (blk(x1, x2), blk(x2, x1)); then dec_norm.

    ``view1_last=False`` skips view 1's update in the last layer, which only its own tokens
    would use (the head reads view 2): returns ``(None, dec2)``, dec2 unchanged.
    """
    batch = x1.shape[0]
    rope = croco.rope_tables(positions, self.dec_width // self.dec_heads, self.rope_base)
    # Both sides of a layer run as one batch: x = [x1; x2] attends to memory [x2; x1].
    x = jnp.concatenate([x1, x2], axis=0)
    layers = [croco.DecoderBlock(self.dec_heads, self.mlp_ratio,
                                 self._adapter(self.dec_adapters, i, self.dec_depth, 'decoder'),
                                 self.dtype, name=f'dec_blocks_{i}')
              for i in range(self.dec_depth)]
    with_memory = lambda x: (x, jnp.concatenate([x[batch:], x[:batch]], axis=0))
    x = remat.call_sequence(layers[:-1], x, rematerialise=self.remat, loop=self.loop_blocks,
                            feed=with_memory, rope=rope, memory_rope=rope, train=train)
    queries, memory = with_memory(x) if view1_last else (x[batch:], x[:batch])
    x = remat.call(layers[-1], queries, memory, rematerialise=self.remat, rope=rope,
                   memory_rope=rope, train=train)
    x = nn.LayerNorm(epsilon=croco.LAYER_NORM_EPS, dtype=self.dtype, name='dec_norm')(x)
    return (x[:batch], x[batch:]) if view1_last else (None, x)

  @nn.compact
  def pair_poses(self, views: jnp.ndarray, first: Sequence[int], second: Sequence[int],
                 train: bool = False, tokens: bool = False) -> dict[str, Any]:
    """Poses of the pairs (views[first[p]], views[second[p]]) of ``M`` distinct views
    ``[M, H, W, 3]`` in [-1, 1], each view encoded and embedded once (the encoder and
    ``decoder_embed`` act on each image alone).

    ``first`` / ``second``: static indices of view 1 / view 2 of each of the P pairs. Returns
    ``{'pose': [P, 4, 4]}`` (T_{2→1} of each pair) and, with ``tokens``, ``'tokens'``:
    (dec1_last, dec2_last) [P, N, dec_width]; without, view 1's last decoder layer is skipped.
    """
    chex.assert_rank(views, 4)
    chex.assert_axis_dimension(views, 3, 3)
    first, second = np.asarray(first, np.int32), np.asarray(second, np.int32)
    if first.shape != second.shape or first.ndim != 1:
      raise ValueError(f'Reloc3r.pair_poses: first {first.shape} and second {second.shape} '
                       'must be equal-length index lists')
    indices = np.concatenate([first, second])
    if indices.size and (indices.min() < 0 or indices.max() >= views.shape[0]):
      raise ValueError(f'Reloc3r.pair_poses: pair indices out of range for {views.shape[0]} '
                       'views')
    _, height, width, _ = views.shape
    feats, positions = self.encode(views, train)
    embedded = nn.Dense(self.dec_width, dtype=self.dtype, kernel_init=croco.dense_kernel_init,
                        name='decoder_embed')(feats)
    dec1, dec2 = self.decode(embedded[first], embedded[second], positions, train,
                             view1_last=tokens)
    grid = (height // self.patch_size, width // self.patch_size)
    pose = PoseHead(self.head, self.head_width, output_scale=self.head_output_scale,
                    name='head')(dec2, grid)
    return {'pose': pose, 'tokens': (dec1, dec2)} if tokens else {'pose': pose}

  def __call__(self, view1: jnp.ndarray, view2: jnp.ndarray,
               train: bool = False) -> dict[str, Any]:
    """The plain pair API: pose and last decoder tokens of (view1[b], view2[b])."""
    chex.assert_rank([view1, view2], 4)
    chex.assert_equal_shape([view1, view2])
    batch = view1.shape[0]
    return self.pair_poses(jnp.concatenate([view1, view2], axis=0), np.arange(batch),
                           np.arange(batch, 2 * batch), train, tokens=True)


def pose_model_from_config(pose_cfg: Any, dtype: jnp.dtype = jnp.float32,
                           remat: bool = False, gradient_fence: bool = False,
                           loop_blocks: bool = True) -> Reloc3r:
  """Build :class:`Reloc3r` from ``config.model.pose`` (adapters via ``adapters.block_specs``)."""
  enc_width, dec_width = pose_cfg.enc_width, pose_cfg.dec_width
  if pose_cfg.head not in HEADS:
    raise ValueError(f'config.model.pose.head = {pose_cfg.head!r}; expected one of {HEADS}')
  return Reloc3r(
      enc_width=enc_width, enc_depth=pose_cfg.enc_depth, enc_heads=pose_cfg.enc_heads,
      dec_width=dec_width, dec_depth=pose_cfg.dec_depth, dec_heads=pose_cfg.dec_heads,
      mlp_ratio=pose_cfg.mlp_ratio, head=pose_cfg.head, head_width=pose_cfg.head_width,
      head_output_scale=float(pose_cfg.head_output_scale),
      enc_adapters=adapters.block_specs(enc_width, 3 * enc_width, num_blocks=pose_cfg.enc_depth,
                                        gradient_fence=gradient_fence,
                                        **pose_cfg.adapter_encoder),
      dec_adapters=adapters.block_specs(dec_width, 3 * dec_width, num_blocks=pose_cfg.dec_depth,
                                        gradient_fence=gradient_fence,
                                        **pose_cfg.adapter_decoder),
      remat=remat, loop_blocks=loop_blocks, dtype=dtype)


# ------------------------------------------------------------------ preprocessing
def reloc3r_input_geometry(
    height: int, width: int, size: int = 512,
    square_ok: bool = False) -> tuple[tuple[int, int], tuple[int, int, int, int]]:
  """Reloc3r's resize-then-crop rule (``load_images`` / Endo-FASt3r ``prepare_images``).

  Returns ``((resized_h, resized_w), (top, left, crop_h, crop_w))``. size 224: short side to
  224, centre crop 224×224. Otherwise: long side to ``size``, centre crop each side to a
  multiple of 16 (a square image becomes 4:3 unless ``square_ok``).
  """
  if size == 224:
    long_edge = round(size * max(width / height, height / width))
  else:
    long_edge = size
  longest = max(height, width)
  new_w, new_h = int(round(width * long_edge / longest)), int(round(height * long_edge / longest))
  cx, cy = new_w // 2, new_h // 2
  if size == 224:
    half_w = half_h = min(cx, cy)
  else:
    half_w, half_h = ((2 * cx) // 16) * 8, ((2 * cy) // 16) * 8
    if not square_ok and new_w == new_h:
      half_h = 3 * half_w // 4  # the reference's 3*halfw/4 is an integer for every 16-multiple
  return (new_h, new_w), (cy - half_h, cx - half_w, 2 * half_h, 2 * half_w)


def preprocess_for_reloc3r(images01: jnp.ndarray, target_width: int = 512) -> jnp.ndarray:
  """``[B, H, W, 3]`` in [0, 1] → Reloc3r input in [-1, 1]; 256×320 → 410×512 → 400×512.

  The reference converts each frame to uint8 (``ToPILImage``: floor(255 x)) and resizes with
  PIL BICUBIC (a = −0.5, uint8 output). Here the resize is torch's float bicubic (a = −0.75,
  ``resize.resize_bicubic``) clipped to [0, 1], inside jit and without quantisation, so the
  pose input stays on the accelerator and is differentiable; the crop and the long-side rule
  are the reference's. ``target_width`` is the long side (512 for Reloc3r-512).
  """
  chex.assert_rank(images01, 4)
  (new_h, new_w), (top, left, crop_h, crop_w) = reloc3r_input_geometry(
      images01.shape[1], images01.shape[2], size=target_width)
  x = resize_bicubic(images01.astype(jnp.float32), (new_h, new_w))
  x = jnp.clip(x[:, top:top + crop_h, left:left + crop_w], 0.0, 1.0)
  return 2.0 * x - 1.0


def preprocess_reloc3r_image(image: np.ndarray, size: int = 512,
                             square_ok: bool = False) -> np.ndarray:
  """Host-side zero-shot preprocessing exactly as Reloc3r's ``load_images`` (PIL).

  ``image`` is ``[H, W, 3]`` uint8 RGB (or float in [0, 1], quantised like ``ToPILImage``).
  LANCZOS when shrinking, BICUBIC otherwise; returns ``[h, w, 3]`` float32 in [-1, 1].
  """
  image = np.asarray(image)
  if image.dtype != np.uint8:
    image = (np.asarray(image, np.float32) * 255.0).astype(np.uint8)  # torch .byte() truncates
  height, width = image.shape[:2]
  (new_h, new_w), (top, left, crop_h, crop_w) = reloc3r_input_geometry(height, width, size,
                                                                       square_ok)
  pil = Image.fromarray(image).convert('RGB')
  resample = Image.LANCZOS if max(height, width) > max(new_h, new_w) else Image.BICUBIC
  pil = pil.resize((new_w, new_h), resample)
  pil = pil.crop((left, top, left + crop_w, top + crop_h))
  return (np.asarray(pil, np.float32) / 255.0 - 0.5) / 0.5
