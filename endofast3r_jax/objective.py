"""The two self-supervised objectives of one Endo-FASt3r training step, and inference helpers.

Every batch runs two phases, as the reference's end-to-end trainer does
(``trainer_end_to_end.py``; docs/objective.md):

1. ``flow_phase_loss``: trains only the optical-flow net (BN in training mode) against the
   detached brightness-calibrated target; the appearance-flow net runs in eval mode.
2. ``main_phase_loss``: trains depth, pose and the appearance-flow net (BN in training mode);
   the optical-flow net runs in eval mode and gets no gradient. Call it with the parameters
   after the flow-phase update, as the reference steps optimizer_0 before this phase.

Both are pure functions of ``(params, batch_stats, batch, rng)`` returning ``(loss, aux)`` with
``aux = {'metrics': {name: scalar}, 'batch_stats': new, 'outputs': {small arrays}}``.
Which parameters a phase trains is not decided here: the train step stops the gradient of every
leaf outside the phase's trainable patterns (``config.trainable``, ``training/step.py``).

Notation: target frame 0 = ``frames[:, 0]``; sources f = ``frames[:, 1:]`` (config order 0, −1, 1).
Networks see ``frames_aug``; warping and losses use the raw ``frames``.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from endofast3r_jax import geometry, losses
from endofast3r_jax.models.endofast3r import EndoFASt3r
from endofast3r_jax.models.flow import NUM_SCALES as NUM_FLOW_SCALES
from endofast3r_jax.resize import resize_bilinear

Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class LossOptions:
  """``config.loss``, read and checked once where the task is built: ``LossOptions(**config.loss)``
  (configs/default.py documents each field)."""
  ssim_weight: float
  transform_constraint_weight: float
  transform_smoothness_weight: float
  disparity_smoothness_weight: float
  flow_smoothness_weight: float
  occlusion_threshold: float
  num_scales: int
  flow_align_corners: bool
  pose_input_order: str
  pose_source: str
  ground_truth_translation_scale: float

  def __post_init__(self):
    for field, allowed in (('pose_input_order', ('reference', 'temporal')),
                           ('pose_source', ('network', 'ground_truth'))):
      if getattr(self, field) not in allowed:
        raise ValueError(f'loss.{field} must be one of {allowed}, got {getattr(self, field)!r}')


# ------------------------------------------------------------------------------------ helpers

def _upsample(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
  """F.interpolate(x, [H, W], mode='bilinear', align_corners=True), as the reference upsamples
  every flow, appearance flow and disparity scale."""
  if x.shape[1:3] == tuple(size):
    return x
  return resize_bilinear(x, size, align_corners=True)


def image_pyramid(image: jnp.ndarray, num_scales: int) -> list[jnp.ndarray]:
  """[image at H/2^s for s < num_scales], each from the previous by Lanczos-3 halving.

  The reference's loader resizes successively with PIL LANCZOS; the batch carries only the
  full resolution, and these lower scales only weight the smoothness terms.
  """
  levels = [image]
  for _ in range(1, num_scales):
    prev = levels[-1]
    shape = (prev.shape[0], prev.shape[1] // 2, prev.shape[2] // 2, prev.shape[3])
    levels.append(jax.image.resize(prev, shape, 'lanczos3', antialias=True))
  return levels


def _frames(batch: dict) -> tuple[jnp.ndarray, jnp.ndarray]:
  frames, frames_aug = jnp.asarray(batch['frames']), jnp.asarray(batch['frames_aug'])
  chex.assert_rank(frames, 5)
  chex.assert_equal_shape([frames, frames_aug])
  if frames.shape[1] < 2 or frames.shape[-1] != 3:
    raise ValueError(f"batch['frames'] must be [B, F >= 2, H, W, 3], got {frames.shape}")
  return frames, frames_aug


def _variables(params: Params, batch_stats: Params) -> dict:
  return {'params': params, 'batch_stats': batch_stats}


def _sources(frames: jnp.ndarray) -> jnp.ndarray:
  """[B, F, H, W, C] -> the source frames stacked source-major, [n = F - 1, B, H, W, C]."""
  return jnp.moveaxis(frames[:, 1:], 1, 0)


def _merge(x: jnp.ndarray, axes: int = 2) -> jnp.ndarray:
  """Merge the leading ``axes`` axes into one batch axis."""
  return x.reshape((-1,) + x.shape[axes:])


def _apply_flow_net(model: EndoFASt3r, network: str, params: Params, batch_stats: Params, source,
                    target, train: bool, calls: int) -> tuple[tuple[jnp.ndarray, ...], Params]:
  """``calls`` calls of ``network`` ('optical_flow' | 'appearance_flow') stacked along the batch;
  in training mode each call gets its own BatchNorm statistics and the running averages advance
  once per call, in stacking order."""
  method = lambda m, *args, **kwargs: getattr(m, network)(*args, **kwargs)
  if not train:
    return model.apply(_variables(params, batch_stats), source, target, train=False,
                       calls=calls, method=method), batch_stats
  out, updated = model.apply(_variables(params, batch_stats), source, target, train=True,
                             calls=calls, method=method, mutable=['batch_stats'])
  return out, {**batch_stats, **updated['batch_stats']}


def _register(sources: jnp.ndarray, flows_high: jnp.ndarray, align_corners: bool) -> jnp.ndarray:
  """The raw sources [n, B, H, W, C] warped by full-resolution flows [S, n, B, H, W, 2] in one
  sampling call, [S, n, B, H, W, C]."""
  num_scales = flows_high.shape[0]
  stacked = jnp.broadcast_to(sources, (num_scales,) + sources.shape)
  return geometry.warp_by_flow(_merge(stacked, 3), _merge(flows_high, 3),
                               align_corners=align_corners).reshape(stacked.shape)


def _flow_outputs(model: EndoFASt3r, params: Params, batch_stats: Params, frames, frames_aug, *,
                  train_flow: bool, train_appearance: bool,
                  align_corners: bool) -> tuple[dict, Params]:
  """The flow nets' outputs for every source frame, in the reference's call order per source f
  (forward flow OF(aug_f, aug_0), reverse flow OF(aug_0, aug_f), appearance flow
  AF(registration_0, I_0) with registration_0 the raw I_f warped by the forward flow_0).

  All sources go through each network in one call that stacks the reference's separate calls
  (OF: forward_f, reverse_f for each f in turn; AF: one per f), with per-call BatchNorm, so the
  compiled graph holds each network once. Returns source-major stacks at the nets' native
  scales: 'flow' and 'appearance_flow' (per scale [n, B, h, w, 2 | 3]), 'reverse_flow'
  (scale 0, [n, B, h, w, 2]); :func:`correspondence` turns them into the loss targets.
  """
  size = frames.shape[2:4]
  target, target_aug = frames[:, 0], frames_aug[:, 0]
  sources, sources_aug = _sources(frames), _sources(frames_aug)
  n, batch = sources.shape[:2]
  targets_aug = jnp.broadcast_to(target_aug, sources_aug.shape)
  flows, batch_stats = _apply_flow_net(
      model, 'optical_flow', params, batch_stats,
      _merge(jnp.stack([sources_aug, targets_aug], axis=1), 3),
      _merge(jnp.stack([targets_aug, sources_aug], axis=1), 3), train_flow, calls=2 * n)
  flows = [f.reshape((n, 2, batch) + f.shape[1:]) for f in flows]
  forward = [f[:, 0] for f in flows]
  registration0 = _register(sources, _upsample(_merge(forward[0]), size).reshape(
      (1, n, batch) + size + (2,)), align_corners)[0]
  appearance_flows, batch_stats = _apply_flow_net(
      model, 'appearance_flow', params, batch_stats, _merge(registration0),
      _merge(jnp.broadcast_to(target, sources.shape)), train_appearance, calls=n)
  appearance_flows = [a.reshape((n, batch) + a.shape[1:]) for a in appearance_flows]
  return {'flow': forward, 'reverse_flow': flows[0][:, 1],
          'appearance_flow': appearance_flows}, batch_stats


def correspondence(frames: jnp.ndarray, flow_outputs: dict, options: LossOptions,
                   num_scales: int) -> dict[str, Any]:
  """Registration, occlusion mask and calibrated target of every source frame from the flow
  nets' outputs (:func:`_flow_outputs`), at the first ``num_scales`` scales:

  - registration_s = warp of the raw I_f by flow_s↑ (bilinear, border);
  - mask = splat count of reverse_flow↑ > threshold (scale 0 only, no gradient);
  - refined_s = clip(AF_s↑ · mask + I_0, 0, 1).

  Every scale is first upsampled (bilinear, align_corners=True) to full resolution. Returns
  source-major stacks: 'flow' (per scale [n, B, h, w, 2]), 'mask' [n, B, H, W, 1], and
  'registration', 'transform_high', 'refined' [S, n, B, H, W, 3].
  """
  size = frames.shape[2:4]
  target, sources = frames[:, 0], _sources(frames)
  n, batch = sources.shape[:2]
  forward = list(flow_outputs['flow'][:num_scales])
  flow_high = jnp.stack([_upsample(_merge(f), size) for f in forward])
  registration = _register(sources, flow_high.reshape((num_scales,) + sources.shape[:-1] + (2,)),
                           options.flow_align_corners)
  mask = jax.lax.stop_gradient(geometry.occlusion_mask(
      _upsample(_merge(flow_outputs['reverse_flow']), size), options.occlusion_threshold))
  mask = mask.reshape((n, batch) + mask.shape[1:])
  transform_high = jnp.stack([_upsample(_merge(t), size)
                              for t in flow_outputs['appearance_flow'][:num_scales]])
  transform_high = transform_high.reshape((num_scales, n) + target.shape)
  refined = jnp.clip(transform_high * mask + target, 0.0, 1.0)
  return {'flow': forward, 'registration': registration, 'mask': mask,
          'transform_high': transform_high, 'refined': refined}


def _check_scales(num_scales: int, available: int) -> int:
  if not 1 <= num_scales <= available:
    raise ValueError(f'loss.num_scales = {num_scales}, but the networks give {available} scales')
  return num_scales


def later_sources(pose_input_order: str, frame_ids: Sequence[int],
                   num_sources: int) -> np.ndarray:
  """Static bool [n]: the sources whose pose is predicted target-first and then inverted."""
  if pose_input_order == 'reference':
    return np.zeros(num_sources, bool)
  if len(frame_ids) != num_sources + 1 or frame_ids[0] != 0:
    raise ValueError(f'frame_ids {tuple(frame_ids)} must be (0, sources...) for the batch\'s '
                     f'{num_sources + 1} frames')
  return np.asarray(frame_ids[1:]) > 0


def pose_pairs(num_sources: int, batch_size: int,
                later: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Static (view 1, view 2) indices into the batch's frames merged frame-major
  ([F, B] -> F·B, target first), source-major over the pairs: (f, 0), or (0, f) for the
  ``later`` sources."""
  batch = np.arange(batch_size)
  sources = (np.arange(1, num_sources + 1)[:, None] * batch_size + batch).reshape(-1)
  targets = np.tile(batch, num_sources)
  swap = np.repeat(later, batch_size)
  return np.where(swap, targets, sources), np.where(swap, sources, targets)


def _network_poses(model: EndoFASt3r, variables: dict, frames_aug: jnp.ndarray,
                   rng: jax.Array, later: np.ndarray) -> jnp.ndarray:
  """T_f [n, B, 4, 4] = pose(view1 = f, view2 = 0), or pose(0, f)⁻¹ for the ``later`` sources,
  all sources in one call that encodes each of the B·F frames once."""
  batch_size, num_frames = frames_aug.shape[:2]
  n = num_frames - 1
  first, second = pose_pairs(n, batch_size, later)
  poses = model.apply(variables, _merge(jnp.moveaxis(frames_aug, 1, 0)), first, second,
                      train=True, method=EndoFASt3r.relative_poses, rngs={'dropout': rng})
  poses = poses.reshape(n, batch_size, 4, 4)
  if later.any():
    poses = jnp.where(later[:, None, None, None], geometry.invert_pose(poses), poses)
  return poses


def _ground_truth_poses(batch: dict, num_sources: int, translation_scale: float) -> jnp.ndarray:
  """T_f [n, B, 4, 4] from the batch's ``pose_gt`` [B, 1 + n, 4, 4] (frame 0 first; row f maps
  frame-0 camera points into frame f, the pose network's convention), translation scaled."""
  if 'pose_gt' not in batch:
    raise ValueError("loss.pose_source='ground_truth' needs GT poses of the training frames "
                     "(batch['pose_gt']): only the synthetic and StereoMIS datasets have them")
  poses = jnp.asarray(batch['pose_gt'])
  chex.assert_shape(poses, (None, 1 + num_sources, 4, 4))
  return _sources(poses).at[..., :3, 3].multiply(translation_scale)


def _grouped_reprojection(preds: jnp.ndarray, targets: jnp.ndarray, mask: jnp.ndarray,
                          ssim_weight: float) -> jnp.ndarray:
  """reprojection_loss of every (scale, source) pair of [S, n, B, H, W, C] stacks, [S, n]."""
  num_scales, n = preds.shape[:2]
  masks = jnp.broadcast_to(mask, (num_scales,) + mask.shape)
  return losses.reprojection_losses(_merge(preds), _merge(targets), _merge(masks),
                                    ssim_weight).reshape(num_scales, n)


# ------------------------------------------------------------------------------------ phase 1

def flow_phase_objective(frames: jnp.ndarray, flow_outputs: dict,
                         options: LossOptions) -> tuple[jnp.ndarray, dict, dict]:
  """``compute_losses_0`` on the flow nets' outputs (:func:`_flow_outputs`): mean over scales s
  of

  Σ_f ⟨reproj(registration_{f,s}, sg(refined_{f,s}))⟩_M / n
    + w_flow · Σ_f smooth(flow_{f,s}, I_0 at scale s) / n / 2^s.

  Returns (loss, metrics, small outputs).
  """
  num_scales = _check_scales(options.num_scales, min(len(flow_outputs['flow']),
                                                     len(flow_outputs['appearance_flow'])))
  corr = correspondence(frames, flow_outputs, options, num_scales)
  colors = image_pyramid(frames[:, 0], num_scales)
  n = corr['mask'].shape[0]
  reprojection = _grouped_reprojection(corr['registration'],
                                       jax.lax.stop_gradient(corr['refined']), corr['mask'],
                                       options.ssim_weight)
  metrics, total = {}, 0.0
  rep_sum, smooth_sum = 0.0, 0.0
  for s in range(num_scales):
    rep = reprojection[s].sum() / n
    smooth = sum(losses.flow_smoothness(flow, colors[s]) for flow in corr['flow'][s]) / n
    loss_s = rep + options.flow_smoothness_weight * smooth / 2**s
    metrics[f'loss/scale_{s}'] = loss_s
    rep_sum, smooth_sum, total = rep_sum + rep, smooth_sum + smooth, total + loss_s
  total = total / num_scales
  metrics.update({
      'loss': total,
      'reprojection': rep_sum / num_scales,
      'flow_smoothness': smooth_sum / num_scales,
      'visible_fraction': corr['mask'].mean(),
  })
  outputs = {'flow0': corr['flow'][0][0], 'registration0': corr['registration'][0, 0],
             'mask': corr['mask'][0]}
  return total, metrics, outputs


def flow_phase_loss(params: Params, batch_stats: Params, batch: dict, rng: jax.Array, *,
                    model: EndoFASt3r,
                    options: LossOptions) -> tuple[jnp.ndarray, dict]:
  """The optical-flow step: the flow nets (optical flow in training mode, the only one
  trained; appearance flow in eval mode) and :func:`flow_phase_objective`."""
  del rng  # the flow nets have no dropout
  frames, frames_aug = _frames(batch)
  _check_scales(options.num_scales, NUM_FLOW_SCALES)
  flow_outputs, new_stats = _flow_outputs(model, params, batch_stats, frames, frames_aug,
                                          train_flow=True, train_appearance=False,
                                          align_corners=options.flow_align_corners)
  total, metrics, outputs = flow_phase_objective(frames, flow_outputs, options)
  return total, {'metrics': metrics, 'batch_stats': new_stats, 'outputs': outputs}


# ------------------------------------------------------------------------------------ phase 2

def main_phase_objective(frames: jnp.ndarray, K: jnp.ndarray, K_inv: jnp.ndarray,
                         disparities: Sequence[jnp.ndarray], poses: jnp.ndarray,
                         flow_outputs: dict, options: LossOptions, *,
                         depth_range: tuple[float, float]) -> tuple[jnp.ndarray, dict, dict]:
  """``generate_images_pred`` + ``compute_losses`` on the networks' outputs: mean over scales s
  of

  Σ_f ⟨reproj(warp_f,s, refined_{f,s})⟩_M / n + w_ax Σ_f ⟨|refined_{f,s} − sg(reg_{f,0})|⟩_M / n
    + w_rs Σ_f smooth_bright(AF_{f,s}↑, I_0, sg(reg_{f,s}), M) / n
    + w_ds · smooth(disp_s / mean(disp_s), I_0 at scale s) / 2^s,

  where warp_f,s samples the raw I_f (bilinear, border, align_corners=True) at the projection
  of disp_s↑ (full resolution, ``disp_to_depth`` over ``depth_range``) through K, K⁻¹ and
  T_f = ``poses`` [n, B, 4, 4] (target-camera points into source f). ``disparities``: per scale
  [B, h, w, 1]; ``flow_outputs`` as in :func:`_flow_outputs`. Returns (loss, metrics, small
  outputs).
  """
  size = frames.shape[2:4]
  num_scales = _check_scales(options.num_scales, min(
      len(disparities), len(flow_outputs['flow']), len(flow_outputs['appearance_flow'])))
  sources = _sources(frames)
  n, batch_size = sources.shape[:2]
  chex.assert_shape(poses, (n, batch_size, 4, 4))
  corr = correspondence(frames, flow_outputs, options, num_scales)
  colors = image_pyramid(frames[:, 0], num_scales)
  depths = jnp.stack([geometry.disp_to_depth(_upsample(disparities[s], size), *depth_range)[1]
                      for s in range(num_scales)])
  every = (num_scales, n, batch_size)
  warped = geometry.warp_by_depth(
      _merge(jnp.broadcast_to(sources, every + sources.shape[2:]), 3),
      _merge(jnp.broadcast_to(depths[:, None], every + depths.shape[2:]), 3),
      jnp.tile(K, (num_scales * n, 1, 1)), jnp.tile(K_inv, (num_scales * n, 1, 1)),
      _merge(jnp.broadcast_to(poses, every + (4, 4)), 3)).reshape(every + sources.shape[2:])
  reprojection = _grouped_reprojection(warped, corr['refined'], corr['mask'],
                                       options.ssim_weight)
  terms = {'reprojection': 0.0, 'transform_constraint': 0.0, 'transform_smoothness': 0.0,
           'disparity_smoothness': 0.0}
  metrics, total = {}, 0.0
  registration = jax.lax.stop_gradient(corr['registration'])
  for s in range(num_scales):
    rep = reprojection[s].sum()
    ax = rs = 0.0
    for i in range(n):
      mask = corr['mask'][i]
      ax += losses.transform_constraint(corr['refined'][s, i], registration[0, i], mask)
      rs += losses.transform_smoothness(corr['transform_high'][s, i], frames[:, 0],
                                        registration[s, i], mask)
    smooth = losses.disparity_smoothness(disparities[s], colors[s])
    loss_s = (rep / n + options.transform_constraint_weight * ax / n
              + options.transform_smoothness_weight * rs / n
              + options.disparity_smoothness_weight * smooth / 2**s)
    metrics[f'loss/scale_{s}'] = loss_s
    for name, value in zip(terms, (rep / n, ax / n, rs / n, smooth)):
      terms[name] = terms[name] + value
    total = total + loss_s
  total = total / num_scales
  metrics.update({name: value / num_scales for name, value in terms.items()})
  metrics.update({
      'loss': total,
      'visible_fraction': corr['mask'].mean(),
      'translation_norm': jnp.linalg.norm(poses[..., :3, 3], axis=-1).mean(),
  })
  outputs = {'disp0': disparities[0], 'depth0': depths[0], 'warped0': warped[0, 0],
             'refined0': corr['refined'][0, 0], 'mask': corr['mask'][0],
             'poses': jnp.moveaxis(poses, 0, 1)}
  return total, metrics, outputs


def main_phase_loss(params: Params, batch_stats: Params, batch: dict, rng: jax.Array, *,
                    model: EndoFASt3r, options: LossOptions,
                    frame_ids: Sequence[int] = (0, -1, 1)) -> tuple[jnp.ndarray, dict]:
  """The depth / pose / appearance-flow step (``process_batch``): the networks (depth, pose and
  appearance flow trained, optical flow in eval mode) and :func:`main_phase_objective`.

  T_f = pose(view1 = f, view2 = 0), used directly as cam_T_cam for both sources (no inversion
  for f = −1). The pose network sees all sources in one call that encodes each distinct frame
  once (it has no batch statistics and its encoder acts on each image alone, so this equals
  one call per source; with MoRA dropout the target's encoder pass, and so its dropout mask,
  is shared by its pairs).

  ``options.pose_input_order = 'temporal'`` is Monodepth2's convention instead: the earlier
  frame is always view 1, T_f = pose(f, 0) for f < 0 and pose(0, f)⁻¹ for f > 0, so that one
  forward motion has one sign (``frame_ids``: the batch's frame order, config.data.frame_ids).
  ``options.pose_source = 'ground_truth'`` takes T_f from ``batch['pose_gt']`` instead of the
  network (an oracle ablation; the pose network then gets no gradient).
  """
  frames, frames_aug = _frames(batch)
  K, K_inv = jnp.asarray(batch['K']), jnp.asarray(batch['K_inv'])
  chex.assert_shape([K, K_inv], (frames.shape[0], 3, 3))
  depth_rng, pose_rng = jax.random.split(rng)
  variables = _variables(params, batch_stats)
  disps = model.apply(variables, frames_aug[:, 0], train=True, method=EndoFASt3r.disparities,
                      rngs={'dropout': depth_rng})
  _check_scales(options.num_scales, len(disps))
  n = frames.shape[1] - 1
  if options.pose_source == 'ground_truth':
    poses = _ground_truth_poses(batch, n, options.ground_truth_translation_scale)
  else:
    poses = _network_poses(model, variables, frames_aug, pose_rng,
                           later_sources(options.pose_input_order, frame_ids, n))
  flow_outputs, new_stats = _flow_outputs(model, params, batch_stats, frames, frames_aug,
                                          train_flow=False, train_appearance=True,
                                          align_corners=options.flow_align_corners)
  total, metrics, outputs = main_phase_objective(
      frames, K, K_inv, disps, poses, flow_outputs, options,
      depth_range=(model.min_depth, model.max_depth))
  return total, {'metrics': metrics, 'batch_stats': new_stats, 'outputs': outputs}


# ------------------------------------------------------------------------------------ inference

def predict_depth(variables: dict, images01: jnp.ndarray, *, model: EndoFASt3r) -> jnp.ndarray:
  """Finest sigmoid disparity disp0 [B, H, W, 1] of frames [B, H, W, 3] in [0, 1] (eval mode);
  ``geometry.disp_to_depth(disp0, model.min_depth, model.max_depth)`` gives depth."""
  return model.apply(variables, images01, train=False, method=EndoFASt3r.disparities)[0]


def predict_pose(variables: dict, frame_a01: jnp.ndarray, frame_b01: jnp.ndarray, *,
                 model: EndoFASt3r) -> jnp.ndarray:
  """T [B, 4, 4] = pose(view1 = a, view2 = b): maps frame-b camera points into frame a.

  The evaluation convention is a = frame t, b = frame t+1, accumulated as c ← c · T.
  """
  return model.apply(variables, frame_a01, frame_b01, train=False,
                     method=EndoFASt3r.relative_pose)
