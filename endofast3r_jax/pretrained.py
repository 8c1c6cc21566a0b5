"""Public entry points to the foundation models, loaded from the official checkpoint files, and
:func:`load_pretrained`, which fills a run's fresh variables from its config's checkpoints.

    from endofast3r_jax.pretrained import depth_anything_v2, reloc3r
    model, variables = depth_anything_v2('depth_anything_v2_vits.pth', head='relative')
    disparity = model.apply(variables, x)            # x: float32 NHWC, normalised by the caller
    model, variables = reloc3r('Reloc3r-512.pth', head='reloc3r')
    out = model.apply(variables, view1, view2)       # views: float32 NHWC in [-1, 1]
    model, variables = endofast3r('best_weights_2025')  # the released trained model
    disps = model.apply(variables, x01, method=model.disparities)  # x01: NHWC in [0, 1]

Nothing is downloaded: pass the path of a file you have.
"""

from __future__ import annotations

from collections.abc import Callable
import functools
import logging
from pathlib import Path
from typing import Any

import flax.linen as nn
from flax import traverse_util
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from endofast3r_jax import geometry
from endofast3r_jax import losses
from endofast3r_jax import preflight
from endofast3r_jax.models import endofast3r as model_lib
from endofast3r_jax.models import reloc3r as reloc3r_model
from endofast3r_jax.training import optim
from endofast3r_jax.weights import af_sfmlearner, common
from endofast3r_jax.weights import depth_anything as da_weights
from endofast3r_jax.weights import endofast3r as released
from endofast3r_jax.weights import reloc3r as reloc3r_weights

log = logging.getLogger(__name__)


def depth_anything_v2(path: str | Path, head: str = 'relative',
                      **overrides: Any) -> tuple[nn.Module, dict]:
  """Depth Anything V2 from HF safetensors or the original ``depth_anything_v2_vit*.pth``."""
  return da_weights.load_depth_anything_v2(path, head=head, **overrides)


def released_config() -> Any:
  """``configs/scared.py`` (the paper's model, which the released files fit); it lives beside
  the package, so run from the repository root."""
  from configs import scared  # configs/ sits beside the package, not inside it
  return scared.get_config()


def endofast3r(folder: str | Path, config: Any = None) -> tuple[nn.Module, dict]:
  """The trained Endo-FASt3r of the released folder (``depth_model.pth``, ``pose.pth``,
  ``position_encoder.pth``, ``position.pth``, ``transform_encoder.pth``, ``transform.pth``).

  ``config`` describes the model (default :func:`released_config`); its checkpoint paths are
  not read. Returns ``(EndoFASt3r, {'params', 'batch_stats'})`` of all four networks.
  """
  config = config if config is not None else released_config()
  model = model_lib.build_model(config)
  shapes = jax.eval_shape(lambda rng: model_lib.init_variables(model, rng, config),
                          jax.random.PRNGKey(0))
  template = jax.tree.map(lambda s: np.broadcast_to(np.zeros((), s.dtype), s.shape), shapes)
  return model, jax.tree.map(jax.numpy.asarray, released.load_released(template, str(folder)))


def reloc3r(path: str | Path, head: str = 'reloc3r', **overrides: Any) -> tuple[nn.Module, dict]:
  """Reloc3r from ``Reloc3r-{224,512}.pth`` or ``model.safetensors``; head reloc3r | reloc3rx."""
  return reloc3r_weights.load_reloc3r(path, head=head, **overrides)


# Each flow net and the prefix of its config.model.flow file fields (AF-SfMLearner's names).
FLOW_FILE_PREFIXES = (('optical_flow', 'position'), ('appearance_flow', 'transform'))


def _replace(variables: dict, network: str, loaded: dict) -> dict:
  out = {'params': dict(variables['params']), 'batch_stats': dict(variables['batch_stats'])}
  out['params'][network] = loaded['params']
  if loaded.get('batch_stats'):
    out['batch_stats'][network] = loaded['batch_stats']
  return out


def load_pretrained(variables: dict, model_config: ml_collections.ConfigDict,
                    init_from: str = '') -> dict:
  """Fill ``variables`` from the checkpoint paths of ``config.model``, or from the released
  Endo-FASt3r folder ``init_from`` (``config.init_from``: all four networks, adapters included).

  A path that is not a file, or an empty one without ``model.allow_random_init``, raises a
  ConfigError naming the field (``preflight.checkpoint_problems``): a run without its
  pretrained weights is not an Endo-FASt3r run. With the opt-in, a network whose path is
  empty keeps its random initialisation, with a warning.
  """
  preflight.require(preflight.checkpoint_problems(model_config, init_from))
  if init_from:
    template = jax.tree_util.tree_map(
        lambda x: np.broadcast_to(np.zeros((), x.dtype), x.shape), variables)
    return released.load_released(template, init_from)
  depth_path = model_config.depth.checkpoint
  if depth_path:
    variables = _replace(variables, 'depth', {'params': _load_depth(
        variables['params']['depth'], depth_path)})
  else:
    log.warning('model.depth.checkpoint is empty: the depth network starts from RANDOM weights')
  pose_path = model_config.pose.checkpoint
  if pose_path:
    variables = _replace(variables, 'pose', _load_pose(model_config.pose, pose_path))
  else:
    log.warning('model.pose.checkpoint is empty: the pose network starts from RANDOM weights')
  flow_cfg = model_config.flow
  for network, prefix in FLOW_FILE_PREFIXES:
    encoder_path = flow_cfg[f'{prefix}_encoder_checkpoint']
    decoder_path = flow_cfg[f'{prefix}_checkpoint']
    if encoder_path:  # the decoder's path too: checkpoint_problems refuses one of the two
      template = {'params': variables['params'][network],
                  'batch_stats': variables['batch_stats'][network]}
      template = jax.tree_util.tree_map(np.asarray, template)
      variables = _replace(variables, network, af_sfmlearner.fill_flow_net(
          template, encoder_path, decoder_path, network))
    else:
      log.warning('model.flow.%s_encoder_checkpoint / %s_checkpoint are empty: the %s network '
                  'starts from RANDOM weights', prefix, prefix, network)
  return variables


def overwritten_by_load(model_config: ml_collections.ConfigDict,
                        init_from: str = '') -> Callable[[str], bool]:
  """Whether :func:`load_pretrained` with these fields replaces the variable at a '/'-joined
  path ('params/depth/head/conv3/kernel') whatever its value: every leaf with ``init_from``;
  else the depth network's but its adapters, the whole pose network (Reloc3rX initialises its
  fresh head and adapters itself, ``reloc3r_variables_from_state_dict``), and a flow net's
  params and BatchNorm statistics when its two files are given."""
  if init_from:
    return lambda path: True
  prefixes = []
  if model_config.pose.checkpoint:
    prefixes.append('params/pose/')
  for network, prefix in FLOW_FILE_PREFIXES:
    if model_config.flow[f'{prefix}_encoder_checkpoint']:
      prefixes += [f'params/{network}/', f'batch_stats/{network}/']
  depth = bool(model_config.depth.checkpoint)
  return lambda path: (path.startswith(tuple(prefixes))
                       or (depth and path.startswith('params/depth/') and not _is_adapter(path)))


def _is_adapter(path: str) -> bool:
  """A DoMoRA leaf: the DA V2 files do not hold it, so it keeps its fresh init."""
  return '/adapter/' in path


def _load_depth(template: dict, path: str) -> dict:
  """Depth Anything V2 weights into the depth params; adapter leaves keep their init."""
  flat = traverse_util.flatten_dict(template, sep='/')
  fresh = [k for k in flat if _is_adapter(k)]
  return da_weights.fill_depth_params(jax.tree_util.tree_map(np.asarray, template),
                                      common.read_state_dict(path), path, allow_missing=fresh)


def _load_pose(pose_cfg: ml_collections.ConfigDict, path: str) -> dict:
  """Reloc3r-512 weights into Reloc3rX (fresh axis-angle head and adapters, as the reference)."""
  model = reloc3r_model.pose_model_from_config(pose_cfg)
  return reloc3r_weights.reloc3r_variables_from_state_dict(model, common.read_state_dict(path),
                                                           path)


# ---------------------------------------------------------------- sigmoid-head calibration

CALIBRATION_SCALES = np.linspace(0.25, 4.0, 16)
CALIBRATION_SHIFTS = np.linspace(-6.0, 1.0, 29)


def _median_scaled_log_error(depth: np.ndarray, relative_depth: np.ndarray,
                             valid: np.ndarray) -> float:
  """Mean over images [N, ...] of the mean over ``valid`` pixels of
  |log d − log d_rel − median(log d − log d_rel)|."""
  residual = np.where(valid, np.log(depth) - np.log(relative_depth), np.nan)
  residual = residual.reshape(len(residual), -1)
  return float(np.mean(np.nanmean(np.abs(residual - np.nanmedian(residual, axis=1,
                                                                     keepdims=True)), axis=1)))


def fit_sigmoid_head(logits: np.ndarray, min_depth: float, max_depth: float) -> tuple[float, float]:
  """(a, b) such that the sigmoid head's depth from a·z + b best matches, up to scale, the
  depth 1/z that the relative head reads from the same logits z [N, H, W].

  The relative head is ReLU(z) and Endo-FASt3r's sigmoid(z) on the same conv: with z ≥ 0 the
  sigmoid spans at most a factor 2 of depth, so the adapted model would start from a flattened
  copy of the foundation model's depth (docs/training.md, "The embedded demo"). Grid search
  over ``CALIBRATION_SCALES`` x ``CALIBRATION_SHIFTS``; the error is the median-scaled log-depth
  error on the pixels that the relative head does not read as far away (z > 5 % of the median).
  """
  logits = np.asarray(logits, np.float64)
  valid = logits > 0.05 * np.median(logits, axis=(1, 2), keepdims=True)
  relative_depth = 1.0 / np.maximum(logits, 1e-6)
  best = None
  for a in CALIBRATION_SCALES:
    for b in CALIBRATION_SHIFTS:
      disp = 1.0 / (1.0 + np.exp(-(a * logits + b)))
      _, depth = geometry.disp_to_depth(disp, min_depth, max_depth)
      error = _median_scaled_log_error(depth, relative_depth, valid)
      if best is None or error < best[0]:
        best = (error, float(a), float(b))
  return best[1], best[2]


@functools.partial(jax.jit, static_argnums=0)
def _finest_disparity_chunk(model: model_lib.EndoFASt3r, variables: dict,
                            frames01: jnp.ndarray) -> jnp.ndarray:
  return model.apply(variables, frames01, method=model.disparities)[0][..., 0]


def finest_disparity(model: model_lib.EndoFASt3r, variables: dict,
                     frames01: np.ndarray, chunk: int = 8) -> np.ndarray:
  """The sigmoid head's finest disparity [N, H, W] of frames [N, H, W, 3] in [0, 1], in chunks
  of ``chunk`` frames (one program for both calibrations)."""
  return np.concatenate([np.asarray(_finest_disparity_chunk(model, variables,
                                                            frames01[i:i + chunk]))
                         for i in range(0, len(frames01), chunk)])


def calibrate_depth_head(variables: dict, model: model_lib.EndoFASt3r,
                         frames01: np.ndarray) -> dict:
  """``variables`` with the depth head's last conv mapped to a·z + b (:func:`fit_sigmoid_head`
  on the head's logits over ``frames01`` [N, H, W, 3]); no label is used. A positive a keeps
  the depth order of every pixel."""
  p = np.clip(finest_disparity(model, variables, frames01).astype(np.float64), 1e-7, 1 - 1e-7)
  a, b = fit_sigmoid_head(np.log(p) - np.log1p(-p), model.min_depth, model.max_depth)
  log.info('model.depth.calibrate_head: the sigmoid head reads %.2f z %+.2f of its logits z '
           '(fitted on %d training frames)', a, b, len(frames01))
  conv3 = variables['params']['depth']['head']['conv3']
  conv3 = {'kernel': conv3['kernel'] * a, 'bias': conv3['bias'] * a + b}
  head = {**variables['params']['depth']['head'], 'conv3': conv3}
  depth = {**variables['params']['depth'], 'head': head}
  return {**variables, 'params': {**variables['params'], 'depth': depth}}


# ---------------------------------------------------------------- Reloc3rX head calibration

# Step lengths tried by step_length, as fractions of the target view's median depth.
STEP_GRID = np.geomspace(1e-4, 0.3, 25)
POSE_FIT_STEPS = 300
POSE_FIT_LEARNING_RATE = 2e-3


def pair_directions(tokens: jnp.ndarray, reloc3r_head: dict, grid: tuple[int, int],
                    head_width: int) -> np.ndarray:
  """Unit translations [P, 3] that Reloc3r's own 9-D head reads from the pairs' tokens."""
  head = reloc3r_model.PoseHead('reloc3r', head_width)
  poses = jax.jit(lambda p, x: head.apply({'params': p}, x, grid))(reloc3r_head, tokens)
  t = np.asarray(poses)[:, :3, 3].astype(np.float64)
  return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


def step_length(first01: np.ndarray, second01: np.ndarray, depth: np.ndarray,
                K: np.ndarray, directions: np.ndarray) -> float:
  """The translation length, in the depth's units, that best warps each pair's view 1 into its
  view 2 along ``directions`` [P, 3] with no rotation: the reprojection loss (0.9 MS-SSIM +
  0.1 L1) over ``STEP_GRID`` × the median of ``depth`` [P, H, W], view 2's. No label is used.
  """
  @jax.jit
  def loss(length, first01, second01, depth, K, directions):
    T = geometry.pose_from_axis_angle(jnp.zeros_like(directions), length * directions)
    warped = geometry.warp_by_depth(first01, depth, K, jnp.linalg.inv(K), T)
    return losses.reprojection_loss(warped, second01, jnp.ones_like(second01[..., :1]))

  lengths = STEP_GRID * float(np.median(depth))
  first01, second01, depth, K, directions = (jnp.asarray(x, jnp.float32) for x in (
      first01, second01, depth, K, directions))
  values = [float(loss(np.float32(length), first01, second01, depth, K, directions))
            for length in lengths]
  return float(lengths[int(np.argmin(values))])


def fit_pose_head(head_params: dict, tokens: jnp.ndarray, grid: tuple[int, int],
                  pose_cfg: ml_collections.ConfigDict, target: jnp.ndarray,
                  points: jnp.ndarray) -> tuple[dict, float]:
  """Reloc3rX head params whose poses of ``tokens`` best move ``points`` [Q, 3] (view-2 camera
  coordinates) as the ``target`` poses [P, 4, 4] do; returns (params, the RMS error relative
  to the targets' mean translation at the last step). Adam, full batch."""
  head = reloc3r_model.PoseHead(pose_cfg.head, pose_cfg.head_width,
                                output_scale=float(pose_cfg.head_output_scale))
  def error(params, tokens, target, points):
    scale = jnp.mean(jnp.linalg.norm(target[:, :3, 3], axis=-1))
    pred = head.apply({'params': params}, tokens, grid)
    offset = jnp.einsum('pij,qj->pqi', pred[:, :3, :3] - target[:, :3, :3], points)
    return jnp.mean(jnp.sum((offset + (pred - target)[:, None, :3, 3]) ** 2, -1)) / scale ** 2

  tx = optax.adam(POSE_FIT_LEARNING_RATE)
  step = optim.jitted_update(error, tx)
  params, opt_state = head_params, jax.jit(tx.init)(head_params)
  for _ in range(POSE_FIT_STEPS):
    params, opt_state, value = step(params, opt_state, tokens, target, points)
  return params, float(np.sqrt(value))


def calibrate_pose_head(variables: dict, model: model_lib.EndoFASt3r,
                        pose_cfg: ml_collections.ConfigDict, first01: np.ndarray,
                        second01: np.ndarray, K: np.ndarray) -> dict:
  """``variables`` with the fresh Reloc3rX head fitted to the foundation model's own reading
  of the pairs (``first01``, ``second01``) [P, H, W, 3] in [0, 1], intrinsics ``K`` [P, 3, 3]:
  the translation direction of Reloc3r's 9-D head (from ``pose_cfg.checkpoint``) on the same
  tokens, at the :func:`step_length` of the calibrated depth, and no rotation. No label is
  used. DoMoRA starts at zero, so the tokens are the foundation model's
  (docs/training.md, "The embedded demo")."""
  pairs = len(first01)
  first, second = np.arange(pairs), np.arange(pairs, 2 * pairs)
  tokens = jax.jit(lambda v, x: model.apply(v, x, first, second, method=model.pair_tokens))(
      variables, np.concatenate([first01, second01]).astype(np.float32))
  grid = (pose_cfg.image_height // model.pose.patch_size,
          pose_cfg.image_width // model.pose.patch_size)
  _, foundation = reloc3r(pose_cfg.checkpoint, head='reloc3r', **{
      k: pose_cfg[k] for k in ('enc_width', 'enc_depth', 'enc_heads', 'dec_width', 'dec_depth',
                               'dec_heads', 'head_width')})
  directions = pair_directions(tokens, foundation['params']['head'], grid, pose_cfg.head_width)
  _, depth = geometry.disp_to_depth(finest_disparity(model, variables, second01),
                                    model.min_depth, model.max_depth)
  median_depth = float(np.median(depth))
  length = step_length(first01, second01, depth, K, directions)
  target = np.tile(np.eye(4, dtype=np.float32), (pairs, 1, 1))
  target[:, :3, 3] = length * directions
  # Points at the median depth on a 4 x 5 grid of view 2's pixels.
  height, width = first01.shape[1:3]
  ys, xs = np.meshgrid(np.linspace(0, height - 1, 4), np.linspace(0, width - 1, 5), indexing='ij')
  pixels = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], -1)
  points = (pixels @ np.linalg.inv(np.asarray(K[0], np.float64)).T * median_depth).astype(
      np.float32)
  head, error = fit_pose_head(variables['params']['pose']['head'], tokens, grid, pose_cfg,
                              target, points)
  log.info('model.pose.calibrate_head: the Reloc3rX head reads Reloc3r\'s directions at a step '
           'of %.4g (%.3g of the median depth), RMS error %.3f (%d training pairs)', length,
           length / median_depth, error, pairs)
  pose = {**variables['params']['pose'], 'head': head}
  return {**variables, 'params': {**variables['params'], 'pose': pose}}
