"""Training augmentation, as the reference's ``mono_dataset.py`` (docs/data.md).

- Horizontal flip with probability ``flip_prob``, of all frames of a sample together. It flips
  the raw frames the losses use as well as the augmented ones; K is unchanged (the reference
  keeps cx = W/2). Ground truth, when present, is flipped with them: depth maps mirror and
  poses are conjugated by the mirror diag(-1, 1, 1).
- Vertical flip with probability ``vflip_prob`` (0 in the reference, which has none), the same
  way: rows reversed, K unchanged (cy = H/2), poses conjugated by diag(1, -1, 1). Its draw
  comes after the other two and only when ``vflip_prob > 0``, so the reference's stream of
  draws is unchanged.
- Colour jitter with probability ``jitter_prob`` (one draw per sample), then, for each frame
  independently, ``torchvision.transforms.ColorJitter`` semantics: a random order of the four
  operations and fresh factors brightness/contrast/saturation ~ U(range) and hue ~ U(range).
  DARES and Endo-FASt3r call a ColorJitter *instance* per frame, so each frame gets its own
  draw (AF-SfMLearner shared one). The operations follow torchvision's float-tensor functions;
  the reference runs them on PIL uint8 images, which differ by rounding to 1/255 only.
- Only ``frames_aug`` is jittered: the networks see it, the losses use ``frames``.

Deterministic: everything is drawn from the ``np.random.Generator`` passed in, which the
pipeline seeds per sample from (seed, epoch, index).
"""

from __future__ import annotations

import chex
import numpy as np

# ITU-R 601-2 luma, torchvision's rgb_to_grayscale.
GREY_WEIGHTS = np.array([0.2989, 0.587, 0.114], np.float32)
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0]).astype(np.float32)
VERTICAL_MIRROR = np.diag([1.0, -1.0, 1.0, 1.0]).astype(np.float32)


def grayscale(image: np.ndarray) -> np.ndarray:
  """[..., 3] → [..., 1] luma."""
  return (image @ GREY_WEIGHTS)[..., None]


def _blend(image: np.ndarray, other: np.ndarray | float, factor: float) -> np.ndarray:
  return np.clip(factor * image + (1.0 - factor) * other, 0.0, 1.0).astype(np.float32)


def adjust_brightness(image: np.ndarray, factor: float) -> np.ndarray:
  return _blend(image, 0.0, factor)


def adjust_contrast(image: np.ndarray, factor: float) -> np.ndarray:
  """Blend with the image's mean luma (one scalar per image, as torchvision)."""
  return _blend(image, float(grayscale(image).mean()), factor)


def adjust_saturation(image: np.ndarray, factor: float) -> np.ndarray:
  return _blend(image, grayscale(image), factor)


def rgb_to_hsv(image: np.ndarray) -> np.ndarray:
  """[..., 3] RGB in [0, 1] → HSV in [0, 1] (torchvision's ``_rgb2hsv``; h = 0 for greys)."""
  r, g, b = np.ascontiguousarray(np.moveaxis(image, -1, 0))
  maxc, minc = np.maximum(np.maximum(r, g), b), np.minimum(np.minimum(r, g), b)
  grey = maxc == minc
  chroma = maxc - minc
  s = chroma / np.where(grey, 1.0, maxc)
  chroma = np.where(grey, 1.0, chroma)
  rc, gc, bc = (maxc - r) / chroma, (maxc - g) / chroma, (maxc - b) / chroma
  h = np.where(maxc == r, bc - gc, np.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
  h = np.where(grey, 0.0, h)
  h = (h / 6.0 + 1.0) % 1.0
  return np.stack([h, s, maxc], -1).astype(np.float32)


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
  """Inverse of ``rgb_to_hsv``: torchvision's ``_hsv2rgb`` written without the sector switch,
  channel c = v − v·s·clip(min(k, 4 − k), 0, 1) with k = (n_c + 6h) mod 6, n = (5, 3, 1)."""
  h, s, v = hsv[..., 0:1], hsv[..., 1:2], hsv[..., 2:3]
  k = (np.array([5.0, 3.0, 1.0], np.float32) + 6.0 * h) % 6.0
  return (v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)).astype(np.float32)


def adjust_hue(image: np.ndarray, shift: float) -> np.ndarray:
  """Rotates the hue by ``shift`` (a fraction of the colour wheel, in [-0.5, 0.5])."""
  hsv = rgb_to_hsv(image)
  hsv[..., 0] = (hsv[..., 0] + shift) % 1.0
  return hsv_to_rgb(hsv)


def color_jitter(image: np.ndarray, rng: np.random.Generator, brightness: tuple[float, float],
                 contrast: tuple[float, float], saturation: tuple[float, float],
                 hue: tuple[float, float]) -> np.ndarray:
  """One ColorJitter call on [H, W, 3]: draws the order, then the four factors, then applies."""
  order = rng.permutation(4)
  factors = (rng.uniform(*brightness), rng.uniform(*contrast), rng.uniform(*saturation),
             rng.uniform(*hue))
  ops = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
  for op in order:
    image = ops[op](image, factors[op])
  return image


def flip_pose(pose: np.ndarray, mirror: np.ndarray = MIRROR) -> np.ndarray:
  """The relative pose [..., 4, 4] seen through mirrored cameras: M·T·M (horizontally by
  default, vertically with ``VERTICAL_MIRROR``)."""
  return (mirror @ pose @ mirror).astype(np.float32)


def _mirror(frames: np.ndarray, out: dict[str, np.ndarray], image_axis: str) -> np.ndarray:
  """``frames`` [F, H, W, 3] mirrored along ``image_axis`` ('rows' or 'columns'); the GT depth
  [..., H, W] and poses of ``out``, when present, mirrored with them in place."""
  axis, mirror = {'rows': (-2, VERTICAL_MIRROR), 'columns': (-1, MIRROR)}[image_axis]
  if 'depth_gt' in out:
    out['depth_gt'] = np.ascontiguousarray(np.flip(out['depth_gt'], axis))
  if 'pose_gt' in out:
    out['pose_gt'] = flip_pose(out['pose_gt'], mirror)
  return np.ascontiguousarray(np.flip(frames, axis - 1))


def augment_sample(sample: dict[str, np.ndarray], rng: np.random.Generator,
                   aug_cfg) -> dict[str, np.ndarray]:
  """Returns a new sample dict with ``frames`` (maybe flipped) and ``frames_aug`` (maybe jittered).

  ``sample['frames']`` is [F, H, W, 3]. The draw order (flip, jitter, vertical flip when
  ``vflip_prob > 0``, then per-frame jitter parameters) is fixed, so the result is a function
  of the generator's state.
  """
  frames = sample['frames']
  chex.assert_rank(frames, 4)
  out = dict(sample)
  do_flip = rng.uniform() < aug_cfg.flip_prob
  do_jitter = rng.uniform() < aug_cfg.jitter_prob
  do_vflip = aug_cfg.vflip_prob > 0 and rng.uniform() < aug_cfg.vflip_prob
  if do_flip:
    frames = _mirror(frames, out, 'columns')
  if do_vflip:
    frames = _mirror(frames, out, 'rows')
  out['frames'] = frames
  if do_jitter:
    out['frames_aug'] = np.stack([
        color_jitter(f, rng, tuple(aug_cfg.brightness), tuple(aug_cfg.contrast),
                     tuple(aug_cfg.saturation), tuple(aug_cfg.hue)) for f in frames])
  else:
    out['frames_aug'] = frames.copy()
  return out
