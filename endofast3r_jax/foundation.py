"""Mini foundation models for the embedded demo: supervised pretraining, official file formats.

Endo-FASt3r adapts two foundation models that were trained, with supervision, on data other
than surgery: Depth Anything V2 (relative depth) and Reloc3r (relative pose). The demo mirrors
that at reduced size (docs/training.md, "The embedded demo"):

1. ``python -m endofast3r_jax.data.synthetic --domain foundation`` renders the pretraining
   domain (other textures, lighting and fields of view than the endoscope domain);
2. this module trains, with the ground truth, a small Depth Anything V2 (``relative`` head,
   affine-invariant disparity loss as DA V2's, ImageNet-normalised input as its own
   preprocessing) and a small Reloc3r (its 9-D + SVD head, images in [-1, 1]; a two-crop
   correspondence pretext, then rotation and translation-direction losses on pairs, both with a
   dense token-flow target through :class:`FlowPretext`) of ``configs/demo.py``'s sizes;
3. it writes them in the official formats, read back by the same importers as the real
   weights: ``depth_anything_v2_mini.safetensors`` in the HF hub naming and
   ``reloc3r_mini.safetensors`` in Reloc3r's ``.pth`` naming.

    python -m endofast3r_jax.foundation --config configs/demo.py --data data/foundation \\
        --pose_data data/foundation_pose --out endofast3r_jax/data/foundation
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import pathlib
import sys
import time
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from safetensors.numpy import save_file

from endofast3r_jax.data import augment
from endofast3r_jax.data import images
from endofast3r_jax.data import scared
from endofast3r_jax.data import splits as splits_lib
from endofast3r_jax.data import synthetic
from endofast3r_jax.evaluation import depth_metrics
from endofast3r_jax.models import depth_anything
from endofast3r_jax.models import reloc3r
from endofast3r_jax.training import optim
from endofast3r_jax.weights import depth_anything as da_weights
from endofast3r_jax.weights import reloc3r as reloc3r_weights

DEPTH_FILE = 'depth_anything_v2_mini.safetensors'
POSE_FILE = 'reloc3r_mini.safetensors'
RECORD_FILE = 'foundation.json'
MAX_GAP = 10  # frames between the two views of a pose pair
PATCH = 16  # Reloc3r's patch size
CROP_SHIFT = 32  # pixels: the largest shift between the correspondence pretext's two crops
# The median relative disparity that the exported depth model is scaled to (docs/training.md,
# "The embedded demo"): where the Endo-FASt3r sigmoid that re-reads the head still responds.
OUTPUT_MEDIAN = 1.2
CONSTANT_FORWARD = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]], np.float64)


@dataclasses.dataclass(frozen=True)
class Sequence_:
  """One rendered sequence: frames [N, H, W, 3] in [0, 1], depth [N, H, W] mm, poses [N, 4, 4],
  K [3, 3] at the frames' size."""
  frames: np.ndarray
  depth: np.ndarray
  cam_to_world: np.ndarray
  intrinsics: np.ndarray


def load_sequences(root: str | pathlib.Path, role: str, height: int,
                   width: int) -> list[Sequence_]:
  """Every frame of the sequences that a synthetic set's ``role`` split names."""
  root = pathlib.Path(root)
  lines = splits_lib.read_split(root / 'splits' / f'{role}_files.txt')
  folders = list(dict.fromkeys(line.folder for line in lines))
  out = []
  for folder in folders:
    poses = np.load(synthetic.poses_path(root, folder))['cam_to_world']
    frames, depths = [], []
    for n in range(1, len(poses) + 1):
      line = splits_lib.SplitLine(folder, n, 'l')
      frame, _ = images.load_frame(scared.image_path(root, folder, n), height, width)
      frames.append(frame)
      depths.append(synthetic.read_depth(root, line))
    k, _ = scared.intrinsics(height, width, np.load(synthetic.intrinsics_path(root, folder)))
    out.append(Sequence_(np.stack(frames), np.stack(depths), poses.astype(np.float64),
                         k.astype(np.float64)))
  return out


# ---------------------------------------------------------------- losses

def scale_invariant_disparity_loss(pred: jnp.ndarray, depth: jnp.ndarray) -> jnp.ndarray:
  """Scale-invariant L1 on disparity, the relative-depth loss of the foundation model.

  pred [B, H, W] disparity, depth [B, H, W] mm (0 = invalid). Each image's prediction is scaled
  to the GT inverse depth by least squares on its valid pixels, then both are divided by the
  GT's mean. No shift is fitted (MiDaS fits one): the evaluation protocol turns disparity into
  depth by 1/d and median scaling, which is right only for a disparity without a shift.
  """
  valid = (depth > 0).astype(pred.dtype)
  target = jnp.where(depth > 0, 1.0 / jnp.maximum(depth, 1e-6), 0.0)
  n = jnp.maximum(valid.sum((1, 2)), 1.0)
  mean = lambda x: (x * valid).sum((1, 2)) / n
  scale = mean(pred * target) / jnp.maximum(mean(pred * pred), 1e-12)
  aligned = scale[:, None, None] * pred
  norm = jnp.maximum(mean(target), 1e-12)[:, None, None]
  return jnp.mean(mean(jnp.abs(aligned - target) / norm))


def affine_invariant_disparity_loss(pred: jnp.ndarray, depth: jnp.ndarray) -> jnp.ndarray:
  """Depth Anything's affine-invariant L1 on disparity (MiDaS's ssi loss): each image's
  prediction and GT inverse depth are shifted by their median and divided by their mean
  absolute deviation from it, over the valid pixels, then compared. pred [B, H, W], depth
  [B, H, W] mm (0 = invalid)."""
  valid = depth > 0
  target = jnp.where(valid, 1.0 / jnp.maximum(depth, 1e-6), 0.0)
  n = jnp.maximum(valid.sum((1, 2)), 1)

  def normalise(x):
    t = jnp.nanmedian(jnp.where(valid, x, jnp.nan), axis=(1, 2))[:, None, None]
    s = (jnp.abs(x - t) * valid).sum((1, 2)) / n
    return (x - t) / jnp.maximum(s, 1e-12)[:, None, None]

  return jnp.mean((jnp.abs(normalise(pred) - normalise(target)) * valid).sum((1, 2)) / n)


# foundation --depth_loss: the depth model's pretraining loss
DEPTH_LOSSES = {'scale': scale_invariant_disparity_loss, 'affine': affine_invariant_disparity_loss}


def pose_loss(pred: jnp.ndarray, gt: jnp.ndarray) -> jnp.ndarray:
  """Chordal rotation distance + distance of the unit translation directions (Reloc3r's
  rotation and translation-direction objective, without the arccos's unbounded gradient)."""
  rotation = jnp.sqrt(jnp.sum((pred[:, :3, :3] - gt[:, :3, :3]) ** 2, axis=(1, 2)) + 1e-12)
  unit = lambda t: t / jnp.sqrt(jnp.sum(t * t, -1, keepdims=True) + 1e-12)
  direction = jnp.sqrt(jnp.sum((unit(pred[:, :3, 3]) - unit(gt[:, :3, 3])) ** 2, -1) + 1e-12)
  return jnp.mean(rotation + direction)


def rotation_error_deg(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
  cos = (np.trace(np.swapaxes(pred[:, :3, :3], 1, 2) @ gt[:, :3, :3], axis1=1, axis2=2) - 1) / 2
  return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_error_deg(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
  a, b = pred[:, :3, 3], gt[:, :3, 3]
  cos = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-12)
  return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# ---------------------------------------------------------------- batches

def photometric(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
  """Gain, per-channel tint, contrast and gamma: the lighting changes a foundation model
  should ignore, applied alike to every view of a sample."""
  gain = rng.uniform(0.6, 1.4)
  tint = rng.uniform(0.85, 1.15, 3)
  contrast = rng.uniform(0.7, 1.3)
  gamma = rng.uniform(0.7, 1.4)
  x = np.clip(image * gain * tint, 0.0, 1.0) ** gamma
  return np.clip((x - x.mean()) * contrast + x.mean(), 0.0, 1.0).astype(np.float32)


def depth_batch(data: list[Sequence_], batch: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """(ImageNet-normalised images [B, H, W, 3], depth [B, H, W]), random frames, flips."""
  xs, ds = [], []
  for _ in range(batch):
    seq = data[rng.integers(len(data))]
    n = rng.integers(len(seq.frames))
    image, depth = photometric(seq.frames[n], rng), seq.depth[n]
    if rng.random() < 0.5:
      image, depth = image[:, ::-1], depth[:, ::-1]
    xs.append(image)
    ds.append(depth)
  return (depth_anything.imagenet_normalize(np.stack(xs)).astype(np.float32),
          np.stack(ds).astype(np.float32))


def token_flow(depth: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray,
               patch: int = PATCH) -> tuple[np.ndarray, np.ndarray]:
  """Where each view-2 patch centre lands in view 1, in patches: (flow [N, 2] as (x, y), valid
  [N]), row-major over the patch grid, N = (H / patch) * (W / patch).

  ``depth`` [H, W] is view 2's GT depth (0 = invalid), each patch taken at the mean of its valid
  pixels; ``pose`` T_{2->1}; pixel (x, y) has coordinates (x, y), as the renderer's.
  """
  height, width = depth.shape
  rows, cols = height // patch, width // patch
  blocks = depth[:rows * patch, :cols * patch].reshape(rows, patch, cols, patch)
  count = (blocks > 0).sum((1, 3))
  z = blocks.sum((1, 3)) / np.maximum(count, 1)
  ys, xs = np.mgrid[0:rows, 0:cols] * patch + (patch - 1) / 2
  pixels = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3)
  points = (pixels @ np.linalg.inv(intrinsics).T) * z.reshape(-1, 1)
  moved = points @ pose[:3, :3].T + pose[:3, 3]
  projected = moved @ intrinsics.T
  in_front = projected[:, 2] > 1e-6
  landed = projected[:, :2] / np.where(in_front, projected[:, 2], 1.0)[:, None]
  flow = (landed - pixels[:, :2]) / patch
  return flow.astype(np.float32), (in_front & (count.reshape(-1) > 0)).astype(np.float32)


def _to_signed(images: list[np.ndarray]) -> np.ndarray:
  """[0, 1] images stacked and mapped to Reloc3r's [-1, 1] input."""
  return (2.0 * np.stack(images) - 1.0).astype(np.float32)


def pose_batch(data: list[Sequence_], batch: int,
               rng: np.random.Generator) -> tuple[np.ndarray, ...]:
  """(view1, view2 [B, H, W, 3] in [-1, 1], pose [B, 4, 4] mapping view-2 points into view 1,
  token flow [B, N, 2] and its validity [B, N] (:func:`token_flow`)).

  View 2 is ``gap`` frames after view 1, 1 <= gap <= MAX_GAP: the temporal order in which the
  demo feeds Reloc3rX (``loss.pose_input_order='temporal'``) and the pose protocol scores pairs.
  A flip mirrors both views and conjugates the pose; the flow's grid mirrors and its x negates.
  """
  v1, v2, poses, flows, valids = [], [], [], [], []
  for _ in range(batch):
    seq = data[rng.integers(len(data))]
    gap = int(rng.integers(1, MAX_GAP + 1))
    a = int(rng.integers(len(seq.frames) - gap))
    b = a + gap
    pose = np.linalg.inv(seq.cam_to_world[a]) @ seq.cam_to_world[b]
    flow, valid = token_flow(seq.depth[b], seq.intrinsics, pose)
    pose = pose.astype(np.float32)
    state = rng.bit_generator.state
    x1 = photometric(seq.frames[a], rng)
    rng.bit_generator.state = state  # the same lighting change for both views
    x2 = photometric(seq.frames[b], rng)
    if rng.random() < 0.5:
      x1, x2, pose = x1[:, ::-1], x2[:, ::-1], augment.flip_pose(pose)
      grid = (x1.shape[0] // PATCH, x1.shape[1] // PATCH)
      flow = flow.reshape(*grid, 2)[:, ::-1].reshape(-1, 2) * np.float32([-1, 1])
      valid = valid.reshape(grid)[:, ::-1].reshape(-1)
    v1.append(x1)
    v2.append(x2)
    poses.append(pose)
    flows.append(flow)
    valids.append(valid)
  return (_to_signed(v1), _to_signed(v2), np.stack(poses).astype(np.float32), np.stack(flows),
          np.stack(valids))


# ---------------------------------------------------------------- training

def fit(loss_fn: Callable, params, batches: Callable[[np.random.Generator], tuple],
         steps: int, learning_rate: float, seed: int, log: Callable[[str], None],
         name: str):
  """Adam with a cosine decay (warm-up 5 %), gradient clipping 1.0; returns the params."""
  schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, max(1, steps // 20), steps)
  tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=1e-4))
  opt_state = tx.init(params)
  step = optim.jitted_update(loss_fn, tx)
  rng = np.random.default_rng(seed)
  start, window = time.perf_counter(), []
  for i in range(steps):
    params, opt_state, loss = step(params, opt_state, *batches(rng))
    window.append(float(loss))
    if (i + 1) % max(1, steps // 10) == 0:
      log(f'{name} step {i + 1}/{steps}: loss {np.mean(window):.4f} '
          f'({time.perf_counter() - start:.0f} s)')
      window = []
  return params


def depth_network(depth_cfg) -> depth_anything.DepthAnythingV2:
  """The plain (adapter-free) Depth Anything V2 of ``config.model.depth``'s sizes, relative head."""
  return depth_anything.build_depth_anything(
      depth_cfg.variant, 'relative', depth_cfg.pos_embed_interpolation, width=depth_cfg.width,
      depth=depth_cfg.depth, num_heads=depth_cfg.num_heads, features=depth_cfg.features,
      out_channels=depth_cfg.out_channels, out_indices=depth_cfg.out_indices)


def pose_network(pose_cfg) -> reloc3r.Reloc3r:
  """The plain Reloc3r (9-D + SVD head) of ``config.model.pose``'s sizes."""
  return reloc3r.Reloc3r(
      enc_width=pose_cfg.enc_width, enc_depth=pose_cfg.enc_depth, enc_heads=pose_cfg.enc_heads,
      dec_width=pose_cfg.dec_width, dec_depth=pose_cfg.dec_depth, dec_heads=pose_cfg.dec_heads,
      mlp_ratio=pose_cfg.mlp_ratio, head='reloc3r', head_width=pose_cfg.head_width)


def predict_disparity(model, params, images_norm: jnp.ndarray) -> jnp.ndarray:
  """Relative disparity at the input size [B, H, W]."""
  disp = model.apply({'params': params}, images_norm)
  return depth_anything.postprocess_relative_depth(disp, images_norm.shape[1:3])


def train_depth(model, data, val, *, steps: int, batch: int, learning_rate: float, seed: int,
                log: Callable[[str], None], loss: str = 'affine') -> tuple[dict, dict]:
  height, width = data[0].frames.shape[1:3]
  params = model.init(jax.random.key(seed), jnp.zeros((1, height, width, 3)))['params']

  def loss_fn(params, x, depth):
    disp = model.apply({'params': params}, x)
    disp = depth_anything.postprocess_relative_depth(disp, depth.shape[1:3])
    return DEPTH_LOSSES[loss](disp, depth)

  params = fit(loss_fn, params, lambda rng: depth_batch(data, batch, rng), steps,
                learning_rate, seed, log, 'depth')
  params = fix_output_scale(model, params, data)
  return params, evaluate_depth(model, params, val)


def fix_output_scale(model, params: dict, data: list[Sequence_],
                     median: float = OUTPUT_MEDIAN) -> dict:
  """``params`` with the last conv scaled so that the median disparity over every 5th frame of
  ``data`` is ``median``.

  A relative model's scale is free: its loss and the zero-shot protocol (median scaling) ignore
  it, and ReLU(a·z) = a·ReLU(z) for a > 0, so the zero-shot depth is unchanged. The scale that
  pretraining drifts to (a median near 17) saturates the sigmoid that Endo-FASt3r puts on the
  same head: every pixel then reads as the minimum depth.
  """
  apply = jax.jit(lambda x: predict_disparity(model, params, x))
  frames = np.concatenate([seq.frames[::synthetic.EVAL_STRIDE] for seq in data])
  disparity = np.concatenate([
      np.asarray(apply(depth_anything.imagenet_normalize(frames[i:i + 8]).astype(np.float32)))
      for i in range(0, len(frames), 8)])
  factor = median / float(np.median(disparity))
  conv3 = {k: v * factor for k, v in params['head']['conv3'].items()}
  return {**params, 'head': {**params['head'], 'conv3': conv3}}


def evaluate_depth(model, params, val: list[Sequence_]) -> dict:
  """Median-scaled AbsRel on every 5th val frame (the demo's eval protocol)."""
  preds, gts = [], []
  apply = jax.jit(lambda x: predict_disparity(model, params, x))
  for seq in val:
    for n in range(0, len(seq.frames), synthetic.EVAL_STRIDE):
      x = depth_anything.imagenet_normalize(seq.frames[n][None]).astype(np.float32)
      preds.append(np.maximum(np.asarray(apply(x))[0], 1e-3))
      gts.append(seq.depth[n])
  metrics = depth_metrics.evaluate_depth(preds, gts)
  return {'abs_rel': float(metrics['abs_rel']), 'frames': len(gts)}


class FlowPretext(nn.Module):
  """The Reloc3r and a linear probe on view 2's last decoder tokens that regresses each token's
  flow into view 1 (:func:`token_flow`): DUSt3R-style dense supervision, which Reloc3r inherits
  from its DUSt3R initialisation and a pose loss alone does not give (docs/training.md, "How the
  pose foundation model came to read the motion"). Only ``net`` is exported."""
  net: reloc3r.Reloc3r

  @nn.compact
  def __call__(self, view1: jnp.ndarray, view2: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    out = self.net(view1, view2)
    return out['pose'], nn.Dense(2, name='flow_probe')(out['tokens'][1])


def flow_loss(pred: jnp.ndarray, flow: jnp.ndarray, valid: jnp.ndarray) -> jnp.ndarray:
  """Mean L1 of the token flow (patches) over the valid tokens."""
  error = jnp.abs(pred - flow).sum(-1) * valid
  return error.sum() / jnp.maximum(valid.sum(), 1.0)


def crop_shift_batch(data: list[Sequence_], batch: int,
                     rng: np.random.Generator) -> tuple[np.ndarray, ...]:
  """The correspondence pretext: (view1, view2 [B, H, W - CROP_SHIFT, 3] in [-1, 1], token flow
  [B, N, 2], valid [B, N]).

  Both views are crops of one frame (one lighting change), view 2's ``s`` pixels right of view
  1's, |s| <= CROP_SHIFT, so every view-2 token lands s / PATCH patches right in view 1. Nothing
  in one view tells ``s``: only a network that compares the two can.
  """
  height, width = data[0].frames.shape[1], data[0].frames.shape[2] - CROP_SHIFT
  v1, v2, shifts = [], [], []
  for _ in range(batch):
    seq = data[rng.integers(len(data))]
    frame = photometric(seq.frames[rng.integers(len(seq.frames))], rng)
    o1, o2 = (int(o) for o in rng.integers(0, CROP_SHIFT + 1, 2))
    v1.append(frame[:, o1:o1 + width])
    v2.append(frame[:, o2:o2 + width])
    shifts.append((o2 - o1) / PATCH)
  tokens = (height // PATCH) * (width // PATCH)
  flow = np.zeros((batch, tokens, 2), np.float32)
  flow[..., 0] = np.asarray(shifts, np.float32)[:, None]
  return _to_signed(v1), _to_signed(v2), flow, np.ones((batch, tokens), np.float32)


def train_pose(model, data, val, *, correspondence_steps: int, steps: int, batch: int,
               learning_rate: float, seed: int,
               log: Callable[[str], None]) -> tuple[dict, dict]:
  """Two stages through :class:`FlowPretext`; returns the Reloc3r's params only.

  1. ``correspondence_steps`` of the token-flow loss on :func:`crop_shift_batch` (what CroCo's
     cross-view pretraining gives the real Reloc3r: a network that compares its two views);
  2. ``steps`` of the pose loss + the token-flow loss on :func:`pose_batch` pairs.
  """
  height, width = data[0].frames.shape[1:3]
  dummy = jnp.zeros((1, height, width, 3))
  pretext = FlowPretext(model)
  params = pretext.init(jax.random.key(seed), dummy, dummy)['params']

  def correspondence_loss(params, v1, v2, flow, valid):
    return flow_loss(pretext.apply({'params': params}, v1, v2)[1], flow, valid)

  def pair_loss(params, v1, v2, pose, flow, valid):
    pred_pose, pred_flow = pretext.apply({'params': params}, v1, v2)
    return pose_loss(pred_pose, pose) + flow_loss(pred_flow, flow, valid)

  if correspondence_steps:
    params = fit(correspondence_loss, params, lambda rng: crop_shift_batch(data, batch, rng),
                 correspondence_steps, learning_rate, seed, log, 'correspondence')
  params = fit(pair_loss, params, lambda rng: pose_batch(data, batch, rng), steps,
               learning_rate, seed, log, 'pose')['net']
  return params, evaluate_pose(model, params, val)


def pose_errors(pose: Callable[[np.ndarray, np.ndarray], np.ndarray],
                sequences: list[Sequence_], gap: int) -> dict[str, float]:
  """Medians over the pairs (t, t + gap) of ``sequences``, through ``pose(first, second)`` on
  frames in [0, 1]: rotation and translation-direction errors (degrees), a constant forward
  motion's direction error, the GT rotation's size, and the cosine between the translations of
  pose(a, b) and pose(b, a)⁻¹ (1 for a model that reads the motion, −1 for one that gives a
  pair the same forward motion in either order)."""
  rot, trans, forward, gt_rot, swap = [], [], [], [], []
  for seq in sequences:
    first, second = seq.frames[:-gap], seq.frames[gap:]
    pred = np.asarray(pose(first, second))
    back = np.linalg.inv(np.asarray(pose(second, first), np.float64))
    gt = np.linalg.inv(seq.cam_to_world[:-gap]) @ seq.cam_to_world[gap:]
    rot.append(rotation_error_deg(pred, gt))
    trans.append(translation_error_deg(pred, gt))
    forward.append(translation_error_deg(np.broadcast_to(CONSTANT_FORWARD, gt.shape), gt))
    gt_rot.append(rotation_error_deg(np.broadcast_to(np.eye(4), gt.shape), gt))
    swap.append(np.cos(np.radians(translation_error_deg(pred, back))))
  median = lambda values: float(np.median(np.concatenate(values)))
  return {'rotation_deg_median': median(rot), 'translation_deg_median': median(trans),
          'constant_forward_translation_deg_median': median(forward),
          'gt_rotation_deg_median': median(gt_rot), 'swap_consistency_cosine_median': median(swap)}


def evaluate_pose(model, params, val: list[Sequence_]) -> dict:
  """:func:`pose_errors` on val pairs one frame apart, without the GT rotation's size."""
  apply = jax.jit(lambda a, b: model.apply({'params': params}, a, b)['pose'])
  signed = lambda x: (2.0 * x - 1.0).astype(np.float32)
  errors = pose_errors(lambda a, b: apply(signed(a), signed(b)), val, gap=1)
  del errors['gt_rotation_deg_median']
  return errors


def write_safetensors(path: pathlib.Path, state: dict[str, np.ndarray], meta: dict) -> None:
  """Atomic write (a temporary file renamed over the target)."""
  tmp = path.with_suffix('.tmp')
  save_file({k: np.ascontiguousarray(v, np.float32) for k, v in state.items()}, str(tmp),
            metadata={k: str(v) for k, v in meta.items()})
  tmp.replace(path)


def load_config(path: str):
  """``get_config()`` of a config file (configs/*.py import ``configs`` from the repo root)."""
  sys.path.insert(0, str(pathlib.Path(path).resolve().parent.parent))
  spec = importlib.util.spec_from_file_location('run_config', path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def main(argv: Sequence[str] | None = None) -> None:
  parser = argparse.ArgumentParser(
      prog='python -m endofast3r_jax.foundation',
      description='Pretrain the demo\'s mini Depth Anything V2 and Reloc3r with supervision on '
                  'a synthetic foundation-domain set and save them in the official formats.')
  parser.add_argument('--config', default='configs/demo.py',
                      help='config whose model sizes to use (configs/demo.py)')
  parser.add_argument('--data', required=True, help='synthetic set rendered with --domain '
                      'foundation, for the depth model (and the pose model without --pose_data)')
  parser.add_argument('--pose_data', default=None,
                      help='the pose model\'s set (default: --data); the pose needs many scenes '
                      '(docs/training.md, "How the pose foundation model came to read the '
                      'motion")')
  parser.add_argument('--out', required=True, help='folder for the two .safetensors files')
  parser.add_argument('--depth_steps', type=int, default=1200)
  parser.add_argument('--pose_steps', type=int, default=1500)
  parser.add_argument('--correspondence_steps', type=int, default=2000,
                      help='pose pretraining stage 1, the two-crop correspondence pretext')
  parser.add_argument('--depth_loss', choices=tuple(DEPTH_LOSSES), default='affine',
                      help='affine: Depth Anything\'s affine-invariant loss, as the real DA V2 '
                      'and the shipped model (default); its disparity keeps a shift that median '
                      'scaling cannot remove. scale: a scale-invariant L1 (docs/training.md)')
  parser.add_argument('--batch_size', type=int, default=8)
  parser.add_argument('--learning_rate', type=float, default=3e-4)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--only', choices=('depth', 'pose'), default=None,
                      help='train one of the two models only')
  args = parser.parse_args(argv)
  config = load_config(args.config)
  height, width = int(config.data.height), int(config.data.width)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)

  def sets(root: str) -> tuple[list[Sequence_], list[Sequence_]]:
    train = load_sequences(root, 'train', height, width)
    val = load_sequences(root, 'val', height, width)
    print(f'{root}: {len(train)} train and {len(val)} val sequences at {height}x{width}')
    return train, val

  record_path = out / RECORD_FILE
  record = json.loads(record_path.read_text()) if record_path.is_file() else {}
  common = dict(batch=args.batch_size, learning_rate=args.learning_rate, seed=args.seed,
                log=print)
  source = {'config': args.config, 'batch_size': args.batch_size,
            'learning_rate': args.learning_rate, 'seed': args.seed}
  if args.only in (None, 'depth'):
    model = depth_network(config.model.depth)
    params, metrics = train_depth(model, *sets(args.data), steps=args.depth_steps,
                                  loss=args.depth_loss, **common)
    write_safetensors(out / DEPTH_FILE, da_weights.depth_anything_state_dict(params), metrics)
    record['depth'] = {'data': str(args.data), **source, 'loss': args.depth_loss,
                       'steps': args.depth_steps,
                       'output_median': OUTPUT_MEDIAN, 'val': metrics}
    print(f'wrote {out / DEPTH_FILE}: val {metrics}')
  if args.only in (None, 'pose'):
    model = pose_network(config.model.pose)
    pose_data = args.pose_data or args.data
    params, metrics = train_pose(model, *sets(pose_data), steps=args.pose_steps,
                                 correspondence_steps=args.correspondence_steps, **common)
    write_safetensors(out / POSE_FILE, reloc3r_weights.reloc3r_state_dict(params), metrics)
    record['pose'] = {'data': str(pose_data), **source,
                      'correspondence_steps': args.correspondence_steps,
                      'steps': args.pose_steps, 'val': metrics}
    print(f'wrote {out / POSE_FILE}: val {metrics}')
  record_path.write_text(json.dumps(record, indent=2))


if __name__ == '__main__':
  main()
