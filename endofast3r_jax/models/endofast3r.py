"""Endo-FASt3r: the four networks of one training step under one parameter tree.

``{'depth', 'pose', 'optical_flow', 'appearance_flow'}``:
- ``depth``: Depth Anything V2 with DoMoRA adapters and the multi-scale sigmoid head;
- ``pose``: Reloc3rX, fed with the Reloc3r preprocessing of the [0, 1] frames;
- ``optical_flow``: AF-SfMLearner's position net (ResNet-18 pair encoder + PositionDecoder);
- ``appearance_flow``: AF-SfMLearner's transform net (ResNet-18 pair encoder + TransformDecoder).

The objective (``objective.py``) applies the networks one at a time (``apply``'s ``method``),
with the train/eval mode the reference gives each phase.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from endofast3r_jax.models import depth_anything, reloc3r
from endofast3r_jax.models.flow import FlowNet, flow_net_from_config

NETWORKS = ('depth', 'pose', 'optical_flow', 'appearance_flow')


class EndoFASt3r(nn.Module):
  """Depth, pose, optical-flow and appearance-flow networks (see the module docstring).

  ``depth(images, train)`` must return 4 disparities (scale s: [B, H/2^s, W/2^s, 1] in (0, 1));
  ``pose.pair_poses(views, first, second, train)`` a dict with 'pose' [P, 4, 4] mapping the
  camera points of views[second[p]] into views[first[p]] (:meth:`reloc3r.Reloc3r.pair_poses`);
  ``pose_preprocess`` maps [0, 1] frames to the pose network's input;
  ``min_depth``/``max_depth`` are ``disp_to_depth``'s range.
  """
  depth: nn.Module
  pose: nn.Module
  optical_flow: FlowNet
  appearance_flow: FlowNet
  pose_preprocess: Any = None
  min_depth: float = 0.1
  max_depth: float = 150.0
  depth_input_normalization: str = 'none'

  def disparities(self, images01: jnp.ndarray, train: bool = False) -> tuple[jnp.ndarray, ...]:
    """Target frame [B, H, W, 3] in [0, 1] -> 4 sigmoid disparities, finest first.

    ``depth_input_normalization``: 'none' feeds the [0, 1] frame as the reference does;
    'imagenet' applies Depth Anything V2's own input normalisation first (docs/depth.md).
    """
    if self.depth_input_normalization == 'imagenet':
      images01 = depth_anything.imagenet_normalize(images01)
    elif self.depth_input_normalization != 'none':
      raise ValueError(f'model.depth.input_normalization must be none or imagenet, got '
                       f'{self.depth_input_normalization!r}')
    return tuple(self.depth(images01, train=train))

  def relative_poses(self, frames01: jnp.ndarray, first: Sequence[int], second: Sequence[int],
                     train: bool = False) -> jnp.ndarray:
    """[P, 4, 4]: pair p's transform from frames01[second[p]]'s camera coordinates into
    frames01[first[p]]'s, for distinct frames [M, H, W, 3] in [0, 1] and static pair indices;
    each frame is preprocessed and encoded once."""
    return self.pose.pair_poses(self._pose_input(frames01), first, second, train=train)['pose']

  def pair_tokens(self, frames01: jnp.ndarray, first: Sequence[int],
                  second: Sequence[int]) -> jnp.ndarray:
    """View 2's last decoder tokens [P, N, dec_width] of the pairs of :meth:`relative_poses`:
    what the pose head reads."""
    return self.pose.pair_poses(self._pose_input(frames01), first, second,
                                tokens=True)['tokens'][1]

  def _pose_input(self, frames01: jnp.ndarray) -> jnp.ndarray:
    return (self.pose_preprocess or (lambda x: 2.0 * x - 1.0))(frames01)

  def relative_pose(self, view1_01: jnp.ndarray, view2_01: jnp.ndarray,
                    train: bool = False) -> jnp.ndarray:
    """[B, 4, 4] transform from view-2 camera coordinates into view-1 camera coordinates."""
    batch = view1_01.shape[0]
    return self.relative_poses(jnp.concatenate([view1_01, view2_01], axis=0), range(batch),
                               range(batch, 2 * batch), train)

  def __call__(self, frames: jnp.ndarray, train: bool = False) -> dict[str, Any]:
    """All four networks on frames [B, F, H, W, 3] (frame 0 the target, 1 a source): used to
    initialise the variables and as a smoke test."""
    target, source = frames[:, 0], frames[:, 1]
    return {
        'disp': self.disparities(target, train),
        'pose': self.relative_pose(source, target, train),
        'optical_flow': self.optical_flow(source, target, train=train),
        'appearance_flow': self.appearance_flow(source, target, train=train),
    }


def build_model(config: ml_collections.ConfigDict) -> EndoFASt3r:
  """The full model of a run config (``config.model``, ``config.precision``)."""
  dtype = jnp.dtype(config.precision.backbone_dtype)
  memory = {'remat': bool(config.precision.remat),
            'gradient_fence': bool(config.precision.gradient_fence),
            'loop_blocks': bool(config.precision.loop_blocks)}
  pose_cfg = config.model.pose
  width = int(pose_cfg.image_width)
  return EndoFASt3r(
      depth=depth_anything.depth_model_from_config(config.model.depth, dtype=dtype, **memory),
      pose=reloc3r.pose_model_from_config(pose_cfg, dtype=dtype, **memory),
      optical_flow=flow_net_from_config(config.model.flow, 'optical_flow'),
      appearance_flow=flow_net_from_config(config.model.flow, 'appearance_flow'),
      pose_preprocess=functools.partial(reloc3r.preprocess_for_reloc3r, target_width=width),
      min_depth=float(config.model.depth.min_depth),
      max_depth=float(config.model.depth.max_depth),
      depth_input_normalization=config.model.depth.input_normalization,
  )


def init_variables(model: EndoFASt3r, rng: jax.Array,
                   config: ml_collections.ConfigDict) -> dict[str, dict]:
  """Random variables ``{'params': {4 networks}, 'batch_stats': {flow nets}}`` (jit-compiled)."""
  shape = (1, 2, int(config.data.height), int(config.data.width), 3)
  frames = jnp.zeros(shape, jnp.float32)
  variables = jax.jit(lambda key: model.init(key, frames))(rng)
  return {'params': dict(variables['params']), 'batch_stats': dict(variables.get('batch_stats', {}))}
