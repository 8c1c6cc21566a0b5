"""The two phase objectives: one compile, finite gradients, which networks each phase trains,
BatchNorm bookkeeping, and that the true depth and pose score better than a wrong pose.

The default tests use tiny stand-ins with the real call signatures (ResNet-18 flow nets cost
minutes of CPU compile); the batch-4 256x320 run with the real flow nets and the demo-config
run with all real networks are marked slow.
"""

from __future__ import annotations

import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from configs import default
from configs import demo
from endofast3r_jax import adapters, geometry, objective
from endofast3r_jax.models.endofast3r import EndoFASt3r, build_model, init_variables
from endofast3r_jax.models.reloc3r import Reloc3r
from endofast3r_jax.models.flow import FlowNet
from endofast3r_jax.models.resnet import BatchNorm
from endofast3r_jax.training import optim, partition
from endofast3r_jax.training import step as step_lib


class TinyDepth(nn.Module):
  """4 sigmoid disparities from a 3x3 conv; ``fixed`` (if given) is scale 0's disparity."""

  @nn.compact
  def __call__(self, x, train: bool = False):
    logits = nn.Conv(1, (3, 3))(x)
    h, w = x.shape[1:3]
    return tuple(jax.image.resize(nn.sigmoid(logits), (x.shape[0], h // 2**s, w // 2**s, 1),
                                  'linear') for s in range(4))


class TinyPose(nn.Module):
  """pose = pose_from_axis_angle(mean features) · base (base: a fixed true pose, or I)."""
  base: tuple = ()

  @nn.compact
  def pair_poses(self, views, first, second, train: bool = False):
    feats = jnp.concatenate([views[np.asarray(first)], views[np.asarray(second)]],
                            -1).mean(axis=(1, 2))
    out = 1e-3 * nn.Dense(6, kernel_init=nn.initializers.zeros)(feats)
    T = geometry.pose_from_axis_angle(out[:, :3], out[:, 3:])
    base = jnp.asarray(self.base, jnp.float32) if self.base else jnp.eye(4)
    return {'pose': T @ base}


class TinyFlow(nn.Module):
  """FlowNet's signature and BatchNorm bookkeeping at a fraction of ResNet-18's compile time."""
  kind: str

  @nn.compact
  def __call__(self, source, target, train: bool = False, calls: int = 1):
    x = nn.Conv(8, (3, 3), strides=(2, 2))(jnp.concatenate([source, target], -1))
    x = nn.relu(BatchNorm(name='bn')(x, train, calls))
    channels = 2 if self.kind == 'optical_flow' else 3
    outs = []
    for s in range(4):
      y = nn.Conv(channels, (3, 3), name=f'head_{s}')(x if s == 0 else nn.avg_pool(
          x, (2**s, 2**s), (2**s, 2**s)))
      y = jax.image.resize(y, (y.shape[0], source.shape[1] // 2**s, source.shape[2] // 2**s,
                               channels), 'linear')
      outs.append(y if self.kind == 'optical_flow' else jnp.tanh(y))
    return tuple(outs)


def _model(base=(), real_flow: bool = False) -> EndoFASt3r:
  flow = FlowNet if real_flow else TinyFlow
  return EndoFASt3r(depth=TinyDepth(), pose=TinyPose(base), optical_flow=flow('optical_flow'),
                    appearance_flow=flow('appearance_flow'))


def _init(model: EndoFASt3r, h: int, w: int) -> dict:
  """``init_variables`` at h x w (the only config fields it reads)."""
  config = default.get_config()
  config.data.height, config.data.width = h, w
  return init_variables(model, jax.random.PRNGKey(0), config)


@pytest.fixture(scope='module')
def tiny_variables() -> dict:
  """``_model()``'s variables at 96x128, initialised (one compile) once for the module."""
  return _init(_model(), 96, 128)


def _batch(rng, b, h, w) -> dict:
  frames = rng.random((b, 3, h, w, 3), dtype=np.float32)
  K = np.array([[0.82 * w, 0, 0.5 * w], [0, 1.02 * h, 0.5 * h], [0, 0, 1]], np.float32)
  return {'frames': frames, 'frames_aug': frames, 'K': np.stack([K] * b),
          'K_inv': np.stack([np.linalg.inv(K)] * b)}


def _grad_fn(phase, model, loss_cfg, counter, trainable=(r'.*',)):
  """The phase's loss and gradients, frozen outside ``trainable`` as the train step does."""
  def loss(params, batch_stats, batch, rng):
    counter.append(1)  # runs at trace time only
    params = step_lib.freeze(params, partition.trainable_mask(params, trainable))
    return phase(params, batch_stats, batch, rng, model=model,
                 options=objective.LossOptions(**loss_cfg))
  return jax.jit(jax.value_and_grad(loss, has_aux=True))


def _norms(tree) -> dict[str, float]:
  return {k: float(jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(v))))
          for k, v in tree.items()}


def _changed(a, b) -> bool:
  return any(bool(jnp.any(x != y)) for x, y in zip(jax.tree_util.tree_leaves(a),
                                                   jax.tree_util.tree_leaves(b)))


def _run_phases(rng, b, h, w, variables, real_flow=False):
  config = default.get_config()
  config.data.height, config.data.width = h, w
  config.trainable.depth, config.trainable.pose = (r'depth/.*',), (r'pose/.*',)  # no adapters
  model = _model(real_flow=real_flow)
  params, stats = variables['params'], variables['batch_stats']
  results = {}
  for name, phase in (('flow', objective.flow_phase_loss), ('main', objective.main_phase_loss)):
    traces = []
    fn = _grad_fn(phase, model, config.loss, traces, optim.phase_patterns(config)[name])
    (loss, aux), grads = fn(params, stats, _batch(rng, b, h, w), jax.random.PRNGKey(1))
    (loss2, _), _ = fn(params, stats, _batch(rng, b, h, w), jax.random.PRNGKey(2))
    results[name] = (loss, loss2, aux, grads, len(traces))
  return stats, results


def _check_phases(stats, results):
  for name, (loss, loss2, aux, grads, traces) in results.items():
    assert traces == 1, f'{name} phase traced {traces} times'
    assert np.isfinite(float(loss)) and np.isfinite(float(loss2)) and float(loss) != float(loss2)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(grads))
    assert all(np.isfinite(float(v)) for v in aux['metrics'].values())
  flow_grads = _norms(results['flow'][3])
  assert flow_grads['optical_flow'] > 0
  assert flow_grads['depth'] == flow_grads['pose'] == flow_grads['appearance_flow'] == 0.0
  main_grads = _norms(results['main'][3])
  assert main_grads['optical_flow'] == 0.0
  assert min(main_grads['depth'], main_grads['pose'], main_grads['appearance_flow']) > 0
  flow_stats = results['flow'][2]['batch_stats']
  main_stats = results['main'][2]['batch_stats']
  assert _changed(flow_stats['optical_flow'], stats['optical_flow'])
  assert not _changed(flow_stats['appearance_flow'], stats['appearance_flow'])
  assert _changed(main_stats['appearance_flow'], stats['appearance_flow'])
  assert not _changed(main_stats['optical_flow'], stats['optical_flow'])
  main_metrics = results['main'][2]['metrics']
  for term in ('reprojection', 'transform_constraint', 'transform_smoothness',
               'disparity_smoothness'):
    assert term in main_metrics


def test_phases_compile_once_with_finite_grads_and_train_the_right_networks(
    rng, tiny_variables):
  stats, results = _run_phases(rng, 2, 96, 128, tiny_variables)
  _check_phases(stats, results)


@pytest.mark.slow
def test_phases_at_batch_4_256x320(rng):
  stats, results = _run_phases(rng, 4, 256, 320, _init(_model(real_flow=True), 256, 320),
                               real_flow=True)
  _check_phases(stats, results)


def _plane_scene(h, w):
  """Target and source frames of a textured slanted plane, the true target depth and T."""
  K = np.array([[0.82 * w, 0, 0.5 * w], [0, 1.02 * h, 0.5 * h], [0, 0, 1]])
  K_inv = np.linalg.inv(K)
  normal = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
  angle, t = np.array([0.0, 0.01, 0.0], np.float32), np.array([0.4, 0.0, 0.1])
  R = np.asarray(geometry.rodrigues(angle[None]))[0].astype(np.float64)
  grid = np.asarray(geometry.pixel_grid(h, w), np.float64)
  rays = np.concatenate([grid, np.ones((h, w, 1))], -1) @ K_inv.T

  def texture(p):
    return np.stack([0.5 + 0.25 * np.sin(1.3 * p[..., 0] + c) * np.cos(1.1 * p[..., 1] - c)
                     for c in (0.0, 0.7, 1.4)], -1)

  depth = 10.0 / (rays @ normal)
  target = texture(rays * depth[..., None])
  normal_s = R @ normal
  depth_s = (10.0 + normal_s @ t) / (rays @ normal_s)
  source = texture(((rays * depth_s[..., None]) - t) @ R)
  T = np.eye(4)
  T[:3, :3], T[:3, 3] = R, t
  return target, source, depth, T, K, K_inv


class TrueDepth(nn.Module):
  """The sigmoid disparity of a fixed depth map [H, W] (min 0.1, max 150) at 4 scales."""
  depth: np.ndarray

  @nn.compact
  def __call__(self, x, train: bool = False):
    scale = self.param('scale', nn.initializers.ones, ())
    disp = (1 / self.depth - 1 / 150.0) / (1 / 0.1 - 1 / 150.0)
    d = jnp.asarray(disp, jnp.float32)[None, ..., None] * scale
    h, w = self.depth.shape
    return tuple(jax.image.resize(d, (1, h // 2**s, w // 2**s, 1), 'linear') for s in range(4))


def _plane_model(depth: np.ndarray, pose: np.ndarray) -> EndoFASt3r:
  """TrueDepth of ``depth``, TinyPose on the fixed ``pose``, and tiny flow nets."""
  return EndoFASt3r(depth=TrueDepth(depth), pose=TinyPose(tuple(map(tuple, pose))),
                    optical_flow=TinyFlow('optical_flow'),
                    appearance_flow=TinyFlow('appearance_flow'))


@pytest.fixture(scope='module')
def plane_variables() -> dict:
  """The variables of every ``_plane_model`` of the 96x128 plane scene, initialised once: the
  depth map and the base pose are constants of the modules, not parameters."""
  depth = _plane_scene(96, 128)[2]
  return _init(_plane_model(depth, np.eye(4)), 96, 128)


def test_true_depth_and_pose_beat_a_wrong_pose(plane_variables):
  """Main-phase photometric term with zero flow and appearance nets: the true geometry scores
  far better than the same depth with a wrong translation."""
  h, w = 96, 128
  target, source, depth, T, K, K_inv = _plane_scene(h, w)
  frames = np.stack([target, source, source], 0)[None].astype(np.float32)
  batch = {'frames': frames, 'frames_aug': frames, 'K': K[None].astype(np.float32),
           'K_inv': K_inv[None].astype(np.float32)}
  config = default.get_config()
  config.data.height, config.data.width = h, w
  scores = {}
  for label, pose in (('true', T), ('wrong', T @ np.diag([1, 1, 1, 1.0]) + np.array(
      [[0, 0, 0, 0.6], [0, 0, 0, -0.4], [0, 0, 0, 0], [0, 0, 0, 0]]))):
    model = _plane_model(depth, pose)
    variables = plane_variables
    zero = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)
    params = dict(variables['params'])
    params['optical_flow'] = zero(params['optical_flow'])  # zero flow: registration = source
    params['appearance_flow'] = zero(params['appearance_flow'])  # tanh(0): refined = target
    _, aux = jax.jit(lambda p, s, b: objective.main_phase_loss(
        p, s, b, jax.random.PRNGKey(0), model=model,
        options=objective.LossOptions(**config.loss)))(
            params, variables['batch_stats'], batch)
    scores[label] = float(aux['metrics']['reprojection'])
    if label == 'true':
      warped = np.asarray(aux['outputs']['warped0'])[0]
      interior = np.s_[8:-8, 8:-24]
      assert np.abs(warped - target)[interior].mean() < 5e-3
  assert scores['true'] < 0.5 * scores['wrong']


@pytest.mark.slow
def test_demo_config_end_to_end(rng):
  config = demo.get_config()
  model = build_model(config)
  variables = init_variables(model, jax.random.PRNGKey(0), config)
  batch = _batch(rng, 2, config.data.height, config.data.width)
  for phase in (objective.flow_phase_loss, objective.main_phase_loss):
    traces = []
    (loss, _), grads = _grad_fn(phase, model, config.loss, traces)(
        variables['params'], variables['batch_stats'], batch, jax.random.PRNGKey(1))
    assert np.isfinite(float(loss))
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(grads))
  disp0 = objective.predict_depth(variables, batch['frames'][:, 0], model=model)
  assert disp0.shape == (2, config.data.height, config.data.width, 1)
  T = objective.predict_pose(variables, batch['frames'][:, 1], batch['frames'][:, 0], model=model)
  assert T.shape == (2, 4, 4)


def test_temporal_pose_order_puts_the_earlier_frame_first_and_inverts_later_sources(
    rng, tiny_variables):
  config = default.get_config()
  h, w = 96, 128
  config.data.height, config.data.width = h, w
  config.loss.pose_input_order = 'temporal'
  model = _model()
  variables = tiny_variables
  params = dict(variables['params'])
  params['pose'] = jax.tree_util.tree_map(
      lambda x: jnp.asarray(rng.normal(size=x.shape) * 50, x.dtype), params['pose'])
  batch = _batch(rng, 2, h, w)
  _, aux = jax.jit(lambda p: objective.main_phase_loss(
      p, variables['batch_stats'], batch, jax.random.PRNGKey(0), model=model,
      options=objective.LossOptions(**config.loss), frame_ids=(0, -1, 1)))(params)
  pose = lambda a, b: model.apply({'params': params}, a, b, method=EndoFASt3r.relative_pose)
  frames = batch['frames_aug']
  earlier = pose(frames[:, 1], frames[:, 0])  # frame -1 first: already target -> source
  later = geometry.invert_pose(pose(frames[:, 0], frames[:, 2]))  # frame 0 first, inverted
  poses = np.asarray(aux['outputs']['poses'])
  assert np.abs(np.asarray(earlier) - np.eye(4)).max() > 1e-3
  np.testing.assert_allclose(poses[:, 0], earlier, atol=1e-6)
  np.testing.assert_allclose(poses[:, 1], later, atol=1e-6)
  config.loss.pose_input_order = 'sideways'
  with pytest.raises(ValueError, match='pose_input_order'):
    objective.main_phase_loss(params, variables['batch_stats'], batch, jax.random.PRNGKey(0),
                              model=model, options=objective.LossOptions(**config.loss))


def test_ground_truth_pose_source_warps_with_the_batch_poses_and_leaves_the_pose_net_alone(
    plane_variables):
  h, w = 96, 128
  target, source, depth, T, K, K_inv = _plane_scene(h, w)
  frames = np.stack([target, source, source], 0)[None].astype(np.float32)
  scale = 0.5  # the batch's GT translation is twice the depth net's units
  T_batch = T.copy()
  T_batch[:3, 3] /= scale
  batch = {'frames': frames, 'frames_aug': frames, 'K': K[None].astype(np.float32),
           'K_inv': K_inv[None].astype(np.float32),
           'pose_gt': np.stack([np.eye(4), T_batch, T_batch])[None].astype(np.float32)}
  config = default.get_config()
  config.data.height, config.data.width = h, w
  config.loss.pose_source = 'ground_truth'
  config.loss.ground_truth_translation_scale = scale
  wrong = np.eye(4)
  wrong[:3, 3] = (0.6, -0.4, 0.0)  # what the pose net alone would give
  model = _plane_model(depth, wrong)
  variables = plane_variables
  params = dict(variables['params'])
  params['optical_flow'] = jax.tree_util.tree_map(jnp.zeros_like, params['optical_flow'])
  params['appearance_flow'] = jax.tree_util.tree_map(jnp.zeros_like, params['appearance_flow'])
  loss_fn = lambda p: objective.main_phase_loss(
      p, variables['batch_stats'], batch, jax.random.PRNGKey(0), model=model,
      options=objective.LossOptions(**config.loss))
  (_, aux), grads = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))(params)
  np.testing.assert_allclose(np.asarray(aux['outputs']['poses'])[0], np.stack([T, T]),
                             atol=1e-6)
  warped = np.asarray(aux['outputs']['warped0'])[0]
  assert np.abs(warped - target)[8:-8, 8:-24].mean() < 5e-3
  assert all(not np.asarray(g).any() for g in jax.tree_util.tree_leaves(grads['pose']))
  assert np.asarray(grads['depth']['scale']) != 0
  del batch['pose_gt']
  with pytest.raises(ValueError, match='pose_gt'):
    loss_fn(params)
  config.loss.pose_source = 'oracle'
  with pytest.raises(ValueError, match='pose_source'):
    loss_fn(params)



def _pair_api_network_poses(model, variables, frames_aug, rng, later):
  """The main phase's poses before each frame was encoded once: the target broadcast into
  view 2 of every (source, target) pair and the plain pair API (``Reloc3r.__call__``, which
  runs the full decoder), 2·n·B encoder passes."""
  sources = objective._sources(frames_aug)
  n, batch_size = sources.shape[:2]
  view1, view2 = sources, jnp.broadcast_to(frames_aug[:, 0], sources.shape)
  swap = later[:, None, None, None, None]
  view1, view2 = jnp.where(swap, view2, view1), jnp.where(swap, view1, view2)
  poses = model.apply(variables, objective._merge(view1), objective._merge(view2),
                      method=lambda m, a, b: m.pose(2 * a - 1, 2 * b - 1, train=True)['pose'],
                      rngs={'dropout': rng}).reshape(n, batch_size, 4, 4)
  return jnp.where(later[:, None, None, None], geometry.invert_pose(poses), poses)


def _relative_errors(new, old) -> list[float]:
  """‖new − old‖ / ‖old‖ of every leaf (‖new‖ where old is all zeros)."""
  errors = []
  for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(old)):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    norm = np.linalg.norm(b)
    errors.append(float(np.linalg.norm(a - b) / (norm if norm else 1.0)))
  return errors


# jaxlib's default emitters, where tests/conftest.py switched them off for the suite.
DEFAULT_EMITTERS = ({'xla_cpu_use_fusion_emitters': True}
                    if 'xla_cpu_use_fusion_emitters' in os.environ.get('XLA_FLAGS', '') else {})


@pytest.fixture(scope='module')
def domora_model() -> tuple[EndoFASt3r, dict]:
  """(model, variables at 96x128) of a DoMoRA Reloc3rX (MoRA dropout off: its masks depend on
  the batch layout) and the tiny depth and flow nets, initialised once for both pose orders."""
  adapter = default.adapter_config('domora', (4, 4))
  adapter.mora_dropout = 0.0
  specs = adapters.block_specs(64, 3 * 64, **adapter)
  pose = Reloc3r(enc_width=64, enc_depth=2, enc_heads=4, dec_width=64, dec_depth=2,
                 dec_heads=4, head_width=32, head_output_scale=0.05,
                 enc_adapters=specs, dec_adapters=specs)
  model = EndoFASt3r(depth=TinyDepth(), pose=pose, optical_flow=TinyFlow('optical_flow'),
                     appearance_flow=TinyFlow('appearance_flow'))
  return model, _init(model, 96, 128)


def _perturbed_pose(rng, params: dict) -> dict:
  """The DoMoRA Reloc3rX's parameters with every leaf moved off its init (random adapters)."""
  params = dict(params)
  params['pose'] = jax.tree_util.tree_map(
      lambda x: x + jnp.asarray(rng.normal(size=x.shape) * 0.05, x.dtype), params['pose'])
  return params


def test_frames_encoded_once_give_the_pair_api_step(rng, monkeypatch, domora_model):
  """A DoMoRA Reloc3rX (random adapters) with each of the B·F frames encoded once and view 1's
  last decoder layer skipped: the main phase's losses, metrics, outputs and gradients are those
  of the pair API (the reference pose order; the temporal order's poses: the next test).

  Both programs compile with XLA:CPU's fusion emitters, jaxlib's default and the entry points'
  (tests/conftest.py's quick-compile emitters round the two batchings differently: 1.2e-6)."""
  h, w, b = 96, 128, 2
  config = default.get_config()
  config.data.height, config.data.width = h, w
  assert config.loss.pose_input_order == 'reference'
  model, variables = domora_model
  params = _perturbed_pose(rng, variables['params'])
  batch = _batch(rng, b, h, w)

  def step():
    fn = lambda p: objective.main_phase_loss(p, variables['batch_stats'], batch,
                                             jax.random.PRNGKey(3), model=model,
                                             options=objective.LossOptions(**config.loss))
    return jax.jit(jax.value_and_grad(fn, has_aux=True)).lower(params).compile(
        compiler_options=DEFAULT_EMITTERS)(params)

  (loss, aux), grads = step()
  monkeypatch.setattr(objective, '_network_poses', _pair_api_network_poses)
  (loss_pairs, aux_pairs), grads_pairs = step()
  assert np.abs(np.asarray(aux['outputs']['poses']) - np.eye(4)).max() > 1e-3
  np.testing.assert_allclose(loss, loss_pairs, rtol=1e-6)
  for name in aux_pairs['metrics']:
    np.testing.assert_allclose(aux['metrics'][name], aux_pairs['metrics'][name], rtol=1e-6,
                               err_msg=name)
  assert max(_relative_errors(aux['outputs'], aux_pairs['outputs'])) <= 1e-6
  assert max(_relative_errors(grads['pose'], grads_pairs['pose'])) <= 1e-6
  assert max(_relative_errors(grads, grads_pairs)) <= 1e-6


def test_frames_encoded_once_give_the_pair_api_poses_in_temporal_order(rng, domora_model):
  """The temporal order changes only the main phase's poses (the later source is posed
  target-first and inverted): ``_network_poses`` gives the pair API's poses and, for a random
  cotangent, its parameter and frame gradients (1e-6 relative), with the fusion emitters."""
  h, w, b = 96, 128, 2
  model, variables = domora_model
  variables = dict(variables, params=_perturbed_pose(rng, variables['params']))
  frames = jnp.asarray(rng.random((b, 3, h, w, 3), dtype=np.float32))
  later = objective.later_sources('temporal', (0, -1, 1), 2)
  assert later.tolist() == [False, True]
  cotangent = jnp.asarray(rng.normal(size=(2, b, 4, 4)), jnp.float32)

  def vjp(network_poses):
    def fn(params, frames):
      return network_poses(model, dict(variables, params=params), frames,
                           jax.random.PRNGKey(3), later)
    def value_and_vjp(params, frames):
      poses, pullback = jax.vjp(fn, params, frames)
      return poses, pullback(cotangent)
    return jax.jit(value_and_vjp).lower(variables['params'], frames).compile(
        compiler_options=DEFAULT_EMITTERS)(variables['params'], frames)

  poses, (grads, frame_grads) = vjp(objective._network_poses)
  poses_pairs, (grads_pairs, frame_grads_pairs) = vjp(_pair_api_network_poses)
  assert np.abs(np.asarray(poses) - np.eye(4)).max() > 1e-3
  assert max(_relative_errors(poses, poses_pairs)) <= 1e-6
  assert max(_relative_errors(grads['pose'], grads_pairs['pose'])) <= 1e-6
  assert max(_relative_errors(frame_grads, frame_grads_pairs)) <= 1e-6


# ------------------------------------------------------------------------------------ reference
# The released trainer's loss (tests/objective_torch_reference.py, float64 torch) and the
# project's objective on the same network outputs. 176 px is torchmetrics' MS-SSIM minimum.

REF_B, REF_H, REF_W, REF_SCALES = 2, 176, 192, 4


@pytest.fixture(scope='module')
def released():
  torch = pytest.importorskip('torch')
  pytest.importorskip('torchmetrics')
  from tests import objective_torch_reference
  threads = torch.get_num_threads()
  torch.set_num_threads(1)  # float64 convolutions: 1 thread is ~3x cheaper on 2 shared cores
  yield objective_torch_reference
  torch.set_num_threads(threads)


def _smooth(rng, shape, sigma) -> np.ndarray:
  """Unit-range smooth noise over the two spatial axes (-3, -2) of ``shape``."""
  x = ndimage.gaussian_filter(rng.standard_normal(shape), sigma=(0,) * (len(shape) - 3)
                              + (sigma, sigma, 0))
  return x / np.abs(x).max()


def _network_outputs(rng, n: int = 2) -> tuple[np.ndarray, dict]:
  """Frames [B, 1 + n, H, W, 3] and every network output the two phases consume.

  The reverse flow is piecewise constant with dyadic values, so its splat counts are exact in
  float32 and float64 (the 0.95 threshold cannot flip between the two) and include counts
  between 0.5 and 0.95.
  """
  b, h, w = REF_B, REF_H, REF_W
  frames = np.clip(0.5 + 0.45 * _smooth(rng, (b, 1 + n, h, w, 3), 3.0), 0, 1)
  sizes = [(h // 2**s, w // 2**s) for s in range(REF_SCALES)]
  flows = [3.0 * _smooth(rng, (n, b) + size + (2,), 4.0) for size in sizes]
  steps = np.array([-1.5, -0.75, -0.25, 0.0, 0.0, 0.5, 1.25, 2.0])
  blocks = rng.choice(steps, (n, b, h // 16, w // 16, 2))
  reverse = np.repeat(np.repeat(blocks, 16, axis=2), 16, axis=3)
  transforms = [0.4 * np.tanh(2 * _smooth(rng, (n, b) + size + (3,), 3.0)) for size in sizes]
  disps = [0.05 + 0.1 * (1 + _smooth(rng, (b,) + size + (1,), 3.0)) for size in sizes]
  angles = 0.02 * rng.standard_normal((n, b, 3))
  translations = 0.02 * rng.standard_normal((n, b, 3))
  poses = np.asarray(geometry.pose_from_axis_angle(jnp.asarray(angles, jnp.float32),
                                                   jnp.asarray(translations, jnp.float32)))
  f32 = lambda x: [np.asarray(a, np.float32) for a in x]
  outputs = {'flow': f32(flows), 'reverse_flow': np.float32(reverse),
             'appearance_flow': f32(transforms), 'disparities': f32(disps),
             'poses': poses.astype(np.float32)}
  return frames.astype(np.float32), outputs


def _intrinsics(b: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
  K = np.array([[0.82 * w, 0, 0.5 * w], [0, 1.02 * h, 0.5 * h], [0, 0, 1]], np.float32)
  return np.stack([K] * b), np.stack([np.linalg.inv(K)] * b).astype(np.float32)


def _torch_nchw(torch, x: np.ndarray, grad: bool = False):
  t = torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, -3))).double()
  return t.requires_grad_(grad)


def _to_hwc(t) -> np.ndarray:
  return np.moveaxis(t.detach().numpy(), -3, -1)


def _released_inputs(torch, frames, outputs, frame_ids=(0, -1, 1)):
  """The trainer's ``inputs`` and the network outputs (leaves with gradients) in its layout."""
  colors = objective.image_pyramid(jnp.asarray(frames[:, 0]), REF_SCALES)
  inputs = {('color', 0, s): _torch_nchw(torch, np.asarray(c)) for s, c in enumerate(colors)}
  for i, f in enumerate(frame_ids[1:]):
    inputs[('color', f, 0)] = _torch_nchw(torch, frames[:, 1 + i])
  K3, K_inv3 = _intrinsics(*frames.shape[:1], *frames.shape[2:4])
  for key, m in (('K', K3), ('inv_K', K_inv3)):
    m4 = np.tile(np.eye(4), (len(m), 1, 1))
    m4[:, :3, :3] = m
    inputs[(key, 0)] = torch.from_numpy(m4)
  nets = {}
  for i, f in enumerate(frame_ids[1:]):
    for s in range(REF_SCALES):
      nets[('position', s, f)] = _torch_nchw(torch, outputs['flow'][s][i], True)
      nets[('transform', s, f)] = _torch_nchw(torch, outputs['appearance_flow'][s][i], True)
    nets[('position_reverse', 0, f)] = _torch_nchw(torch, outputs['reverse_flow'][i])
    nets[('cam_T_cam', 0, f)] = torch.from_numpy(
        outputs['poses'][i].astype(np.float64)).requires_grad_(True)
  for s in range(REF_SCALES):
    nets[('disp', s)] = _torch_nchw(torch, outputs['disparities'][s], True)
  return inputs, nets


def _released_grads(torch, nets, frame_ids=(0, -1, 1)) -> dict:
  """d loss / d outputs of the torch leaves, in the project's layout (zeros where detached)."""
  grad = lambda t: np.zeros(t.shape) if t.grad is None else t.grad.numpy()
  hwc = lambda t: np.moveaxis(grad(t), -3, -1)
  sources = frame_ids[1:]
  return {
      'flow': [np.stack([hwc(nets[('position', s, f)]) for f in sources])
               for s in range(REF_SCALES)],
      'appearance_flow': [np.stack([hwc(nets[('transform', s, f)]) for f in sources])
                          for s in range(REF_SCALES)],
      'disparities': [hwc(nets[('disp', s)]) for s in range(REF_SCALES)],
      'poses': np.stack([grad(nets[('cam_T_cam', 0, f)]) for f in sources]),
  }


def _assert_grads_close(ours, expected, names):
  for name in names:
    for got, want in zip(jax.tree_util.tree_leaves(ours[name]),
                         jax.tree_util.tree_leaves(expected[name])):
      np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4,
                                 atol=1e-4 * np.abs(want).max() + 1e-12, err_msg=name)


def _ref_config():
  """The default config at the reference size; ``loss.flow_align_corners`` is the config's."""
  config = default.get_config()
  config.data.height, config.data.width = REF_H, REF_W
  return config


def _ours(loss_fn, frames, outputs):
  """(loss, metrics), d loss / d outputs of ``loss_fn(frames, outputs) -> (loss, metrics,
  images)`` in float64, like the reference. In float32, sample coordinates land on the other
  side of an integer for ~1e-5 of the pixels, where bilinear sampling's gradient jumps."""
  with jax.enable_x64(True):
    f64 = lambda tree: jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)
    (loss, metrics), grads = jax.jit(jax.value_and_grad(
        lambda o: loss_fn(f64(frames), o)[:2], has_aux=True))(f64(outputs))
  assert loss.dtype == jnp.float64
  return (loss, metrics), grads


def _assert_values(ours, expected):
  """Loss and metrics within 1e-5 relative of the reference's."""
  loss, metrics = ours
  assert float(loss) == pytest.approx(expected['loss'], rel=1e-5)
  for name, value in expected.items():
    assert float(metrics[name]) == pytest.approx(value, rel=1e-5), name


def test_flow_phase_matches_the_released_trainer(released):
  import torch
  rng = np.random.default_rng(3)
  frames, outputs = _network_outputs(rng)
  count = geometry.splat_count(jnp.asarray(_merge_sources(outputs['reverse_flow'])))
  assert bool(jnp.any((count > 0.5) & (count <= 0.95)))  # the threshold matters here
  config = _ref_config()
  flow_outputs = {k: outputs[k] for k in ('flow', 'reverse_flow', 'appearance_flow')}
  values, grads = _ours(lambda f, o: objective.flow_phase_objective(
      f, o, objective.LossOptions(**config.loss)), frames,
                         flow_outputs)
  inputs, nets = _released_inputs(torch, frames, outputs)
  reference = released.ReleasedObjective(REF_H, REF_W,
                                         flow_align_corners=config.loss.flow_align_corners)
  losses, ref_outputs = reference.flow_phase(inputs, nets)
  losses['loss'].backward()
  value = lambda key: float(losses[key].detach())
  scales = range(REF_SCALES)
  masks = np.stack([_to_hwc(ref_outputs[('occu_mask_backward', 0, f)]) for f in (-1, 1)])
  expected = {'loss': value('loss'),
              'reprojection': np.mean([value(('term', 'reprojection', s)) / 2 for s in scales]),
              'flow_smoothness': np.mean([value(('term', 'flow_smoothness', s)) / 2
                                          for s in scales]),
              'visible_fraction': masks.mean(),
              **{f'loss/scale_{s}': value(f'loss/{s}') for s in scales}}
  _assert_values(values, expected)
  expected_grads = _released_grads(torch, nets)
  assert all(not g.any() for g in expected_grads['appearance_flow'])  # refined is detached
  _assert_grads_close(grads, expected_grads, ('flow', 'appearance_flow'))


def test_main_phase_matches_the_released_trainer(released):
  import torch
  rng = np.random.default_rng(4)
  frames, outputs = _network_outputs(rng)
  K, K_inv = _intrinsics(REF_B, REF_H, REF_W)
  config = _ref_config()

  def loss_fn(f, o):
    flow_outputs = {k: o[k] for k in ('flow', 'reverse_flow', 'appearance_flow')}
    return objective.main_phase_objective(
        f, K.astype(f.dtype), K_inv.astype(f.dtype), o['disparities'], o['poses'],
        flow_outputs, objective.LossOptions(**config.loss),
        depth_range=(config.model.depth.min_depth, config.model.depth.max_depth))

  values, grads = _ours(loss_fn, frames, outputs)
  inputs, nets = _released_inputs(torch, frames, outputs)
  reference = released.ReleasedObjective(REF_H, REF_W,
                                         flow_align_corners=config.loss.flow_align_corners)
  losses, ref_outputs = reference.main_phase(inputs, nets)
  losses['loss'].backward()
  value = lambda key: float(losses[key].detach())
  scales = range(REF_SCALES)
  term = lambda name, sources: np.mean([value(('term', name, s)) / sources for s in scales])
  masks = np.stack([_to_hwc(ref_outputs[('occu_mask_backward', 0, f)]) for f in (-1, 1)])
  expected = {'loss': value('loss'),
              'reprojection': term('reprojection', 2),
              'transform_constraint': term('transform_constraint', 2),
              'transform_smoothness': term('transform_smoothness', 2),
              'disparity_smoothness': term('disparity_smoothness', 1),
              'visible_fraction': masks.mean(),
              'translation_norm': np.linalg.norm(outputs['poses'][..., :3, 3], axis=-1).mean(),
              **{f'loss/scale_{s}': value(f'loss/{s}') for s in scales}}
  _assert_values(values, expected)
  expected_grads = _released_grads(torch, nets)
  assert all(not g.any() for g in expected_grads['flow'])  # the registration is detached
  _assert_grads_close(grads, expected_grads, ('flow', 'appearance_flow', 'disparities', 'poses'))


def _merge_sources(x: np.ndarray) -> np.ndarray:
  return x.reshape((-1,) + x.shape[2:])


def test_default_loss_constants_are_the_released_trainers(released):
  loss = default.get_config().loss
  options = released.RELEASED_OPTIONS
  assert loss.ssim_weight == released.SSIM_WEIGHT
  assert loss.occlusion_threshold == released.OCCLUSION_THRESHOLD
  assert loss.transform_constraint_weight == options['transform_constraint']
  assert loss.transform_smoothness_weight == options['transform_smoothness']
  assert loss.disparity_smoothness_weight == options['disparity_smoothness']
  assert loss.flow_smoothness_weight == options['position_smoothness']
  assert loss.num_scales == len(options['scales'])
  depth = default.get_config().model.depth
  assert (depth.min_depth, depth.max_depth) == (options['min_depth'], options['max_depth'])
  assert tuple(default.get_config().data.frame_ids) == options['frame_ids']


def test_the_objective_and_model_input_checks_fire(rng, tiny_variables):
  config = default.get_config()
  h, w = 96, 128
  config.data.height, config.data.width = h, w
  model = _model()
  variables = tiny_variables
  params, stats = variables['params'], variables['batch_stats']
  key = jax.random.PRNGKey(0)

  def run(phase, batch, loss_cfg=config.loss, **kwargs):
    return phase(params, stats, batch, key, model=model,
                 options=objective.LossOptions(**loss_cfg), **kwargs)

  batch = _batch(rng, 1, h, w)
  with pytest.raises(AssertionError):  # rank 4 instead of [B, F, H, W, 3]
    run(objective.flow_phase_loss, {**batch, 'frames': batch['frames'][:, 0]})
  with pytest.raises(ValueError, match=r"batch\['frames'\]"):  # a target without sources
    run(objective.flow_phase_loss, {**batch, 'frames': batch['frames'][:, :1],
                                    'frames_aug': batch['frames_aug'][:, :1]})
  with pytest.raises(AssertionError):  # K of another batch size
    run(objective.main_phase_loss, {**batch, 'K': np.concatenate([batch['K']] * 2)})
  for phase in (objective.flow_phase_loss, objective.main_phase_loss):
    for num_scales in (0, 5):
      loss_cfg = config.loss.copy_and_resolve_references()
      loss_cfg.num_scales = num_scales
      with pytest.raises(ValueError, match='num_scales'):
        run(phase, batch, loss_cfg)
  temporal = config.loss.copy_and_resolve_references()
  temporal.pose_input_order = 'temporal'
  with pytest.raises(ValueError, match='frame_ids'):  # 3 frames, 2 ids
    run(objective.main_phase_loss, batch, temporal, frame_ids=(0, -1))
  frames = jnp.asarray(batch['frames'])
  outputs = {'flow': [jnp.zeros((2, 1, h >> s, w >> s, 2)) for s in range(4)],
             'reverse_flow': jnp.zeros((2, 1, h, w, 2)),
             'appearance_flow': [jnp.zeros((2, 1, h >> s, w >> s, 3)) for s in range(4)]}
  disps = [jnp.full((1, h >> s, w >> s, 1), 0.1) for s in range(4)]
  with pytest.raises(AssertionError):  # one pose for two sources
    objective.main_phase_objective(frames, batch['K'], batch['K_inv'], disps,
                                   jnp.eye(4)[None, None], outputs,
                                   objective.LossOptions(**config.loss),
                                   depth_range=(0.1, 150.0))

  real = build_model(config)  # the model's own checks, before any parameter exists
  x = jnp.zeros((1, h, w, 3))
  with pytest.raises(ValueError, match='multiples of 32'):
    real.init(key, x[:, :h - 16], x[:, :h - 16], method=lambda m, s, t: m.optical_flow(s, t))
  with pytest.raises(ValueError, match=r'must both be \[B, H, W, 3\]'):
    real.init(key, x, x[:, :h // 2], method=lambda m, s, t: m.appearance_flow(s, t))
  with pytest.raises(AssertionError):  # an RGBA frame
    real.init(key, jnp.zeros((1, h, w, 4)), method=EndoFASt3r.disparities)
