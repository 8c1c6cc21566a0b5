"""The two self-supervised objectives of one Endo-FASt3r training step, and inference helpers.

Every batch runs two phases, as the reference's end-to-end trainer does
(``trainer_end_to_end.py``; ``endofast3r_reference.md`` §5.2–5.3, ``protocols.md`` §1.2–1.4):

1. ``flow_phase_loss``: trains only the optical-flow net (BN in training mode) against the
   detached brightness-calibrated target; the appearance-flow net runs in eval mode.
2. ``main_phase_loss``: trains depth, pose and the appearance-flow net (BN in training mode);
   the optical-flow net runs in eval mode and gets no gradient. Call it with the parameters
   after the flow-phase update, as the reference steps optimizer_0 before this phase.

Both are pure functions of ``(params, batch_stats, batch, rng)`` returning ``(loss, aux)`` with
``aux = {'metrics': {name: scalar}, 'batch_stats': new, 'outputs': {small arrays}}``.
Parameters of networks that a phase does not train go through ``stop_gradient``, so their
gradients are exactly zero and XLA drops their backward pass.

Notation: target frame 0 = ``frames[:, 0]``; sources f = ``frames[:, 1:]`` (config order 0, −1, 1).
Networks see ``frames_aug``; warping and losses use the raw ``frames``.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import ml_collections

from endofast3r_jax import geometry, losses
from endofast3r_jax.models.endofast3r import EndoFASt3r
from endofast3r_jax.resize import resize_bilinear

Params = dict[str, Any]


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


def _freeze_except(params: Params, trained: tuple[str, ...]) -> Params:
  return {k: (v if k in trained else jax.lax.stop_gradient(v)) for k, v in params.items()}


def _apply_flow_net(model: EndoFASt3r, params: Params, batch_stats: Params, method, source,
                    target, train: bool) -> tuple[tuple[jnp.ndarray, ...], Params]:
  """One flow-net call; in training mode its BatchNorm statistics advance (torch momentum)."""
  if not train:
    return model.apply(_variables(params, batch_stats), source, target, train=False,
                       method=method), batch_stats
  out, updated = model.apply(_variables(params, batch_stats), source, target, train=True,
                             method=method, mutable=['batch_stats'])
  return out, {**batch_stats, **updated['batch_stats']}


def _correspondence(model: EndoFASt3r, params: Params, batch_stats: Params, frames, frames_aug,
                    *, train_flow: bool, train_appearance: bool, loss_cfg) -> tuple[list, Params]:
  """Flow, registration, occlusion mask and calibrated target for every source frame.

  Per source f, in the reference's call order (forward flow, reverse flow, appearance flow):
  - flow_s = OF(aug_f, aug_0), upsampled; registration_s = warp of the raw I_f by flow_s↑;
  - mask = splat count of OF(aug_0, aug_f)_0↑ > threshold (scale 0 only, no gradient);
  - AF_s = AF(registration_0, I_0); refined_s = clip(AF_s↑ · mask + I_0, 0, 1).
  """
  size = frames.shape[2:4]
  target, target_aug = frames[:, 0], frames_aug[:, 0]
  align = bool(loss_cfg.flow_align_corners)
  per_source = []
  for f in range(1, frames.shape[1]):
    source, source_aug = frames[:, f], frames_aug[:, f]
    flows, batch_stats = _apply_flow_net(model, params, batch_stats, EndoFASt3r.flow,
                                         source_aug, target_aug, train_flow)
    reverse, batch_stats = _apply_flow_net(model, params, batch_stats, EndoFASt3r.flow,
                                           target_aug, source_aug, train_flow)
    registration = [geometry.warp_by_flow(source, _upsample(flow, size), align_corners=align)
                    for flow in flows]
    mask = jax.lax.stop_gradient(geometry.occlusion_mask(_upsample(reverse[0], size),
                                                         loss_cfg.occlusion_threshold))
    transforms, batch_stats = _apply_flow_net(model, params, batch_stats, EndoFASt3r.appearance,
                                              registration[0], target, train_appearance)
    transforms_high = [_upsample(t, size) for t in transforms]
    refined = [jnp.clip(t * mask + target, 0.0, 1.0) for t in transforms_high]
    per_source.append({'flow': flows, 'registration': registration, 'mask': mask,
                       'transform_high': transforms_high, 'refined': refined})
  return per_source, batch_stats


def _check_scales(loss_cfg, available: int) -> int:
  num_scales = int(loss_cfg.num_scales)
  if not 1 <= num_scales <= available:
    raise ValueError(f'loss.num_scales = {num_scales}, but the networks give {available} scales')
  return num_scales


# ------------------------------------------------------------------------------------ phase 1

def flow_phase_loss(params: Params, batch_stats: Params, batch: dict, rng: jax.Array, *,
                    model: EndoFASt3r,
                    loss_cfg: ml_collections.ConfigDict) -> tuple[jnp.ndarray, dict]:
  """The optical-flow step (``compute_losses_0``): mean over scales s of

  Σ_f ⟨reproj(registration_{f,s}, sg(refined_{f,s}))⟩_M / n
    + w_flow · Σ_f smooth(flow_{f,s}, I_0 at scale s) / n / 2^s.
  """
  del rng  # the flow nets have no dropout
  frames, frames_aug = _frames(batch)
  params = _freeze_except(params, ('optical_flow',))
  per_source, new_stats = _correspondence(model, params, batch_stats, frames, frames_aug,
                                          train_flow=True, train_appearance=False,
                                          loss_cfg=loss_cfg)
  num_scales = _check_scales(loss_cfg, len(per_source[0]['flow']))
  colors = image_pyramid(frames[:, 0], num_scales)
  n = len(per_source)
  metrics, total = {}, 0.0
  rep_sum, smooth_sum = 0.0, 0.0
  reprojection = losses.reprojection_losses(
      [src['registration'][s] for s in range(num_scales) for src in per_source],
      [jax.lax.stop_gradient(src['refined'][s]) for s in range(num_scales) for src in per_source],
      [src['mask'] for _ in range(num_scales) for src in per_source],
      loss_cfg.ssim_weight).reshape(num_scales, n)
  for s in range(num_scales):
    rep = reprojection[s].sum() / n
    smooth = sum(losses.flow_smoothness(src['flow'][s], colors[s]) for src in per_source) / n
    loss_s = rep + loss_cfg.flow_smoothness_weight * smooth / 2**s
    metrics[f'loss/scale_{s}'] = loss_s
    rep_sum, smooth_sum, total = rep_sum + rep, smooth_sum + smooth, total + loss_s
  total = total / num_scales
  metrics.update({
      'loss': total,
      'reprojection': rep_sum / num_scales,
      'flow_smoothness': smooth_sum / num_scales,
      'visible_fraction': sum(src['mask'].mean() for src in per_source) / n,
  })
  first = per_source[0]
  outputs = {'flow0': first['flow'][0], 'registration0': first['registration'][0],
             'mask': first['mask']}
  return total, {'metrics': metrics, 'batch_stats': new_stats, 'outputs': outputs}


# ------------------------------------------------------------------------------------ phase 2

def main_phase_loss(params: Params, batch_stats: Params, batch: dict, rng: jax.Array, *,
                    model: EndoFASt3r,
                    loss_cfg: ml_collections.ConfigDict) -> tuple[jnp.ndarray, dict]:
  """The depth / pose / appearance-flow step (``compute_losses``): mean over scales s of

  Σ_f ⟨reproj(warp_f,s, refined_{f,s})⟩_M / n + w_ax Σ_f ⟨|refined_{f,s} − sg(reg_{f,0})|⟩_M / n
    + w_rs Σ_f smooth_bright(AF_{f,s}↑, I_0, sg(reg_{f,s}), M) / n
    + w_ds · smooth(disp_s / mean(disp_s), I_0 at scale s) / 2^s,

  where warp_f,s samples the raw I_f (bilinear, border, align_corners=True) at the projection
  of disp_s↑ (full resolution) through K, K⁻¹ and T_f = pose(view1 = f, view2 = 0), used
  directly as cam_T_cam for both sources (no inversion for f = −1).
  """
  frames, frames_aug = _frames(batch)
  K, K_inv = jnp.asarray(batch['K']), jnp.asarray(batch['K_inv'])
  chex.assert_shape([K, K_inv], (frames.shape[0], 3, 3))
  size = frames.shape[2:4]
  params = _freeze_except(params, ('depth', 'pose', 'appearance_flow'))
  depth_rng, pose_rng = jax.random.split(rng)
  variables = _variables(params, batch_stats)
  disps = model.apply(variables, frames_aug[:, 0], train=True, method=EndoFASt3r.disparities,
                      rngs={'dropout': depth_rng})
  poses = [model.apply(variables, frames_aug[:, f], frames_aug[:, 0], train=True,
                       method=EndoFASt3r.relative_pose,
                       rngs={'dropout': jax.random.fold_in(pose_rng, f)})
           for f in range(1, frames.shape[1])]
  per_source, new_stats = _correspondence(model, params, batch_stats, frames, frames_aug,
                                          train_flow=False, train_appearance=True,
                                          loss_cfg=loss_cfg)
  num_scales = _check_scales(loss_cfg, len(disps))
  colors = image_pyramid(frames[:, 0], num_scales)
  n = len(per_source)
  terms = {'reprojection': 0.0, 'transform_constraint': 0.0, 'transform_smoothness': 0.0,
           'disparity_smoothness': 0.0}
  metrics, total = {}, 0.0
  depths = [geometry.disp_to_depth(_upsample(disps[s], size), model.min_depth,
                                   model.max_depth)[1] for s in range(num_scales)]
  warped = [[geometry.warp_by_depth(frames[:, f], depths[s], K, K_inv, T)
             for f, T in enumerate(poses, start=1)] for s in range(num_scales)]
  reprojection = losses.reprojection_losses(
      [warped[s][i] for s in range(num_scales) for i in range(n)],
      [src['refined'][s] for s in range(num_scales) for src in per_source],
      [src['mask'] for _ in range(num_scales) for src in per_source],
      loss_cfg.ssim_weight).reshape(num_scales, n)
  for s in range(num_scales):
    rep = reprojection[s].sum()
    ax = rs = 0.0
    for src in per_source:
      mask = src['mask']
      ax += losses.transform_constraint(src['refined'][s],
                                        jax.lax.stop_gradient(src['registration'][0]), mask)
      rs += losses.transform_smoothness(src['transform_high'][s], frames[:, 0],
                                        jax.lax.stop_gradient(src['registration'][s]), mask)
    smooth = losses.disparity_smoothness(disps[s], colors[s])
    loss_s = (rep / n + loss_cfg.transform_constraint_weight * ax / n
              + loss_cfg.transform_smoothness_weight * rs / n
              + loss_cfg.disparity_smoothness_weight * smooth / 2**s)
    metrics[f'loss/scale_{s}'] = loss_s
    for name, value in zip(terms, (rep / n, ax / n, rs / n, smooth)):
      terms[name] = terms[name] + value
    total = total + loss_s
  total = total / num_scales
  metrics.update({name: value / num_scales for name, value in terms.items()})
  metrics.update({
      'loss': total,
      'visible_fraction': sum(src['mask'].mean() for src in per_source) / n,
      'translation_norm': jnp.mean(jnp.stack([jnp.linalg.norm(T[:, :3, 3], axis=-1)
                                              for T in poses])),
  })
  outputs = {'disp0': disps[0], 'depth0': depths[0], 'warped0': warped[0][0],
             'refined0': per_source[0]['refined'][0], 'mask': per_source[0]['mask'],
             'poses': jnp.stack(poses, axis=1)}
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
