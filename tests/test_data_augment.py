"""Augmentation: ColorJitter semantics against independent formulas, flips, determinism."""

import colorsys

import ml_collections
import numpy as np
import pytest

from endofast3r_jax.data import augment


def aug_cfg(**overrides):
  cfg = dict(flip_prob=0.5, vflip_prob=0.0, jitter_prob=0.5, brightness=(0.8, 1.2), contrast=(0.8, 1.2),
             saturation=(0.8, 1.2), hue=(-0.1, 0.1))
  cfg.update(overrides)
  return ml_collections.ConfigDict(cfg)


def test_hsv_round_trip_and_hue_match_colorsys(rng):
  image = rng.uniform(size=(7, 9, 3)).astype(np.float32)
  image[0, 0] = 0.5  # a grey pixel
  hsv = augment.rgb_to_hsv(image)
  expected = np.array([colorsys.rgb_to_hsv(*p) for p in image.reshape(-1, 3)]).reshape(hsv.shape)
  np.testing.assert_allclose(hsv, expected, atol=1e-6)
  np.testing.assert_allclose(augment.hsv_to_rgb(hsv), image, atol=1e-6)
  shifted = augment.adjust_hue(image, 0.07)
  ref = [colorsys.hsv_to_rgb((h + 0.07) % 1.0, s, v) for h, s, v in expected.reshape(-1, 3)]
  np.testing.assert_allclose(shifted, np.array(ref).reshape(image.shape), atol=1e-5)


def test_brightness_contrast_saturation_formulas(rng):
  image = rng.uniform(size=(5, 6, 3)).astype(np.float32)
  grey = image @ np.array([0.2989, 0.587, 0.114])
  np.testing.assert_allclose(augment.adjust_brightness(image, 1.2), np.clip(1.2 * image, 0, 1),
                             atol=1e-6)
  np.testing.assert_allclose(augment.adjust_contrast(image, 0.8),
                             np.clip(0.8 * image + 0.2 * grey.mean(), 0, 1), atol=1e-6)
  np.testing.assert_allclose(augment.adjust_saturation(image, 1.1),
                             np.clip(1.1 * image - 0.1 * grey[..., None], 0, 1), atol=1e-6)


def test_color_jitter_draws_order_then_factors(rng):
  image = rng.uniform(size=(4, 4, 3)).astype(np.float32)
  r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
  out = augment.color_jitter(image, r1, (0.8, 1.2), (0.8, 1.2), (0.8, 1.2), (-0.1, 0.1))
  order = r2.permutation(4)
  b, c, s, h = r2.uniform(0.8, 1.2), r2.uniform(0.8, 1.2), r2.uniform(0.8, 1.2), r2.uniform(-.1, .1)
  ops = [lambda x: augment.adjust_brightness(x, b), lambda x: augment.adjust_contrast(x, c),
         lambda x: augment.adjust_saturation(x, s), lambda x: augment.adjust_hue(x, h)]
  expected = image
  for i in order:
    expected = ops[i](expected)
  np.testing.assert_allclose(out, expected, atol=1e-6)


def test_flip_all_frames_jitter_only_aug_and_per_frame(rng):
  frames = rng.uniform(size=(3, 8, 10, 3)).astype(np.float32)
  pose = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
  pose[:, 0, 3] = 1.0
  sample = {'frames': frames, 'K': np.eye(3), 'depth_gt': frames[0, ..., 0], 'pose_gt': pose}
  out = augment.augment_sample(sample, rng, aug_cfg(flip_prob=1.0, jitter_prob=1.0))
  np.testing.assert_array_equal(out['frames'], frames[:, :, ::-1])
  np.testing.assert_array_equal(out['depth_gt'], frames[0, :, ::-1, 0])
  np.testing.assert_allclose(out['pose_gt'][:, 0, 3], -1.0)
  np.testing.assert_array_equal(out['K'], np.eye(3))
  assert not np.allclose(out['frames_aug'], out['frames'])
  # Each frame gets its own draw: the per-frame ratios of mean intensity differ.
  ratios = out['frames_aug'].mean((1, 2, 3)) / out['frames'].mean((1, 2, 3))
  assert np.ptp(ratios) > 1e-3
  none = augment.augment_sample(sample, rng, aug_cfg(flip_prob=0.0, jitter_prob=0.0))
  np.testing.assert_array_equal(none['frames'], frames)
  np.testing.assert_array_equal(none['frames_aug'], frames)


@pytest.mark.parametrize('flip', ['flip_prob', 'vflip_prob'])
def test_a_flipped_sample_warps_as_the_flipped_warp(rng, flip):
  """Flipping the frames, the GT depth and the GT pose together is the same scene seen through
  a mirrored camera: warping the flipped source by the flipped depth and pose gives the flipped
  warp (K's principal point at the pixel grid's centre, where mirroring fixes it)."""
  from endofast3r_jax import geometry  # pylint: disable=g-import-not-at-top
  height, width = 12, 16
  frames = rng.uniform(size=(2, height, width, 3)).astype(np.float32)
  depth = rng.uniform(2.0, 4.0, size=(2, height, width)).astype(np.float32)
  pose = np.eye(4, dtype=np.float32)[None].repeat(2, 0)
  pose[1] = geometry.pose_from_axis_angle(np.array([[0.02, -0.03, 0.01]], np.float32),
                                          np.array([[0.1, 0.15, 0.2]], np.float32))[0]
  K = np.array([[14.0, 0, (width - 1) / 2], [0, 13.0, (height - 1) / 2], [0, 0, 1]], np.float32)
  sample = {'frames': frames, 'depth_gt': depth, 'pose_gt': pose}
  other = 'vflip_prob' if flip == 'flip_prob' else 'flip_prob'
  out = augment.augment_sample(sample, rng, aug_cfg(**{flip: 1.0, other: 0.0, 'jitter_prob': 0.0}))
  axis = 2 if flip == 'flip_prob' else 1
  np.testing.assert_array_equal(out['frames'], np.flip(frames, axis))
  np.testing.assert_array_equal(out['depth_gt'], np.flip(depth, axis))

  def warp(frames, depth, pose):
    return np.asarray(geometry.warp_by_depth(frames[1:], depth[:1], K[None],
                                             np.linalg.inv(K)[None], pose[1:]))
  np.testing.assert_allclose(warp(out['frames'], out['depth_gt'], out['pose_gt']),
                             np.flip(warp(frames, depth, pose), axis), atol=1e-5)


def test_no_vertical_flip_draw_without_vertical_flips():
  """vflip_prob = 0 (the reference) draws what the reference draws: flip, jitter, nothing more."""
  frames = np.zeros((2, 4, 4, 3), np.float32)
  rng, expected = np.random.default_rng(5), np.random.default_rng(5)
  augment.augment_sample({'frames': frames}, rng, aug_cfg(jitter_prob=0.0))
  expected.uniform(), expected.uniform()
  assert rng.uniform() == expected.uniform()


def test_deterministic_given_seed_and_probabilities(rng):
  frames = rng.uniform(size=(3, 6, 8, 3)).astype(np.float32)
  a = augment.augment_sample({'frames': frames}, np.random.default_rng([1, 2, 3]), aug_cfg())
  b = augment.augment_sample({'frames': frames}, np.random.default_rng([1, 2, 3]), aug_cfg())
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  flips = jitters = 0
  for i in range(400):
    out = augment.augment_sample({'frames': frames[:, :1, :2]}, np.random.default_rng([0, i]),
                                 aug_cfg())
    flips += not np.array_equal(out['frames'], frames[:, :1, :2])
    jitters += not np.array_equal(out['frames_aug'], out['frames'])
  assert 160 < flips < 240 and 160 < jitters < 240


@pytest.mark.parametrize('factor', [0.8, 1.2])
def test_outputs_stay_in_unit_range(rng, factor):
  image = rng.uniform(size=(6, 6, 3)).astype(np.float32)
  for op in (augment.adjust_brightness, augment.adjust_contrast, augment.adjust_saturation):
    out = op(image, factor)
    assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1
