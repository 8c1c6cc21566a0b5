"""Photometric and smoothness losses of the AF-SfMLearner / DARES / Endo-FASt3r objective.

Pure functions on NHWC float32 arrays. Each mirrors one function of the reference
(``layers.py``, ``trainer_end_to_end.py``, torchmetrics' MS-SSIM); docs/objective.md lists the
places where the paper's wording and the code differ.
"""

from __future__ import annotations

from collections.abc import Sequence
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

_HI = jax.lax.Precision.HIGHEST

MS_SSIM_BETAS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


# ------------------------------------------------------------------------------------ SSIM

def _box3(x: jnp.ndarray) -> jnp.ndarray:
  """3x3 mean (stride 1) after ReflectionPad2d(1): nn.AvgPool2d(3, 1) on the padded map."""
  padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode='reflect')
  summed = jax.lax.reduce_window(padded, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 1, 1, 1), 'VALID')
  return summed / 9.0


def ssim_loss(x: jnp.ndarray, y: jnp.ndarray) -> jnp.ndarray:
  """Monodepth2's per-pixel SSIM loss clip((1 - SSIM) / 2, 0, 1) [B, H, W, C].

  3x3 window, reflect padding, C1 = 0.01², C2 = 0.03² (``layers.SSIM``).
  """
  chex.assert_rank(x, 4)
  chex.assert_equal_shape([x, y])
  c1, c2 = 0.01**2, 0.03**2
  # (Co)variances from images shifted by 0.5: the same E[xy] - E[x]E[y], with less float32
  # cancellation (the float32 reference itself is off by up to ~7e-5 on smooth images).
  xc, yc = x - 0.5, y - 0.5
  mu_xc, mu_yc = _box3(xc), _box3(yc)
  mu_x, mu_y = mu_xc + 0.5, mu_yc + 0.5
  sigma_x = _box3(xc * xc) - mu_xc**2
  sigma_y = _box3(yc * yc) - mu_yc**2
  sigma_xy = _box3(xc * yc) - mu_xc * mu_yc
  numerator = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
  denominator = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
  return jnp.clip((1 - numerator / denominator) / 2, 0, 1)


# ------------------------------------------------------------------------------------ MS-SSIM

def gaussian_kernel(sigma: float = 1.5) -> np.ndarray:
  """torchmetrics' normalised 1-D Gaussian of size int(3.5σ + 0.5)·2 + 1 (11 for σ = 1.5)."""
  size = int(3.5 * sigma + 0.5) * 2 + 1
  dist = np.arange((1 - size) / 2, (1 + size) / 2, 1, dtype=np.float32)
  gauss = np.exp(-((dist / np.float32(sigma))**2) / 2).astype(np.float32)
  return gauss / gauss.sum()


@functools.lru_cache(maxsize=64)
def reflect_filter_matrix(size: int, kernel_1d: tuple[float, ...]) -> np.ndarray:
  """[size, size] matrix F with F @ v = the 'valid' 1-D filter of reflect-padded v.

  Row o holds the kernel taps at the padded positions o .. o + taps - 1, each folded back onto
  the source index that ``mode='reflect'`` padding copies (the edge itself is not repeated).
  """
  taps = len(kernel_1d)
  pad = (taps - 1) // 2
  if size <= pad:
    raise ValueError(f'a {taps}-tap reflect-padded filter needs more than {pad} samples, '
                     f'got {size}')
  source = np.abs(np.arange(-pad, size + pad))
  source = np.where(source > size - 1, 2 * (size - 1) - source, source)
  matrix = np.zeros((size, size), np.float32)
  for tap, weight in enumerate(kernel_1d):
    np.add.at(matrix, (np.arange(size), source[tap:tap + size]), np.float32(weight))
  return matrix


def _gaussian_filter(x: jnp.ndarray, kernel_1d: np.ndarray) -> jnp.ndarray:
  """Reflect-padded 2-D Gaussian of x [N, C, H, W] per channel, output [N, C, H, W].

  torchmetrics pads by reflection and convolves with the outer product of the 1-D kernel; both
  steps are linear and separable, so the filter is F_H · x · F_Wᵀ with the banded matrices of
  :func:`reflect_filter_matrix`. Two plain matmuls are several times cheaper, forward and
  backward, than shifted sums or a grouped convolution on XLA's CPU backend; ``HIGHEST``
  precision keeps float32 accumulation where a GPU would default to TF32.
  """
  taps = tuple(float(w) for w in kernel_1d)
  rows = jnp.asarray(reflect_filter_matrix(x.shape[2], taps))
  cols = jnp.asarray(reflect_filter_matrix(x.shape[3], taps))
  x = jnp.einsum('nchw,pw->nchp', x, cols, precision=_HI)
  return jnp.einsum('oh,nchp->ncop', rows, x, precision=_HI)


def _ssim_and_cs(x: jnp.ndarray, y: jnp.ndarray, kernel_1d: np.ndarray, data_range: float,
                 k1: float, k2: float) -> tuple[jnp.ndarray, jnp.ndarray]:
  """Per-image mean SSIM and contrast-sensitivity [B] of x, y [B, C, H, W], torchmetrics
  ``_ssim_update`` style.

  torchmetrics (>= 1.5) averages the SSIM map over the whole output (the reflect-padded input
  filtered 'valid', i.e. H x W) but crops the CS map by the pad before averaging.
  """
  pad = (kernel_1d.shape[0] - 1) // 2
  c1 = (k1 * data_range)**2
  c2 = (k2 * data_range)**2
  stacked = jnp.concatenate([x, y, x * x, y * y, x * y], axis=0)
  mu_x, mu_y, xx, yy, xy = jnp.split(_gaussian_filter(stacked, kernel_1d), 5, axis=0)
  mu_x_sq, mu_y_sq, mu_xy = mu_x**2, mu_y**2, mu_x * mu_y
  sigma_x_sq = jnp.maximum(xx - mu_x_sq, 0.0)
  sigma_y_sq = jnp.maximum(yy - mu_y_sq, 0.0)
  sigma_xy = xy - mu_xy
  upper = 2 * sigma_xy + c2
  lower = sigma_x_sq + sigma_y_sq + c2
  ssim_map = ((2 * mu_xy + c1) * upper) / ((mu_x_sq + mu_y_sq + c1) * lower)
  cs_map = (upper / lower)[:, :, pad:-pad, pad:-pad]
  return ssim_map.mean(axis=(1, 2, 3)), cs_map.mean(axis=(1, 2, 3))


def _avg_pool2(x: jnp.ndarray) -> jnp.ndarray:
  """F.avg_pool2d(x, 2) of x [N, C, H, W]: 2x2 mean, stride 2, odd remainders dropped."""
  batch, channels, height, width = x.shape
  x = x[:, :, :height // 2 * 2, :width // 2 * 2]
  return x.reshape(batch, channels, height // 2, 2, width // 2, 2).mean(axis=(3, 5))


def ms_ssim_per_image(x: jnp.ndarray, y: jnp.ndarray, data_range: float = 1.0, *,
                      betas: Sequence[float] = MS_SSIM_BETAS, sigma: float = 1.5,
                      k1: float = 0.01, k2: float = 0.03) -> jnp.ndarray:
  """Per-image MS-SSIM [B] of NHWC images, before torchmetrics' batch mean in
  ``MultiScaleStructuralSimilarityIndexMeasure(data_range=1.0)`` (normalize='relu').

  Per image: Π_{i<4} relu(cs_i)^β_i · relu(ssim_4)^β_4 over 5 levels separated by 2x2 average
  pooling; then the mean over the batch, a scalar. torchmetrics refuses images under 176 px a
  side; here any size works whose coarsest level is still larger than the reflect pad
  (96 px for 5 levels), e.g. the 128 x 160 demo.
  """
  chex.assert_rank(x, 4)
  chex.assert_equal_shape([x, y])
  kernel_1d = gaussian_kernel(sigma)
  pad = (kernel_1d.shape[0] - 1) // 2
  coarsest = min(x.shape[1], x.shape[2]) // 2**(len(betas) - 1)
  if coarsest <= pad:
    raise ValueError(f'ms_ssim: image {x.shape[1]}x{x.shape[2]} is too small for {len(betas)} '
                     f'levels; the coarsest level ({coarsest} px) must exceed the pad {pad}')
  # Channels-first inside: the filter's matmuls then contract the two minor axes.
  x, y = jnp.moveaxis(x, -1, 1), jnp.moveaxis(y, -1, 1)
  values = []
  for level in range(len(betas)):
    sim, cs = _ssim_and_cs(x, y, kernel_1d, data_range, k1, k2)
    values.append(jax.nn.relu(sim if level == len(betas) - 1 else cs))
    if level < len(betas) - 1:
      x, y = _avg_pool2(x), _avg_pool2(y)
  stacked = jnp.stack(values)
  positive = stacked > 0
  # relu(v)^β with a zero (not NaN: inf · 0) gradient where relu clamps to 0; equal values.
  safe = jnp.where(positive, stacked, 1.0)
  weighted = jnp.where(positive, safe ** jnp.asarray(betas, x.dtype)[:, None], 0.0)
  return jnp.prod(weighted, axis=0)


def ms_ssim(x: jnp.ndarray, y: jnp.ndarray, data_range: float = 1.0, **kwargs) -> jnp.ndarray:
  """Batch-mean MS-SSIM, torchmetrics' ``MultiScaleStructuralSimilarityIndexMeasure(data_range)``
  with its defaults (see :func:`ms_ssim_per_image`): a scalar."""
  return ms_ssim_per_image(x, y, data_range, **kwargs).mean()


# ------------------------------------------------------------------------------------ photometric

def l1_map(pred: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
  """Channel-mean absolute difference [B, H, W, 1]."""
  chex.assert_equal_shape([pred, target])
  return jnp.abs(target - pred).mean(axis=-1, keepdims=True)


def masked_mean(x: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
  """Σ(x·M) / ΣM over batch and pixels, as the reference normalises by the occlusion mask.

  The denominator is max(ΣM, 1): identical for any non-empty binary mask, and 0 rather than
  the reference's NaN for an all-occluded batch.
  """
  return (x * mask).sum() / jnp.maximum(mask.sum(), 1.0)


def reprojection_loss(pred: jnp.ndarray, target: jnp.ndarray, mask: jnp.ndarray,
                      ssim_weight: float = 0.9) -> jnp.ndarray:
  """⟨0.9·(1 − MS-SSIM(pred, target)) + 0.1·L1⟩_M (``compute_reprojection_loss``, DARES).

  MS-SSIM is one scalar per batch, so the mask only weights the L1 part.
  """
  return reprojection_losses(pred[None], target[None], mask[None], ssim_weight)[0]


def reprojection_losses(preds: jnp.ndarray, targets: jnp.ndarray, masks: jnp.ndarray,
                        ssim_weight: float = 0.9) -> jnp.ndarray:
  """:func:`reprojection_loss` of each group g of the stacks preds, targets [G, B, H, W, C] and
  masks [G, B, H, W, 1], [G].

  All groups share one MS-SSIM call on the merged batch; each group's value is the mean over
  its own images, so the result equals separate calls, with one filter pyramid in the
  compiled graph instead of one per group.
  """
  chex.assert_rank([preds, targets, masks], 5)
  chex.assert_equal_shape([preds, targets])
  chex.assert_equal_shape_prefix([preds, masks], 4)
  groups, batch = preds.shape[:2]
  per_image = ms_ssim_per_image(preds.reshape((-1,) + preds.shape[2:]),
                                targets.reshape((-1,) + targets.shape[2:]), data_range=1.0)
  structural = 1.0 - per_image.reshape(groups, batch).mean(axis=1)
  per_pixel = (ssim_weight * structural[:, None, None, None, None]
               + (1.0 - ssim_weight) * l1_map(preds, targets))
  return jax.vmap(masked_mean)(per_pixel, masks)


# ------------------------------------------------------------------------------------ smoothness

def _dx(x: jnp.ndarray) -> jnp.ndarray:
  return jnp.abs(x[:, :, :-1, :] - x[:, :, 1:, :])


def _dy(x: jnp.ndarray) -> jnp.ndarray:
  return jnp.abs(x[:, :-1, :, :] - x[:, 1:, :, :])


def edge_aware_smoothness(field: jnp.ndarray, image: jnp.ndarray) -> jnp.ndarray:
  """Monodepth2's ``get_smooth_loss``: mean |∂x f|·exp(−mean_c|∂x I|) + the same in y.

  ``field`` [B, H, W, K] (disparity, K = 1, or optical flow, K = 2), image [B, H, W, 3].
  """
  chex.assert_equal_shape_prefix([field, image], 3)
  weight_x = jnp.exp(-_dx(image).mean(axis=-1, keepdims=True))
  weight_y = jnp.exp(-_dy(image).mean(axis=-1, keepdims=True))
  return (_dx(field) * weight_x).mean() + (_dy(field) * weight_y).mean()


def flow_smoothness(flow: jnp.ndarray, image: jnp.ndarray) -> jnp.ndarray:
  """Edge-aware smoothness of optical flow [B, h, w, 2] against the image at the flow's scale
  (the end-to-end trainer's ``get_smooth_loss(position, color)``)."""
  return edge_aware_smoothness(flow, image)


def disparity_smoothness(disp: jnp.ndarray, image: jnp.ndarray) -> jnp.ndarray:
  """Edge-aware smoothness of the mean-normalised disparity d / (mean_hw d + 1e-7)."""
  mean_disp = disp.mean(axis=(1, 2), keepdims=True)
  return edge_aware_smoothness(disp / (mean_disp + 1e-7), image)


def transform_constraint(refined: jnp.ndarray, registration: jnp.ndarray,
                         mask: jnp.ndarray) -> jnp.ndarray:
  """⟨mean_c|refined − registration|⟩_M, the reference's ``loss_transform`` (registration is
  detached by the caller's stop_gradient)."""
  return masked_mean(l1_map(refined, registration), mask)


def transform_smoothness(transform: jnp.ndarray, target: jnp.ndarray, registration: jnp.ndarray,
                         mask: jnp.ndarray) -> jnp.ndarray:
  """AF-SfMLearner's ``get_smooth_bright``: residual-weighted appearance-flow smoothness.

  With R = target − registration: Σ(mean_c|∂x AF|·exp(−mean_c|∂x R|)·M_x)/ΣM_x + the same in y,
  where M_x = M[:, :, :-1] and M_y = M[:, :-1].
  """
  chex.assert_equal_shape([transform, target, registration])
  residual = target - registration
  grad_x = _dx(transform).mean(axis=-1, keepdims=True)
  grad_y = _dy(transform).mean(axis=-1, keepdims=True)
  weight_x = jnp.exp(-_dx(residual).mean(axis=-1, keepdims=True))
  weight_y = jnp.exp(-_dy(residual).mean(axis=-1, keepdims=True))
  return (masked_mean(grad_x * weight_x, mask[:, :, :-1, :])
          + masked_mean(grad_y * weight_y, mask[:, :-1, :, :]))
