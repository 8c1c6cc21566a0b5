"""Predictors for the protocols: a trained Endo-FASt3r checkpoint, or the zero-shot foundation
models of Table 1 (Depth Anything V2 with its relative head, Reloc3r with its 9-D head).

Every predictor takes host float32 images in [0, 1] at the dataset's network size and returns
host numpy arrays; the jitted model calls are compiled once per input shape.
"""

from __future__ import annotations

import copy
import functools
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from endofast3r_jax import adapters
from endofast3r_jax import objective
from endofast3r_jax import pretrained
from endofast3r_jax.evaluation import depth_metrics
from endofast3r_jax.evaluation.protocols import Predictor
from endofast3r_jax.models import depth_anything
from endofast3r_jax.models import endofast3r
from endofast3r_jax.models import reloc3r
from endofast3r_jax.training import checkpoint as ckpt
from endofast3r_jax.training import partition

# Floor of a relative (ReLU) disparity before inversion, so that background zeros give a
# finite (then clipped) depth instead of a division by zero.
_MIN_RELATIVE_DISP = 1e-8


def _block(x: Any) -> np.ndarray:
  return np.asarray(jax.block_until_ready(x))


def adapter_free_config(config):
  """A copy of ``config`` whose depth and pose networks have no adapters (merged weights)."""
  config = copy.deepcopy(config)
  with config.unlocked():
    config.model.depth.adapter.kind = 'none'
    config.model.pose.adapter_encoder.kind = 'none'
    config.model.pose.adapter_decoder.kind = 'none'
  return config


def merge_variables(variables: dict[str, Any], config) -> dict[str, Any]:
  """Folds every adapter of the depth and pose networks into its frozen kernel."""
  def merge(tree, cfg):
    return adapters.merge_adapters(tree, mora_type=cfg.mora_type, lora_alpha=cfg.lora_alpha)

  params = dict(variables['params'])
  params['depth'] = merge(params['depth'], config.model.depth.adapter)
  pose_cfg = config.model.pose
  params['pose'] = {
      k: merge(v, pose_cfg.adapter_decoder if k.startswith('dec_blocks') else
               pose_cfg.adapter_encoder) for k, v in params['pose'].items()}
  return {**variables, 'params': params}


def load_trained(config, checkpoint: str, step: int | str | None = None, *,
                 merge_adapters: bool = False) -> tuple[Any, dict[str, Any], Any]:
  """(model, variables, config actually built) of a run's params-only checkpoint item."""
  variables = ckpt.restore_params(checkpoint, step)
  if merge_adapters:
    variables = merge_variables(variables, config)
    config = adapter_free_config(config)
  return endofast3r.build_model(config), variables, config


def load_released(config, folder: str, *,
                  merge_adapters: bool = False) -> tuple[Any, dict[str, Any], Any]:
  """(model, variables, config actually built) of the released Endo-FASt3r folder."""
  model, variables = pretrained.endofast3r(folder, config)
  if merge_adapters:
    variables = merge_variables(variables, config)
    config = adapter_free_config(config)
    model = endofast3r.build_model(config)
  return model, variables, config


def trained(config, model, variables: dict[str, Any], name: str = 'Endo-FASt3r') -> Predictor:
  """Depth (disp0 -> scaled disparity) and pose (view1 = frame a, view2 = frame b) of a run."""
  depth_jit = jax.jit(functools.partial(objective.predict_depth, model=model))
  pose_jit = jax.jit(functools.partial(objective.predict_pose, model=model))
  min_depth, max_depth = config.model.depth.min_depth, config.model.depth.max_depth

  def depth(images: np.ndarray) -> np.ndarray:
    disp = _block(depth_jit(variables, jnp.asarray(images, jnp.float32)))
    disp = disp[..., 0] if disp.ndim == 4 else disp
    return depth_metrics.disp_to_scaled_disp(disp, min_depth, max_depth)

  def pose(frame_a: np.ndarray, frame_b: np.ndarray) -> np.ndarray:
    return _block(pose_jit(variables, jnp.asarray(frame_a, jnp.float32),
                           jnp.asarray(frame_b, jnp.float32)))

  return Predictor(name, depth, pose)


DEPTH_SIZE_FIELDS = ('width', 'depth', 'num_heads', 'features', 'out_channels', 'out_indices')


def zero_shot_dav2(path: str, config) -> Predictor:
  """Depth Anything V2 (relative head) with its own preprocessing, no training (Table 1).

  The network's sizes are ``config.model.depth``'s overrides (with its ``variant``; with none,
  the variant comes from the checkpoint). Each frame is resized keep-aspect to
  ``config.eval.zero_shot_depth_input_size`` (multiple of 14, cubic; 518 for the official
  models) and ImageNet normalised, as the original repository's ``infer_image``; the relative
  disparity is then median-scaled by the protocol like any other.
  """
  depth_cfg = config.model.depth
  sizes = {k: depth_cfg[k] for k in DEPTH_SIZE_FIELDS if depth_cfg[k] is not None}
  variant = depth_cfg.variant if sizes else None
  model, variables = pretrained.depth_anything_v2(path, head='relative', variant=variant, **sizes)
  apply = jax.jit(functools.partial(model.apply, train=False))
  input_size = int(config.eval.zero_shot_depth_input_size)

  def depth(images: np.ndarray) -> np.ndarray:
    x = np.concatenate([depth_anything.preprocess_for_depth_anything(im, input_size)
                        for im in images])
    disp = _block(apply(variables, jnp.asarray(x)))
    return np.maximum(disp, _MIN_RELATIVE_DISP).astype(np.float32)

  return Predictor('Zero-shot DA V2', depth=depth)


POSE_SIZE_FIELDS = ('enc_width', 'enc_depth', 'enc_heads', 'dec_width', 'dec_depth', 'dec_heads',
                    'mlp_ratio', 'head_width')


def zero_shot_reloc3r(path: str, config) -> Predictor:
  """Reloc3r (9-D / SVD head) with its own PIL preprocessing, no training (Table 1).

  The network's sizes are ``config.model.pose``'s (Reloc3r-512's in the default config); the
  frames are resized to a long side of ``config.eval.zero_shot_pose_width`` (512) and
  centre-cropped to multiples of 16, as Reloc3r's ``load_images``.
  """
  sizes = {k: config.model.pose[k] for k in POSE_SIZE_FIELDS}
  model, variables = pretrained.reloc3r(path, head='reloc3r', **sizes)
  apply = jax.jit(functools.partial(model.apply, train=False))
  size = int(config.eval.zero_shot_pose_width)

  def prep(images: np.ndarray) -> jnp.ndarray:
    return jnp.asarray(np.stack([reloc3r.preprocess_reloc3r_image(im, size) for im in images]))

  def pose(frame_a: np.ndarray, frame_b: np.ndarray) -> np.ndarray:
    return _block(apply(variables, prep(frame_a), prep(frame_b))['pose'])

  return Predictor('Zero-shot Reloc3r', pose=pose)


def latency_ms(fn: Callable[..., Any], *args: Any, repeats: int = 10) -> float:
  """Median wall time of ``fn(*args)`` in ms, after one compiling / warm-up call."""
  fn(*args)
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn(*args)
    times.append(time.perf_counter() - start)
  return 1e3 * float(np.median(times))


def depth_parameter_counts(variables: dict[str, Any], config) -> tuple[float, float]:
  """(total, trainable) parameters of the depth network in millions (Table 1's Total / Train)."""
  depth = {'depth': variables['params']['depth']}
  mask = partition.trainable_mask(depth, config.trainable.depth)
  return partition.count(depth) / 1e6, partition.count(depth, mask) / 1e6
