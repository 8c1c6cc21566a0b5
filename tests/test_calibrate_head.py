"""model.depth.calibrate_head: the sigmoid head fitted to re-read the relative head's depth;
model.pose.calibrate_head: the fresh Reloc3rX head fitted to re-read Reloc3r's directions."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
import scipy.ndimage
from flax import traverse_util

from endofast3r_jax import foundation
from endofast3r_jax import geometry
from endofast3r_jax import pretrained
from endofast3r_jax.data import pipeline
from endofast3r_jax.data import synthetic
from endofast3r_jax.models import endofast3r
from endofast3r_jax.models import reloc3r
from endofast3r_jax.training import loop
from endofast3r_jax.weights import reloc3r as reloc3r_weights
from tests import real_task


def _median_scaled_abs_rel(depth, reference):
  ratios = np.median(reference.reshape(len(reference), -1), 1) / np.median(
      depth.reshape(len(depth), -1), 1)
  return float(np.mean(np.abs(depth * ratios[:, None, None] - reference) / reference))


def _sigmoid_depth(logits, a, b, min_depth=0.1, max_depth=150.0):
  return geometry.disp_to_depth(1.0 / (1.0 + np.exp(-(a * logits + b))), min_depth, max_depth)[1]


def test_fitted_head_reproduces_the_relative_depth_that_the_plain_sigmoid_flattens(rng):
  """Logits like the mini foundation model's (median 1.2, a few times either way): through the
  plain sigmoid the depth spans < 2x and scores AbsRel > 0.3 against the relative head's 1/z;
  the fitted a·z + b brings that under 0.1."""
  logits = np.exp(rng.normal(np.log(1.2), 0.6, (6, 12, 16)))
  relative = 1.0 / logits
  plain = _sigmoid_depth(logits, 1.0, 0.0)
  assert plain.max() / plain.min() < 2.0
  assert _median_scaled_abs_rel(plain, relative) > 0.3
  a, b = pretrained.fit_sigmoid_head(logits, 0.1, 150.0)
  assert a > 0 and b < 0
  assert _median_scaled_abs_rel(_sigmoid_depth(logits, a, b), relative) < 0.1
  # The fit reads the model's own depth range: another range, another map.
  assert pretrained.fit_sigmoid_head(logits, 0.1, 150.0) != pretrained.fit_sigmoid_head(
      logits, 1.0, 5.0)


def test_calibration_maps_only_the_last_conv_to_a_z_plus_b(rng, monkeypatch):
  config = real_task.tiny_config('unused')
  model = endofast3r.build_model(config)
  frames = rng.uniform(0.0, 1.0, (2, 32, 64, 3)).astype(np.float32)
  shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, 2) + frames.shape[1:]))
  variables = jax.tree.map(lambda s: jnp.asarray(0.15 * rng.standard_normal(s.shape), s.dtype),
                           shapes)
  conv3 = variables['params']['depth']['head']['conv3']
  conv3['kernel'] = conv3['kernel'] * 0.2  # logits of a few units, as a pretrained head gives
  monkeypatch.setattr(pretrained, 'fit_sigmoid_head', lambda z, lo, hi: (1.5, -2.0))
  calibrated = pretrained.calibrate_depth_head(variables, model, frames)

  before = traverse_util.flatten_dict(variables, sep='/')
  after = traverse_util.flatten_dict(calibrated, sep='/')
  assert before.keys() == after.keys()
  changed = {k for k in before if not np.array_equal(before[k], after[k])}
  assert changed == {'params/depth/head/conv3/kernel', 'params/depth/head/conv3/bias'}
  logits = lambda v: [np.log(d) - np.log1p(-d) for d in map(np.asarray, model.apply(
      v, frames, method=model.disparities))]
  for z, z_new in zip(logits(variables), logits(calibrated)):  # every scale shares the head
    readable = (np.abs(z) < 6) & (np.abs(z_new) < 6)  # away from float32 saturation
    assert readable.mean() > 0.9 and np.std(z[readable]) > 1e-2
    np.testing.assert_allclose(z_new[readable], 1.5 * z[readable] - 2.0, rtol=1e-3, atol=1e-3)


def test_the_task_calibrates_on_the_first_training_frames_of_process_0(tmp_path, monkeypatch):
  synthetic.generate(tmp_path, sequences=1, frames=8, seed=0, height=real_task.HEIGHT,
                     width=real_task.WIDTH, workers=1)
  config = real_task.tiny_config(str(tmp_path), **{'model.depth.calibrate_head': True,
                                                   'optim.epochs': 10})
  seen = {}
  monkeypatch.setattr(pretrained, 'load_pretrained', lambda v, *args: {**v, 'loaded': True})
  monkeypatch.setattr(pretrained, 'calibrate_depth_head',
                      lambda v, model, frames: seen.update(frames=frames) or {**v, 'calibrated': True})
  out = loop.endofast3r_task(config).load_pretrained({})
  assert out == {'loaded': True, 'calibrated': True}
  batches = pipeline.train_batches(config, start_step=0, process_index=0, process_count=1)
  expected = np.concatenate([next(batches)['frames'][:, 0]
                             for _ in range(loop.CALIBRATION_FRAMES // config.optim.batch_size)])
  batches.close()
  np.testing.assert_array_equal(seen['frames'], expected)
  assert seen['frames'].shape == (loop.CALIBRATION_FRAMES, real_task.HEIGHT, real_task.WIDTH, 3)


# ---------------------------------------------------------------- model.pose.calibrate_head

def _angles_deg(a, b):
  a = a / np.linalg.norm(a, axis=-1, keepdims=True)
  b = b / np.linalg.norm(b, axis=-1, keepdims=True)
  return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def _rotation_deg(poses):
  cos = (np.trace(np.asarray(poses)[:, :3, :3], axis1=1, axis2=2) - 1) / 2
  return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_step_length_finds_the_translation_that_warps_view_1_into_view_2(rng):
  """View 2 rendered from view 1 by its depth and a known step along a known direction: the
  search returns that step (a grid point, so exactly), not its neighbours."""
  height, width = 96, 128
  texture = scipy.ndimage.gaussian_filter(rng.uniform(0, 1, (2, height, width, 3)),
                                          (0, 2, 2, 0))
  view1 = jnp.asarray((texture - texture.min()) / np.ptp(texture), jnp.float32)
  ys, xs = np.mgrid[0:height, 0:width]
  depth = jnp.asarray(np.stack([20 + 6 * np.sin(xs / 17.0) + 4 * np.cos(ys / 11.0)] * 2),
                      jnp.float32)
  K = jnp.asarray(np.tile([[[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]], (2, 1, 1)), jnp.float32)
  directions = np.array([[0.3, -0.2, 1.0], [-0.5, 0.1, 0.8]])
  directions /= np.linalg.norm(directions, axis=1, keepdims=True)
  length = float(pretrained.STEP_GRID[17] * np.median(depth))
  T = geometry.pose_from_axis_angle(jnp.zeros((2, 3)),
                                    length * jnp.asarray(directions, jnp.float32))
  view2 = geometry.warp_by_depth(view1, depth, K, jnp.linalg.inv(K), T)
  assert float(jnp.mean(jnp.abs(view2 - view1))) > 0.01  # the step moves the image
  found = pretrained.step_length(view1, view2, depth, K, directions)
  assert found == pytest.approx(length, rel=1e-5)


def _head_config(width=32):
  return ml_collections.ConfigDict({'head': 'reloc3rx', 'head_width': width,
                                    'head_output_scale': 0.03})


def test_fit_pose_head_reproduces_target_directions_without_rotation(rng):
  pairs, grid = 24, (3, 4)
  cfg = _head_config()
  head = reloc3r.PoseHead('reloc3rx', cfg.head_width, output_scale=cfg.head_output_scale)
  tokens = jnp.asarray(rng.standard_normal((pairs, 12, 16)), jnp.float32)
  params = head.init(jax.random.key(0), tokens, grid)['params']
  directions = rng.standard_normal((pairs, 3)) + [0.0, 0.0, 2.0]
  directions /= np.linalg.norm(directions, axis=1, keepdims=True)
  target = geometry.pose_from_axis_angle(jnp.zeros((pairs, 3)),
                                         0.01 * jnp.asarray(directions, jnp.float32))
  points = jnp.asarray([[x, y, 1.0] for x in (-0.5, 0.5) for y in (-0.4, 0.4)], jnp.float32)
  start = np.asarray(head.apply({'params': params}, tokens, grid))
  fitted, error = pretrained.fit_pose_head(params, tokens, grid, cfg, target, points)
  poses = np.asarray(head.apply({'params': fitted}, tokens, grid))
  assert np.median(_angles_deg(start[:, :3, 3], directions)) > 30  # a fresh head: any way
  assert np.median(_angles_deg(poses[:, :3, 3], directions)) < 3
  assert np.median(np.linalg.norm(poses[:, :3, 3], axis=1)) == pytest.approx(0.01, rel=0.05)
  assert np.median(_rotation_deg(poses)) < 0.1 and error < 0.1


def test_calibration_pairs_follow_the_pose_input_order():
  frames = np.arange(2 * 3).reshape(2, 3, 1, 1, 1).astype(np.float32)  # sample b, frame j
  batch = {'frames': frames, 'K': np.tile(np.eye(3, dtype=np.float32), (2, 1, 1))}
  ids = lambda x: x[:, 0, 0, 0].tolist()
  first, second, K = loop._calibration_pairs([batch], (0, -1, 1), 'temporal')
  # (f-1, f0) and (f0, f+1): the earlier frame is view 1.
  assert ids(first) == [1, 4, 0, 3] and ids(second) == [0, 3, 2, 5] and K.shape == (4, 3, 3)
  first, second, _ = loop._calibration_pairs([batch], (0, -1, 1), 'reference')
  assert ids(first) == [1, 4, 2, 5] and ids(second) == [0, 3, 0, 3]


def test_pose_calibration_reads_the_checkpoint_heads_directions_and_changes_only_the_head(
    tmp_path, rng, monkeypatch):
  """A tiny Reloc3r with a random 9-D head, saved in Reloc3r's naming and loaded as Reloc3rX:
  after the calibration the Reloc3rX head gives the pairs the 9-D head's translation
  directions on the same frames, at the searched step, with no rotation; nothing else moves."""
  config = real_task.tiny_config('unused')
  pose_cfg = config.model.pose
  sizes = {k: pose_cfg[k] for k in ('enc_width', 'enc_depth', 'enc_heads', 'dec_width',
                                    'dec_depth', 'dec_heads', 'head_width')}
  source = reloc3r.Reloc3r(head='reloc3r', **sizes)
  height, width = real_task.HEIGHT, real_task.WIDTH
  dummy = jnp.zeros((1, height, width, 3))
  source_params = source.init(jax.random.key(3), dummy, dummy)['params']
  path = tmp_path / 'reloc3r_tiny.safetensors'
  foundation.write_safetensors(path, reloc3r_weights.reloc3r_state_dict(source_params), {})
  config.model.pose.checkpoint = str(path)
  model = endofast3r.build_model(config)
  # The depth and pose networks only: the calibration reads nothing else, and the flow nets'
  # init compiles for longer than the rest of the test.
  view = model.pose_preprocess(dummy)
  variables = pretrained.load_pretrained({'params': {
      'depth': jax.jit(model.depth.init)(jax.random.key(0), dummy)['params'],
      'pose': jax.jit(model.pose.init)(jax.random.key(1), view, view)['params'],
  }, 'batch_stats': {}}, config.model)
  frames = jnp.asarray(scipy.ndimage.gaussian_filter(
      rng.uniform(0, 1, (12, height, width, 3)), (0, 3, 3, 0)) * 3 - 1, jnp.float32)
  frames = jnp.clip(frames, 0.0, 1.0)
  first, second = frames[:6], frames[6:]
  K = np.tile([[[90.0, 0, 64], [0, 90.0, 48], [0, 0, 1]]], (6, 1, 1)).astype(np.float32)
  monkeypatch.setattr(pretrained, 'step_length', lambda *args: 0.02)
  calibrated = pretrained.calibrate_pose_head(variables, model, pose_cfg, np.asarray(first),
                                              np.asarray(second), K)

  before = traverse_util.flatten_dict(variables, sep='/')
  after = traverse_util.flatten_dict(calibrated, sep='/')
  changed = {k for k in before if not np.array_equal(before[k], after[k])}
  assert changed and all(k.startswith('params/pose/head/') for k in changed)
  expected = np.asarray(source.apply({'params': source_params}, 2 * first - 1,
                                     2 * second - 1)['pose'])
  poses = np.asarray(model.apply(calibrated, first, second, method=model.relative_pose))
  fresh = np.asarray(model.apply(variables, first, second, method=model.relative_pose))
  assert np.median(_angles_deg(fresh[:, :3, 3], expected[:, :3, 3])) > 10
  assert np.median(_angles_deg(poses[:, :3, 3], expected[:, :3, 3])) < 3
  np.testing.assert_allclose(np.linalg.norm(poses[:, :3, 3], axis=1), 0.02, rtol=0.1)
  assert np.median(_rotation_deg(poses)) < 0.1
