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
import logging
from pathlib import Path
from typing import Any

import flax.linen as nn
from flax import traverse_util
import jax
import ml_collections
import numpy as np

from endofast3r_jax import geometry
from endofast3r_jax import preflight
from endofast3r_jax.models import endofast3r as model_lib
from endofast3r_jax.models import reloc3r as reloc3r_model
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


def calibrate_depth_head(variables: dict, model: model_lib.EndoFASt3r,
                         frames01: np.ndarray) -> dict:
  """``variables`` with the depth head's last conv mapped to a·z + b (:func:`fit_sigmoid_head`
  on the head's logits over ``frames01`` [N, H, W, 3]); no label is used. A positive a keeps
  the depth order of every pixel."""
  disparity = jax.jit(lambda v, x: model.apply(v, x, method=model.disparities)[0])
  p = np.concatenate([np.asarray(disparity(variables, frames01[i:i + 8]))[..., 0]
                      for i in range(0, len(frames01), 8)]).astype(np.float64)
  p = np.clip(p, 1e-7, 1 - 1e-7)
  a, b = fit_sigmoid_head(np.log(p) - np.log1p(-p), model.min_depth, model.max_depth)
  log.info('model.depth.calibrate_head: the sigmoid head reads %.2f z %+.2f of its logits z '
           '(fitted on %d training frames)', a, b, len(frames01))
  conv3 = variables['params']['depth']['head']['conv3']
  conv3 = {'kernel': conv3['kernel'] * a, 'bias': conv3['bias'] * a + b}
  head = {**variables['params']['depth']['head'], 'conv3': conv3}
  depth = {**variables['params']['depth'], 'head': head}
  return {**variables, 'params': {**variables['params'], 'depth': depth}}
