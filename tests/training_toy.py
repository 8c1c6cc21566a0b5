"""A tiny task with the interface shape of Endo-FASt3r, to test the training machinery fast.

Four sub-networks like the real params tree: ``optical_flow`` (conv + BatchNorm, trained by the
flow phase), ``depth`` (frozen "backbone" Dense + trainable head), ``pose`` (frozen), and
``appearance_flow`` (trainable in the main phase). Batches follow the real schema
(``frames``, ``frames_aug`` [B, F, H, W, 3], ``K``, ``K_inv``, ``depth_gt``) and are a pure
function of (seed, step), so a resumed iterator replays them. Runnable as a script for the
subprocess tests: ``python tests/training_toy.py WORKDIR [key=value ...]``.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from configs import default  # pylint: disable=g-import-not-at-top,wrong-import-position
from endofast3r_jax.training import loop  # pylint: disable=g-import-not-at-top,wrong-import-position

H, W, F = 8, 8, 3


class FlowNet(nn.Module):

  @nn.compact
  def __call__(self, x, train: bool = False):
    x = nn.Conv(4, (3, 3), use_bias=False, name='conv')(x)  # as ResNet: BN cancels a bias
    x = nn.BatchNorm(use_running_average=not train, momentum=0.9, name='bn')(x)
    return nn.Conv(2, (1, 1), name='out')(nn.relu(x))


class DepthNet(nn.Module):

  @nn.compact
  def __call__(self, x, train: bool = False):
    x = nn.Dense(6, name='backbone')(x)
    x = nn.Dropout(0.1, deterministic=not train)(nn.gelu(x))
    return nn.sigmoid(nn.Dense(1, name='head')(x))


class Toy(nn.Module):

  def setup(self):
    self.optical_flow = FlowNet()
    self.depth = DepthNet()
    self.pose = nn.Dense(6)
    self.appearance_flow = nn.Dense(3)

  def __call__(self, frames, train: bool = False, flow_train: bool | None = None):
    pair = jnp.concatenate([frames[:, 0], frames[:, 1]], axis=-1)
    flow = self.optical_flow(pair, train=train if flow_train is None else flow_train)
    disp = self.depth(frames[:, 0], train=train)
    pose = self.pose(frames[:, :2].mean(axis=(2, 3)).reshape(frames.shape[0], -1))
    refine = self.appearance_flow(jnp.concatenate([frames[:, 0], flow], axis=-1))
    return flow, disp, pose, refine


MODEL = Toy()


def init_variables(rng):
  frames = jnp.zeros((2, F, H, W, 3))
  return dict(MODEL.init({'params': rng, 'dropout': rng}, frames))


def flow_loss(params, batch_stats, batch, rng):
  del rng
  (flow, _, _, _), updates = MODEL.apply({'params': params, 'batch_stats': batch_stats},
                                         batch['frames_aug'], train=True,
                                         mutable=['batch_stats'], rngs={'dropout': jax.random.key(0)})
  target = batch['frames'][:, 1, ..., :2] - batch['frames'][:, 0, ..., :2]
  l1 = jnp.mean(jnp.abs(flow - target))
  smooth = jnp.mean(jnp.abs(flow[:, 1:] - flow[:, :-1]))
  loss = l1 + 1e-3 * smooth
  return loss, {'metrics': {'l1': l1, 'smooth': smooth}, 'batch_stats': updates['batch_stats'],
                'outputs': {}}


def main_loss(params, batch_stats, batch, rng):
  flow, disp, pose, refine = MODEL.apply({'params': params, 'batch_stats': batch_stats},
                                         batch['frames_aug'], train=True, flow_train=False,
                                         rngs={'dropout': rng})
  del flow
  target_disp = 1.0 / (1.0 + batch['frames'][:, 0].mean(-1, keepdims=True) * 4.0)
  rep = jnp.mean(jnp.abs(disp - target_disp))
  ax = jnp.mean(jnp.abs(refine - batch['frames'][:, 0]))
  pose_term = 1e-3 * jnp.mean(pose ** 2)
  loss = rep + 0.01 * ax + pose_term
  return loss, {'metrics': {'reprojection': rep, 'transform_constraint': ax},
                'batch_stats': batch_stats, 'outputs': {'disp0': disp}}


def predict_depth(variables, images01):
  frames = jnp.repeat(images01[:, None], F, axis=1)
  return MODEL.apply(variables, frames)[1]


def make_batch(seed: int, step: int, batch: int, nan: bool = False) -> dict[str, np.ndarray]:
  rng = np.random.default_rng([seed, step])
  frames = rng.uniform(size=(batch, F, H, W, 3)).astype(np.float32)
  if nan:
    frames[0, 0, 0, 0, 0] = np.nan
  K = np.tile(np.eye(3, dtype=np.float32), (batch, 1, 1))
  depth_gt = (1.0 + frames[:, 0].mean(-1) * 4.0).astype(np.float32)
  return {'frames': frames, 'frames_aug': frames, 'K': K, 'K_inv': K, 'depth_gt': depth_gt}


def toy_config(**overrides) -> ml_collections.ConfigDict:
  c = default.get_config()
  c.optim.batch_size = 4
  c.optim.epochs = 2
  c.optim.steps_per_epoch = 6
  c.optim.lr_step_epochs = 1
  c.optim.learning_rate = 3e-3
  c.optim.max_consecutive_skips = 3
  c.checkpoint.every_steps = 4
  c.checkpoint.keep = 2
  c.checkpoint.async_save = True
  c.logging.every_steps = 2
  c.logging.images_every_steps = 6
  c.logging.progress_bar = False
  c.eval.batch_size = 4
  c.trainable.depth = (r'depth/head/.*',)
  c.trainable.pose = ()
  c.nan_steps = ()  # toy only: steps whose batch holds a NaN
  c.sleep_per_step = 0.0  # toy only: lets a test kill the run mid-epoch
  c.update_from_flattened_dict(overrides)  # dotted keys: 'optim.epochs'
  return c


def toy_task(config: ml_collections.ConfigDict) -> loop.Task:

  def train_batches(start_step, process_index, process_count):
    local = config.optim.batch_size // process_count
    step = start_step
    while True:
      full = make_batch(config.seed, step, config.optim.batch_size, step in config.nan_steps)
      if config.sleep_per_step:
        time.sleep(config.sleep_per_step)
      yield {k: v[process_index * local:(process_index + 1) * local] for k, v in full.items()}
      step += 1

  def eval_batches():
    return [make_batch(config.seed + 999, i, 4) for i in range(2)] + [
        make_batch(config.seed + 999, 2, 2)]

  return loop.Task(
      init_variables=init_variables, load_pretrained=lambda v: v, flow_loss=flow_loss,
      main_loss=main_loss, predict_depth=predict_depth, train_batches=train_batches,
      eval_batches=eval_batches, steps_per_epoch=config.optim.steps_per_epoch,
      patterns={'flow': tuple(config.trainable.optical_flow),
                'main': tuple(config.trainable.depth) + tuple(config.trainable.pose)
                        + tuple(config.trainable.appearance_flow)})


def run(workdir: str, **overrides):
  config = toy_config(**overrides)
  return loop.train_and_evaluate(config, workdir, task=toy_task(config))


if __name__ == '__main__':
  logging.basicConfig(level=logging.INFO, force=True)
  kwargs = {}
  for arg in sys.argv[2:]:
    key, value = arg.split('=', 1)
    kwargs[key] = json.loads(value)
  summary = run(sys.argv[1], **kwargs)
  params = loop.ckpt_lib.restore_params(sys.argv[1])
  flat = jax.tree_util.tree_flatten_with_path(params)[0]
  np.savez(os.path.join(sys.argv[1], 'final_params.npz'),
           **{jax.tree_util.keystr(k): np.asarray(v) for k, v in flat})
  print('LOSSES', json.dumps(summary.last_train))
