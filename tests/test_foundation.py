"""The demo's mini foundation models (endofast3r_jax/foundation.py): the supervised losses
against numpy, the pretraining batches against the sequences they are drawn from, and the
shipped checkpoints (endofast3r_jax/data/foundation/) loading into configs/demo.py's model and
the zero-shot predictors, every leaf equal to the file's tensor in Flax layout."""

import importlib
import json
import logging
import math
import pathlib
import re
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from safetensors.numpy import load_file
from scipy.spatial.transform import Rotation

from configs import demo
from endofast3r_jax import foundation
from endofast3r_jax import pretrained
from endofast3r_jax.data import synthetic
from endofast3r_jax.evaluation import predictors
from endofast3r_jax.evaluation import protocols
from endofast3r_jax.models import depth_anything
from endofast3r_jax.models import endofast3r
from endofast3r_jax.models import reloc3r
from endofast3r_jax.weights import depth_anything as da_weights
from endofast3r_jax.weights import reloc3r as reloc3r_weights

SHIPPED = pathlib.Path(__file__).resolve().parents[1] / 'endofast3r_jax' / 'data' / 'foundation'
DEPTH_FILE = SHIPPED / 'depth_anything_v2_mini.safetensors'
POSE_FILE = SHIPPED / 'reloc3r_mini.safetensors'
MEAN = np.array([0.485, 0.456, 0.406])  # ImageNet, as DA V2's own preprocessing
STD = np.array([0.229, 0.224, 0.225])
MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])
# DPT's reassemble layers 0 and 1 upsample (x4, x2) with ConvTranspose2d: (in, out, kh, kw).
DA_TRANSPOSED = re.compile(r'neck\.reassemble_stage\.layers\.[01]\.resize\.weight')


def _tool(name: str):
  """The module of ``tools/<name>.py`` (the tools are scripts, not a package)."""
  tools = str(SHIPPED.parents[2] / 'tools')
  if tools not in sys.path:
    sys.path.insert(0, tools)
  return importlib.import_module(name)


# ---------------------------------------------------------------- losses

def _si_loss_numpy(pred, depth):
  losses = []
  for p, d in zip(pred.astype(np.float64), depth.astype(np.float64)):
    valid = d > 0
    p, t = p[valid], 1.0 / d[valid]
    scale = (p * t).sum() / (p * p).sum()
    losses.append(np.mean(np.abs(scale * p - t)) / t.mean())
  return np.mean(losses)


def _depth_maps(rng, batch=3, h=6, w=7):
  depth = rng.uniform(2.0, 80.0, (batch, h, w))
  depth[rng.uniform(size=depth.shape) < 0.3] = 0.0  # invalid pixels
  return depth.astype(np.float32)


def test_scale_invariant_disparity_loss_is_zero_for_a_scaled_inverse_depth(rng):
  depth = _depth_maps(rng)
  scales = np.array([0.3, 7.0, 120.0])[:, None, None]
  pred = np.where(depth > 0, scales / np.maximum(depth, 1e-6), rng.uniform(0, 5, depth.shape))
  loss = foundation.scale_invariant_disparity_loss(jnp.asarray(pred, jnp.float32),
                                                   jnp.asarray(depth))
  assert abs(float(loss)) < 1e-6


def test_scale_invariant_disparity_loss_ignores_the_scale_and_invalid_pixels(rng):
  depth = _depth_maps(rng)
  pred = rng.uniform(0.01, 1.0, depth.shape).astype(np.float32)
  loss = lambda p: float(foundation.scale_invariant_disparity_loss(jnp.asarray(p, jnp.float32),
                                                                   jnp.asarray(depth)))
  reference = loss(pred)
  np.testing.assert_allclose(loss(3.7 * pred), reference, rtol=1e-5)
  np.testing.assert_allclose(loss(pred * np.array([0.01, 1.0, 50.0])[:, None, None]), reference,
                             rtol=1e-5)
  scrambled = np.where(depth > 0, pred, rng.uniform(-100.0, 100.0, depth.shape))
  assert not np.array_equal(scrambled, pred)
  np.testing.assert_allclose(loss(scrambled), reference, rtol=1e-6)


def _affine_loss_numpy(pred, depth):
  losses = []
  for p, d in zip(pred, depth):
    valid = d > 0
    normalised = []
    for x in (p[valid], 1.0 / d[valid]):
      t = np.median(x)
      normalised.append((x - t) / np.mean(np.abs(x - t)))
    losses.append(np.mean(np.abs(normalised[0] - normalised[1])))
  return np.mean(losses)


@pytest.mark.parametrize('name, numpy_loss', [('scale', _si_loss_numpy),
                                              ('affine', _affine_loss_numpy)])
def test_disparity_losses_match_numpy(rng, name, numpy_loss):
  depth = _depth_maps(rng)
  pred = rng.uniform(0.01, 1.0, depth.shape).astype(np.float32)
  loss = float(foundation.DEPTH_LOSSES[name](jnp.asarray(pred), jnp.asarray(depth)))
  expected = numpy_loss(pred, depth)
  assert expected > 0.05
  np.testing.assert_allclose(loss, expected, rtol=1e-5)


def test_affine_invariant_disparity_loss_ignores_scale_shift_and_invalid_pixels(rng):
  depth = _depth_maps(rng)
  scales, shifts = np.array([0.3, 7.0, 120.0]), np.array([-0.02, 0.0, 3.0])
  exact = np.where(depth > 0, scales[:, None, None] / np.maximum(depth, 1e-6)
                   + shifts[:, None, None], rng.uniform(-5, 5, depth.shape))
  loss = lambda p: float(foundation.affine_invariant_disparity_loss(jnp.asarray(p, jnp.float32),
                                                                    jnp.asarray(depth)))
  assert abs(loss(exact)) < 1e-5
  pred = rng.uniform(0.01, 1.0, depth.shape).astype(np.float32)
  reference = loss(pred)
  np.testing.assert_allclose(loss(2.5 * pred - 0.7), reference, rtol=1e-5)
  scrambled = np.where(depth > 0, pred, rng.uniform(-100.0, 100.0, depth.shape))
  assert not np.array_equal(scrambled, pred)
  np.testing.assert_allclose(loss(scrambled), reference, rtol=1e-6)
  # the scale-only loss is not shift-invariant: the two losses differ where it matters
  assert float(foundation.scale_invariant_disparity_loss(jnp.asarray(exact, jnp.float32),
                                                         jnp.asarray(depth))) > 1e-3


def _random_poses(rng, n):
  out = np.tile(np.eye(4), (n, 1, 1))
  out[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 30)).as_matrix()
  out[:, :3, 3] = rng.normal(size=(n, 3)) * 5.0
  return out


def test_pose_loss_matches_numpy_and_is_zero_at_the_ground_truth(rng):
  gt, pred = _random_poses(rng, 4), _random_poses(rng, 4)
  unit = lambda t: t / np.linalg.norm(t, axis=-1, keepdims=True)
  expected = np.mean(np.linalg.norm(pred[:, :3, :3] - gt[:, :3, :3], axis=(1, 2))
                     + np.linalg.norm(unit(pred[:, :3, 3]) - unit(gt[:, :3, 3]), axis=-1))
  loss = foundation.pose_loss(jnp.asarray(pred, jnp.float32), jnp.asarray(gt, jnp.float32))
  assert expected > 1.0
  np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
  at_gt = foundation.pose_loss(jnp.asarray(gt, jnp.float32), jnp.asarray(gt, jnp.float32))
  assert abs(float(at_gt)) < 1e-5
  # The translation term sees directions only: scaling the predicted translation changes nothing.
  scaled = pred.copy()
  scaled[:, :3, 3] *= np.array([0.1, 2.0, 9.0, 40.0])[:, None]
  np.testing.assert_allclose(float(foundation.pose_loss(jnp.asarray(scaled, jnp.float32),
                                                        jnp.asarray(gt, jnp.float32))),
                             expected, rtol=1e-5)


# ---------------------------------------------------------------- batches

H, W, FRAMES = 4, 6, 14
K = np.array([[W, 0.0, W / 2], [0.0, H, H / 2], [0.0, 0.0, 1.0]])


def _labelled_sequences(rng, count=2):
  """Frames whose content names (sequence, frame) and whose left-right ramp shows a flip."""
  ramp = np.linspace(0.0, 0.2, W)[None, :, None]
  seqs = []
  for s in range(count):
    level = 0.1 + 0.6 * (s * FRAMES + np.arange(FRAMES)) / (count * FRAMES)
    frames = np.broadcast_to(level[:, None, None, None] + ramp, (FRAMES, H, W, 3))
    depth = (1.0 + s * FRAMES + np.arange(FRAMES))[:, None, None] + np.linspace(0, 0.5, W)
    seqs.append(foundation.Sequence_(
        frames.astype(np.float32), np.broadcast_to(depth, (FRAMES, H, W)).copy(),
        _random_poses(rng, FRAMES), K))
  return seqs


def _identify(image, seqs):
  """(sequence, frame, flipped) of an un-normalised, un-photometric image."""
  hits = [(s, n, flipped) for s, seq in enumerate(seqs) for n in range(FRAMES)
          for flipped in (False, True)
          if np.allclose(image, seq.frames[n][:, ::-1] if flipped else seq.frames[n], atol=1e-6)]
  assert len(hits) == 1, hits
  return hits[0]


def test_depth_batch_is_imagenet_normalised_and_flips_image_and_depth_together(rng,
                                                                               monkeypatch):
  seqs = _labelled_sequences(rng)
  monkeypatch.setattr(foundation, 'photometric', lambda image, rng: image)
  x, d = foundation.depth_batch(seqs, 32, np.random.default_rng(1))
  assert x.shape == (32, H, W, 3) and d.shape == (32, H, W)
  assert x.dtype == d.dtype == np.float32
  flips = []
  for image, depth in zip(x, d):
    s, n, flipped = _identify(image * STD + MEAN, seqs)
    expected = seqs[s].depth[n][:, ::-1] if flipped else seqs[s].depth[n]
    np.testing.assert_array_equal(depth, expected.astype(np.float32))
    flips.append(flipped)
  assert 0 < sum(flips) < len(flips)


def test_depth_batch_changes_the_lighting(rng):
  seqs = _labelled_sequences(rng, 1)
  x, _ = foundation.depth_batch(seqs, 8, np.random.default_rng(2))
  images = x * STD + MEAN
  assert images.min() >= -1e-6 and images.max() <= 1 + 1e-6
  for image in images:
    unchanged = [np.allclose(image, f, atol=1e-3) or np.allclose(image, f[:, ::-1], atol=1e-3)
                 for f in seqs[0].frames]
    assert not any(unchanged)


def test_pose_batch_pairs_frames_in_temporal_order_with_their_relative_pose(rng, monkeypatch):
  seqs = _labelled_sequences(rng)
  monkeypatch.setattr(foundation, 'photometric', lambda image, rng: image)
  v1, v2, poses, _, _ = foundation.pose_batch(seqs, 48, np.random.default_rng(3))
  assert v1.shape == v2.shape == (48, H, W, 3) and poses.shape == (48, 4, 4)
  gaps, flips = set(), []
  for a_img, b_img, pose in zip(v1, v2, poses):
    s, a, flip_a = _identify((a_img + 1.0) / 2.0, seqs)
    s_b, b, flip_b = _identify((b_img + 1.0) / 2.0, seqs)
    assert s == s_b and flip_a == flip_b and 1 <= b - a <= foundation.MAX_GAP
    c2w = seqs[s].cam_to_world
    expected = np.linalg.inv(c2w[a]) @ c2w[b]  # view-2 camera points -> view-1 camera
    if flip_a:
      expected = MIRROR @ expected @ MIRROR
    np.testing.assert_allclose(pose, expected, atol=1e-5)
    gaps.add(b - a)
    flips.append(flip_a)
  assert len(gaps) > 3 and 0 < sum(flips) < len(flips)


def test_token_flow_is_where_each_patch_centre_lands_in_view_1(rng):
  """Against a per-token transcription: back-project the patch centre at its mean valid depth,
  move it by T_{2->1}, project; invalid depth and points behind view 1 are masked."""
  height, width, patch = 32, 48, 16
  k = np.array([[50.0, 0.0, 24.0], [0.0, 45.0, 16.0], [0.0, 0.0, 1.0]])
  depth = rng.uniform(20.0, 60.0, (height, width))
  depth[:16, :16] = 0.0  # token 0: no valid pixel
  depth[16:, 32:] = 0.5  # token 5: so near that a backward step puts it behind view 1
  pose = np.eye(4)
  pose[:3, :3] = Rotation.from_rotvec([0.02, -0.03, 0.01]).as_matrix()
  pose[:3, 3] = [1.0, -0.5, -2.0]
  flow, valid = foundation.token_flow(depth, k, pose)
  assert flow.shape == (6, 2) and valid.shape == (6,)
  for token in range(6):
    i, j = divmod(token, 3)
    block = depth[i * patch:(i + 1) * patch, j * patch:(j + 1) * patch]
    u, v = j * patch + 7.5, i * patch + 7.5
    if not (block > 0).any():
      assert valid[token] == 0
      continue
    z = block[block > 0].mean()
    point = pose[:3, :3] @ (z * np.array([(u - 24.0) / 50.0, (v - 16.0) / 45.0, 1.0])) + pose[:3, 3]
    if point[2] <= 0:
      assert valid[token] == 0
      continue
    assert valid[token] == 1
    landed = (50.0 * point[0] / point[2] + 24.0, 45.0 * point[1] / point[2] + 16.0)
    np.testing.assert_allclose(flow[token], [(landed[0] - u) / patch, (landed[1] - v) / patch],
                               rtol=1e-5, atol=1e-5)
  assert valid[0] == 0 and valid[5] == 0 and valid.sum() == 4


def test_pose_batch_flow_mirrors_with_the_views(rng, monkeypatch):
  """A flipped sample's token flow is the unflipped flow with the grid mirrored and x negated."""
  height, width = 32, 48
  k = np.array([[50.0, 0.0, 24.0], [0.0, 45.0, 16.0], [0.0, 0.0, 1.0]])
  frames = rng.uniform(0.0, 1.0, (FRAMES, height, width, 3)).astype(np.float32)
  depth = rng.uniform(20.0, 60.0, (FRAMES, height, width)).astype(np.float32)
  seq = foundation.Sequence_(frames, depth, _random_poses(rng, FRAMES), k)
  monkeypatch.setattr(foundation, 'photometric', lambda image, rng: image)
  v1, v2, poses, flows, valids = foundation.pose_batch([seq], 24, np.random.default_rng(5))
  assert flows.shape == (24, 6, 2) and valids.shape == (24, 6)
  flipped = 0
  for view2, flow, valid in zip(v2, flows, valids):
    image = (view2 + 1.0) / 2.0
    matches = [(n, False) for n in range(FRAMES) if np.allclose(image, frames[n], atol=1e-6)]
    matches += [(n, True) for n in range(FRAMES)
                if np.allclose(image, frames[n][:, ::-1], atol=1e-6)]
    (n, flip), = matches
    candidates = []
    for a in range(max(0, n - foundation.MAX_GAP), n):
      pose = np.linalg.inv(seq.cam_to_world[a]) @ seq.cam_to_world[n]
      want, want_valid = foundation.token_flow(depth[n], k, pose)
      if flip:
        want = want.reshape(2, 3, 2)[:, ::-1].reshape(-1, 2) * [-1.0, 1.0]
        want_valid = want_valid.reshape(2, 3)[:, ::-1].reshape(-1)
      candidates.append(np.allclose(flow, want, atol=1e-5) and np.array_equal(valid, want_valid))
    assert any(candidates)
    flipped += flip
  assert 0 < flipped < 24


def test_crop_shift_batch_flow_is_the_shift_between_its_two_crops(rng, monkeypatch):
  """View 2 at column x is view 1 at column x + s, and every token's flow is (s / 16, 0)."""
  frames = rng.uniform(0.0, 1.0, (FRAMES, 16, 80, 3)).astype(np.float32)
  seq = foundation.Sequence_(frames, np.ones(frames.shape[:3]), _random_poses(rng, FRAMES), K)
  monkeypatch.setattr(foundation, 'photometric', lambda image, rng: image)
  v1, v2, flow, valid = foundation.crop_shift_batch([seq], 32, np.random.default_rng(6))
  width = 80 - foundation.CROP_SHIFT
  assert v1.shape == v2.shape == (32, 16, width, 3) and flow.shape == (32, width // 16, 2)
  assert np.all(valid == 1) and np.all(flow[..., 1] == 0)
  shifts = set()
  for a, b, f in zip(v1, v2, flow):
    s = int(round(f[0, 0] * 16))
    assert np.all(f[:, 0] == f[0, 0]) and abs(s) <= foundation.CROP_SHIFT
    overlap = width - abs(s)
    if s >= 0:
      np.testing.assert_array_equal(b[:, :overlap], a[:, s:])
    else:
      np.testing.assert_array_equal(b[:, -s:], a[:, :overlap])
    shifts.add(s)
  assert len(shifts) > 10


def test_train_pose_runs_both_stages_and_returns_the_reloc3r_params_only(rng):
  """The flow probe is pretraining scaffolding: the result has the plain Reloc3r's tree (which
  the .pth naming exports); stage 1 runs (its steps change the result, all else equal)."""
  model = reloc3r.Reloc3r(enc_width=32, enc_depth=1, enc_heads=2, dec_width=32, dec_depth=1,
                          dec_heads=2, head='reloc3r', head_width=16)
  frames = rng.uniform(0.0, 1.0, (FRAMES, 32, 64, 3)).astype(np.float32)
  depth = rng.uniform(20.0, 60.0, (FRAMES, 32, 64)).astype(np.float32)
  k = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 16.0], [0.0, 0.0, 1.0]])
  seq = foundation.Sequence_(frames, depth, _random_poses(rng, FRAMES), k)
  dummy = jnp.zeros((1, 32, 64, 3))
  init = model.init(jax.random.key(0), dummy, dummy)['params']
  trained = {}
  for stage1 in (0, 2):
    params, metrics = foundation.train_pose(model, [seq], [seq], correspondence_steps=stage1,
                                            steps=2, batch=2, learning_rate=1e-3, seed=0,
                                            log=lambda _: None)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(init)
    assert set(metrics) >= {'translation_deg_median', 'swap_consistency_cosine_median'}
    reloc3r_weights.reloc3r_state_dict(params)
    trained[stage1] = traverse_util.flatten_dict(params, sep='/')
  encoder = [p for p in trained[0] if p.startswith('enc_blocks_0/')]
  assert any(not np.allclose(trained[2][p], trained[0][p]) for p in encoder)


class _IndexReadingPose:
  """A stand-in pose network for evaluate_pose: reads each view's frame index off its constant
  image and returns the GT relative pose (``reads_motion``) or a forward motion whatever the
  order."""

  def __init__(self, cam_to_world: np.ndarray, reads_motion: bool):
    self.cam_to_world, self.reads_motion = jnp.asarray(cam_to_world, jnp.float32), reads_motion

  def apply(self, variables, view1, view2):
    del variables
    if not self.reads_motion:
      return {'pose': jnp.broadcast_to(jnp.asarray(foundation.CONSTANT_FORWARD, jnp.float32),
                                       (view1.shape[0], 4, 4))}
    index = lambda view: jnp.round((view[:, 0, 0, 0] + 1.0) / 2.0 * 100.0).astype(jnp.int32)
    c2w = self.cam_to_world
    return {'pose': jnp.linalg.inv(c2w[index(view1)]) @ c2w[index(view2)]}


@pytest.mark.parametrize('reads_motion', [True, False])
def test_evaluate_pose_scores_direction_rotation_and_order_consistency(rng, reads_motion):
  poses = np.tile(np.eye(4), (FRAMES, 1, 1))
  poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(FRAMES), [0.0, 0.01, 0.0])).as_matrix()
  poses[:, :3, 3] = np.cumsum(rng.normal([0.2, 0.0, 1.0], 0.2, (FRAMES, 3)), axis=0)
  frames = np.broadcast_to((np.arange(FRAMES) / 100.0)[:, None, None, None], (FRAMES, H, W, 3))
  seq = foundation.Sequence_(frames.astype(np.float32), np.ones((FRAMES, H, W), np.float32), poses,
                             K)
  metrics = foundation.evaluate_pose(_IndexReadingPose(poses, reads_motion), {}, [seq])
  gt = np.linalg.inv(poses[:-1]) @ poses[1:]
  forward = np.median(foundation.translation_error_deg(
      np.broadcast_to(foundation.CONSTANT_FORWARD, gt.shape), gt))
  assert metrics['constant_forward_translation_deg_median'] == pytest.approx(forward, rel=1e-6)
  assert forward > 5.0
  if reads_motion:
    assert metrics['translation_deg_median'] < 0.1 and metrics['rotation_deg_median'] < 0.1
    assert metrics['swap_consistency_cosine_median'] == pytest.approx(1.0, abs=1e-5)
  else:  # the order-blind forward motion: its own error, and the reverse pair disagrees
    assert metrics['translation_deg_median'] == pytest.approx(forward, rel=1e-5)
    assert metrics['rotation_deg_median'] == pytest.approx(np.degrees(0.01), rel=1e-3)
    assert metrics['swap_consistency_cosine_median'] == pytest.approx(-1.0, abs=1e-5)


def test_shipped_pose_record_holds_every_evaluate_pose_metric():
  record = json.loads((SHIPPED / foundation.RECORD_FILE).read_text())['pose']['val']
  assert set(record) == {'rotation_deg_median', 'translation_deg_median',
                         'constant_forward_translation_deg_median',
                         'swap_consistency_cosine_median'}
  assert all(math.isfinite(v) for v in record.values())


def test_pose_batch_gives_both_views_the_same_lighting_change(rng):
  """A sequence whose frames are all one image: the two views are equal only if their
  photometric change is."""
  image = rng.uniform(0.05, 0.95, (H, W, 3)).astype(np.float32)
  seq = foundation.Sequence_(np.broadcast_to(image, (FRAMES, H, W, 3)),
                             np.ones((FRAMES, H, W), np.float32), _random_poses(rng, FRAMES), K)
  v1, v2, *_ = foundation.pose_batch([seq], 8, np.random.default_rng(4))
  np.testing.assert_array_equal(v1, v2)
  changed = (v1 + 1.0) / 2.0
  for view in changed:
    assert not (np.allclose(view, image, atol=1e-3) or np.allclose(view, image[:, ::-1],
                                                                       atol=1e-3))
  assert len({float(v.mean()) for v in v1}) == len(v1)  # a fresh change per sample


# ---------------------------------------------------------------- the exported scale

def test_fixed_output_scale_scales_only_the_last_conv_and_keeps_the_zero_shot_depth(rng):
  """The export's scale: median disparity OUTPUT_MEDIAN over the frames, the disparity itself
  a scaled copy (so median-scaled zero-shot depth is unchanged), every other leaf untouched."""
  cfg = demo.get_config().model.depth
  cfg.width, cfg.depth, cfg.num_heads = 32, 2, 2
  cfg.features, cfg.out_channels, cfg.out_indices = 8, (8, 8, 16, 16), (0, 1, 1, 1)
  model = foundation.depth_network(cfg)
  frames = rng.uniform(0.0, 1.0, (10, 28, 42, 3)).astype(np.float32)
  data = [foundation.Sequence_(frames, np.ones(frames.shape[:3], np.float32), np.eye(4)[None],
                               K)]
  params = jax.jit(model.init)(jax.random.PRNGKey(0), jnp.zeros((1, 28, 42, 3)))['params']
  params = jax.tree_util.tree_map(lambda x: x + 0.05 * rng.normal(size=x.shape), params)
  params['head']['conv3']['bias'] = jnp.abs(params['head']['conv3']['bias']) + 0.5

  fixed = foundation.fix_output_scale(model, params, data, median=0.7)
  x = depth_anything.imagenet_normalize(frames[::5]).astype(np.float32)
  disparity = jax.jit(lambda p: foundation.predict_disparity(model, p, x))
  before, after = np.asarray(disparity(params)), np.asarray(disparity(fixed))
  assert np.median(before) > 0 and before.std() > 0
  np.testing.assert_allclose(np.median(after), 0.7, rtol=1e-5)
  # atol: float32 cancellation in conv3's sum where the disparity is near ReLU's zero
  np.testing.assert_allclose(after, before * (0.7 / np.median(before)), rtol=1e-5,
                             atol=1e-6 * after.max())
  old, new = (traverse_util.flatten_dict(t, sep='/') for t in (params, fixed))
  assert old.keys() == new.keys()
  changed = [k for k in old if not np.array_equal(old[k], new[k])]
  assert sorted(changed) == ['head/conv3/bias', 'head/conv3/kernel']


# ---------------------------------------------------------------- the shipped checkpoints

def _flax_layout(path, tensor, transposed_conv=False):
  """torch Linear (out, in) -> kernel (in, out); Conv2d (out, in, kh, kw) and ConvTranspose2d
  (in, out, kh, kw) -> kernel (kh, kw, in, out); every other tensor as it is."""
  if not path.endswith('/kernel'):
    return tensor
  if tensor.ndim == 2:
    return tensor.T
  return tensor.transpose(2, 3, 0, 1) if transposed_conv else tensor.transpose(2, 3, 1, 0)


def _expected_depth_leaves(flat_template):
  """{flax path: the file's tensor in Flax layout} for every non-adapter leaf; checks that the
  file's tensors are used once each."""
  state = load_file(str(DEPTH_FILE))
  out = {}
  for path in flat_template:
    if '/adapter/' not in path:
      key = da_weights.checkpoint_key(path, 'hf')
      out[path] = _flax_layout(path, state[key], bool(DA_TRANSPOSED.fullmatch(key)))
  assert sorted(da_weights.checkpoint_key(p, 'hf') for p in out) == sorted(state)
  return out


def _expected_pose_leaves(flat_template, skip_head):
  state = load_file(str(POSE_FILE))
  out = {}
  for path in flat_template:
    if '/adapter/' in path or (skip_head and path.startswith('head/')):
      continue
    out[path] = _flax_layout(path, state[reloc3r_weights.torch_name(path)])
  used = sorted(reloc3r_weights.torch_name(p) for p in out)
  head = [k for k in state if k.startswith('pose_head.')]
  assert used == sorted(set(state) - set(head) if skip_head else state) and head
  return out


def _random_like(shapes, rng):
  return jax.tree_util.tree_map(lambda s: rng.normal(size=s.shape).astype(s.dtype), shapes)


def test_shipped_checkpoints_load_into_the_demo_model(rng, caplog):
  config = demo.get_config()
  assert pathlib.Path(config.model.depth.checkpoint) == DEPTH_FILE
  assert pathlib.Path(config.model.pose.checkpoint) == POSE_FILE
  model = endofast3r.build_model(config)
  assert model.depth_input_normalization == 'imagenet'
  frames = jax.ShapeDtypeStruct((1, 2, config.data.height, config.data.width, 3), jnp.float32)
  shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), frames)
  variables = {'params': _random_like(dict(shapes['params']), rng),
               'batch_stats': _random_like(dict(shapes['batch_stats']), rng)}

  with caplog.at_level(logging.WARNING):
    loaded = pretrained.load_pretrained(variables, config.model)
  random = [r.getMessage() for r in caplog.records if 'starts from RANDOM weights' in r.getMessage()]
  assert len(random) == 2 and all('flow' in m for m in random)  # only the flow nets
  for network in ('optical_flow', 'appearance_flow'):
    assert loaded['params'][network] is variables['params'][network]
    assert loaded['batch_stats'][network] is variables['batch_stats'][network]

  before = traverse_util.flatten_dict(variables['params']['depth'], sep='/')
  depth = traverse_util.flatten_dict(loaded['params']['depth'], sep='/')
  assert depth.keys() == before.keys()
  expected = _expected_depth_leaves(depth)
  for path, value in depth.items():
    np.testing.assert_array_equal(value, expected.get(path, before[path]), err_msg=path)
  assert sum('/adapter/' in p for p in depth) == 40  # 4 blocks x query, value x 5 leaves

  pose = traverse_util.flatten_dict(loaded['params']['pose'], sep='/')
  pose_shapes = traverse_util.flatten_dict(shapes['params']['pose'], sep='/')
  assert {p: v.shape for p, v in pose.items()} == {p: v.shape for p, v in pose_shapes.items()}
  expected = _expected_pose_leaves(pose, skip_head=True)
  for path, value in expected.items():
    np.testing.assert_array_equal(pose[path], value, err_msg=path)
  fresh = [p for p in pose if p not in expected]
  assert any(p.startswith('head/') for p in fresh) and any('/adapter/' in p for p in fresh)
  # The Reloc3rX head and the adapters are the network's own initialisation (seed 0).
  patch = jnp.zeros((1, 16, 16, 3))
  init = traverse_util.flatten_dict(
      jax.jit(model.pose.init)(jax.random.PRNGKey(0), patch, patch)['params'], sep='/')
  for path in fresh:
    np.testing.assert_array_equal(pose[path], init[path], err_msg=path)


def test_shipped_checkpoints_through_the_zero_shot_predictors(rng):
  config = demo.get_config()
  frames = rng.uniform(0.0, 1.0, (2, config.data.height, config.data.width, 3)).astype(np.float32)

  net = foundation.depth_network(config.model.depth)
  size = config.eval.zero_shot_depth_input_size
  x = np.concatenate([depth_anything.preprocess_for_depth_anything(f, size) for f in frames])
  shapes = jax.eval_shape(net.init, jax.random.PRNGKey(0), jnp.asarray(x))['params']
  flat = _expected_depth_leaves(traverse_util.flatten_dict(shapes, sep='/'))
  ref = np.asarray(net.apply({'params': traverse_util.unflatten_dict(flat, sep='/')},
                             jnp.asarray(x)))
  out = predictors.zero_shot_dav2(str(DEPTH_FILE), config).depth(frames)
  assert out.shape == ref.shape == (2, 126, 154)
  assert ref.min() > 0 and ref.std() > 0  # the pretrained relative head: a positive disparity
  np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())

  net = foundation.pose_network(config.model.pose)
  width = config.eval.zero_shot_pose_width
  view = lambda f: jnp.asarray(np.stack([reloc3r.preprocess_reloc3r_image(i, width) for i in f]))
  a, b = view(frames), view(frames[::-1])
  shapes = jax.eval_shape(net.init, jax.random.PRNGKey(0), a, b)['params']
  flat = _expected_pose_leaves(traverse_util.flatten_dict(shapes, sep='/'), skip_head=False)
  ref = np.asarray(net.apply({'params': traverse_util.unflatten_dict(flat, sep='/')}, a, b)['pose'])
  out = predictors.zero_shot_reloc3r(str(POSE_FILE), config).pose(frames, frames[::-1])
  assert out.shape == (2, 4, 4)
  np.testing.assert_allclose(out, ref, atol=1e-5)
  rotations = out[:, :3, :3]
  np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), np.tile(np.eye(3), (2, 1, 1)),
                             atol=1e-5)


# ---------------------------------------------------------------- input normalisation

class _ScaledInput(nn.Module):
  """A stand-in depth network: 4 'disparities', a learned per-channel scale of its input."""

  @nn.compact
  def __call__(self, x, train=False):
    scale = self.param('scale', lambda key: jnp.array([1.0, -2.0, 3.0]))
    return [x[:, ::2 ** s, ::2 ** s] * scale for s in range(4)]


def _disparities(normalization, x):
  model = endofast3r.EndoFASt3r(depth=_ScaledInput(), pose=None, optical_flow=None,
                                appearance_flow=None, depth_input_normalization=normalization)
  variables = model.init(jax.random.PRNGKey(0), x, method=endofast3r.EndoFASt3r.disparities)
  return model.apply(variables, x, method=endofast3r.EndoFASt3r.disparities)


def test_imagenet_input_normalization_is_normalising_by_hand(rng):
  x = rng.uniform(0.0, 1.0, (2, 8, 8, 3)).astype(np.float32)
  by_hand = ((x - MEAN) / STD).astype(np.float32)
  imagenet, none = _disparities('imagenet', jnp.asarray(x)), _disparities('none', by_hand)
  assert len(imagenet) == len(none) == 4
  for a, b, s in zip(imagenet, none, range(4)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a, by_hand[:, ::2 ** s, ::2 ** s] * [1.0, -2.0, 3.0], rtol=1e-6,
                               atol=1e-6)
  raw = _disparities('none', jnp.asarray(x))
  np.testing.assert_allclose(raw[0], x * [1.0, -2.0, 3.0], rtol=1e-6)
  with pytest.raises(ValueError, match=r"input_normalization must be none or imagenet, got 'dinov2'"):
    _disparities('dinov2', jnp.asarray(x))


def test_pose_by_gap_tells_a_motion_reader_from_an_order_blind_model(rng):
  """tools/pose_by_gap.py's row: zero error and swap cosine 1 for a pose function that returns
  the GT motion of the frames it is shown, swap cosine -1 for a constant forward motion."""
  pose_by_gap = _tool('pose_by_gap')
  poses = np.tile(np.eye(4), (FRAMES, 1, 1))
  poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(FRAMES), [0.0, 0.02, 0.0])).as_matrix()
  poses[:, :3, 3] = np.cumsum(rng.normal([0.4, 0.0, 1.0], 0.2, (FRAMES, 3)), axis=0)
  frames = np.broadcast_to((np.arange(FRAMES) / 100.0)[:, None, None, None], (FRAMES, H, W, 3))
  seq = foundation.Sequence_(frames, np.ones((FRAMES, H, W)), poses, K)
  index = lambda views: np.round(views[:, 0, 0, 0] * 100.0).astype(int)
  reader = lambda a, b: np.linalg.inv(poses[index(a)]) @ poses[index(b)]
  blind = lambda a, b: np.broadcast_to(foundation.CONSTANT_FORWARD, (len(a), 4, 4))
  pattern = (r'gap 3: direction ([\d.]+) deg \(constant forward ([\d.]+)\), rotation ([\d.]+) deg '
             r'\(GT rotation ([\d.]+)\), swap cosine (-?[\d.]+)')
  read = [float(v) for v in re.fullmatch(pattern, pose_by_gap.gap_row(reader, [seq], 3)).groups()]
  assert read[0] == 0.0 and read[2] == 0.0 and read[1] > 5.0 and read[4] == 1.0
  assert read[3] == pytest.approx(np.degrees(0.06), abs=0.01)
  blind_row = [float(v) for v in re.fullmatch(pattern, pose_by_gap.gap_row(blind, [seq], 3)).groups()]
  assert blind_row[0] == blind_row[1] == read[1] and blind_row[2] == read[3] and blind_row[4] == -1.0


def test_diagnose_run_scores_each_fifth_of_the_gt_depth(rng):
  """tools/diagnose_run.py's depth fifths: a prediction right up to scale in the nearest 60 % of
  the pixels and 1.5 times too far beyond, median-scaled, has AbsRel 0 in the near fifths and
  0.5 in the far ones; invalid GT pixels are left out."""
  diagnose_run = _tool('diagnose_run')
  gt = rng.permutation(np.linspace(10.0, 60.0, 500)).reshape(20, 25)
  far = gt > np.quantile(gt, 0.6)
  pred = 3.0 * np.where(far, 1.5 * gt, gt)
  gt_with_holes = np.where(rng.random(gt.shape) < 0.1, 0.0, gt)
  fifths = diagnose_run.abs_rel_by_depth_fifth(pred, gt)
  np.testing.assert_allclose(fifths, [0.0, 0.0, 0.0, 0.5, 0.5], atol=1e-12)
  holes = diagnose_run.abs_rel_by_depth_fifth(np.where(gt_with_holes > 0, pred, 1e9), gt_with_holes)
  np.testing.assert_allclose(holes[[0, 1, 4]], [0.0, 0.0, 0.5], atol=1e-12)


def test_diagnose_run_trajectories_are_scored_as_eval_py_scores_them(tmp_path):
  """tools/diagnose_run.py's trajectory row of a split's sequence gives the snippet ATE and
  the constant-forward baseline that eval.py's pose protocol gives the same sequence as a
  trajectory file, for a pose that depends on both frames' content."""
  diagnose_run = _tool('diagnose_run')
  synthetic.generate(tmp_path, sequences=3, frames=12, seed=0, height=24, width=30, workers=1)
  config = demo.get_config()
  config.data.root, config.data.height, config.data.width = str(tmp_path), 24, 30
  config.data.num_workers = 1

  def pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.broadcast_to(np.eye(4), (len(a), 4, 4)).copy()
    out[:, :3, 3] = np.stack([a.mean((1, 2, 3)), 3.0 * (b - a).mean((1, 2, 3)),
                              np.ones(len(a))], -1)
    return out

  predictor = protocols.Predictor('content', None, pose)
  sequences = foundation.load_sequences(tmp_path, 'test', 24, 30)
  expected = protocols.scared_pose(predictor, config, 1, log=lambda _: None)
  poses = diagnose_run.sequence_poses(predictor, sequences, config.eval.batch_size)
  rows = diagnose_run.trajectory_rows(poses, sequences, config.eval.snippet_length)
  assert rows[0] == (f'  trajectory 1: ATE {expected["ate_mean"]:.4f} (constant forward '
                     f'{expected["baselines"]["constant_forward"]["ate_mean"]:.4f})')
  assert len(rows) == 2 and rows[1].startswith('    translation direction error median ')
  assert expected['ate_mean'] > 1e-3


def _random_walk(rng, frames: int) -> np.ndarray:
  """Relative poses [frames, 4, 4]: small random rotations, mostly forward steps of varying
  length."""
  poses = np.broadcast_to(np.eye(4), (frames, 4, 4)).copy()
  for pose in poses:
    axis = rng.normal(size=3)
    pose[:3, :3] = Rotation.from_rotvec(0.01 * axis / np.linalg.norm(axis)).as_matrix()
    pose[:3, 3] = rng.uniform(0.4, 0.8) * np.array([0.2, -0.1, 1.0]) + rng.normal(0, 0.1, 3)
  return poses


def test_diagnose_run_splits_the_ate_into_translation_direction_and_length(rng):
  """translation_parts: a pose with the GT's directions but other lengths has direction error 0,
  ATE 0 once given the GT's lengths and its own ATE when given the GT's directions; a pose with
  the GT's lengths but directions turned by 15 degrees is the other way round."""
  diagnose_run = _tool('diagnose_run')
  gt = _random_walk(rng, 40)
  score = lambda p: protocols.score_trajectory(p, gt, snippet_length=5,
                                               with_baselines=False)['ate_mean']
  stretched = gt.copy()
  stretched[:, :3, 3] *= rng.uniform(0.5, 2.0, (40, 1))
  angle, with_lengths, with_directions = diagnose_run.translation_parts(stretched, gt, 5)
  assert angle == pytest.approx(0.0, abs=1e-5) and with_lengths == pytest.approx(0.0, abs=1e-9)
  assert with_directions == pytest.approx(score(stretched), rel=1e-9) and score(stretched) > 0.05

  turned = gt.copy()
  axes = np.cross(gt[:, :3, 3], [1.0, 0.0, 0.0])  # perpendicular to each translation
  tilts = Rotation.from_rotvec(np.radians(15.0) * axes / np.linalg.norm(axes, axis=-1, keepdims=True))
  turned[:, :3, 3] = tilts.apply(gt[:, :3, 3])
  angle, with_lengths, with_directions = diagnose_run.translation_parts(turned, gt, 5)
  assert angle == pytest.approx(15.0, abs=1e-5)
  assert with_lengths == pytest.approx(score(turned), rel=1e-9) and score(turned) > 0.05
  assert with_directions == pytest.approx(0.0, abs=1e-9)
