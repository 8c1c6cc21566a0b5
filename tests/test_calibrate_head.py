"""model.depth.calibrate_head: the sigmoid head fitted to re-read the relative head's depth."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from endofast3r_jax import geometry
from endofast3r_jax import pretrained
from endofast3r_jax.data import pipeline
from endofast3r_jax.data import synthetic
from endofast3r_jax.models import endofast3r
from endofast3r_jax.training import loop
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
