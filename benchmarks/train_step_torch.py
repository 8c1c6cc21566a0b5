r"""The main-phase train step, Flax/JAX against PyTorch, in one process on the same CPU.

    python benchmarks/train_step_torch.py [--steps 3] [--threads N] [--remat] [--fence] [--tiny]
    python benchmarks/train_step_torch.py --remat --fence   # the full size on a 24 GB machine

The depth / pose / appearance-flow step (``objective.main_phase_loss``; forward, backward and
the clipped Adam update) of configs/scared.py at batch 1: 256x320 frames (target + 2 sources),
Depth Anything V2 Small + DoMoRA on query and value with the multi-scale sigmoid head,
Reloc3rX (ViT-L encoder, ViT-B decoder at 400x512) + DoMoRA on every qkv, the AF-SfMLearner
flow nets (optical flow in eval mode without gradient, appearance flow trained, BatchNorm in
training mode). Both sides train the paper's partition (adapters, DPT neck and head, Reloc3r's
patch_embed, dec_norm and head, the appearance-flow net) and start from the same random
weights: the torch networks are the tests' transcriptions (tests/test_released_weights.py,
tests/pose_torch_reference.py, tests/test_flow_nets.py), the loss is the released trainer's
(tests/objective_torch_reference.py), and the JAX variables are converted from the torch ones
by the released-weights importer. The torch step does the work the JAX step does: each frame
goes through the Reloc3r encoder once, view 1's last decoder layer is skipped, and the four
eval-mode optical-flow calls run as one batch. It leaves out only what the JAX step adds:
MoRA's dropout (rate 0.01), the skip of a non-finite update, and the image pyramid of the
target frame, which the released trainer's data loader makes and this script hands to torch.

Reports the JAX compile time and XLA's buffer sizes, the median seconds per step over
``--steps`` steps after a warm-up one for each side (JAX first; its state is freed before the
torch steps), the ratio torch / JAX (above 1: JAX is faster), both losses at the shared
starting weights, both trainable-parameter counts, the thread counts and the peak resident
memory after the JAX steps and at the end. ``--remat`` rematerialises the frozen transformer
blocks in JAX and checkpoints the same blocks in torch (``torch.utils.checkpoint``);
``--fence`` is JAX's ``precision.gradient_fence`` (torch's autograd finishes each block's
adapter gradients in its backward anyway). On a 24 GB machine run the full size with both:
with them the peak resident memory was 18.6 GiB (XLA's temporaries 8.3 GiB); without either, a
run was stopped at 15.8 GiB resident in the JAX warm-up step, with 2.3 GB of the machine left.

``--tiny`` gives every network the sizes of tests/real_task.py's tiny config (a few blocks and
channels; Reloc3r input 96x128) on 192x256 frames, the smallest that torchmetrics' MS-SSIM
(176 px a side) and the flow nets (multiples of 32) take: for the test.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import train_step  # noqa: E402  (sets the CPU scheduler flag before JAX starts)

import jax  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from torch.nn import functional as F  # noqa: E402
from torch.utils import checkpoint as torch_checkpoint  # noqa: E402

from endofast3r_jax import objective, xla_cpu  # noqa: E402
from endofast3r_jax.models import depth_anything, dinov2, reloc3r  # noqa: E402
from endofast3r_jax.models.resnet import ENCODER_CHANNELS  # noqa: E402
from endofast3r_jax.training import loop  # noqa: E402
from endofast3r_jax.training import optim  # noqa: E402
from endofast3r_jax.training import state as state_lib  # noqa: E402
from endofast3r_jax.training import step as step_lib  # noqa: E402
from endofast3r_jax.weights import af_sfmlearner, common  # noqa: E402
from endofast3r_jax.weights import endofast3r as released  # noqa: E402
from tests import real_task  # noqa: E402
from tests.objective_torch_reference import ReleasedObjective, spatial_transformer  # noqa: E402
from tests.pose_torch_reference import TorchDoRA, TorchReloc3r, TorchVectorMoRA  # noqa: E402
from tests.test_flow_nets import (_hf_resnet18, _hf_to_torchvision,  # noqa: E402
                                  _reference_state_dict, _TorchDecoder)
from tests.test_released_weights import (TorchEndoFASt3rDepth, released_depth_state,  # noqa: E402
                                         torch_reloc3rx)

# --tiny: frames that torchmetrics' MS-SSIM (176 px a side) and the flow nets (multiples of 32)
# accept, and these sizes of tests/real_task.py's tiny config (its Reloc3r input is 96x128).
TINY_FRAMES = (192, 256)
TINY_FIELDS = {
    'depth': ('width', 'depth', 'num_heads', 'features', 'out_channels', 'out_indices'),
    'pose': ('enc_width', 'enc_depth', 'enc_heads', 'dec_width', 'dec_depth', 'dec_heads',
             'head_width', 'image_height', 'image_width'),
    'flow': ('resnet_width', 'decoder_channels'),
}


# ------------------------------------------------------------------------------------ config
def step_config(tiny: bool, remat: bool, fence: bool) -> ml_collections.ConfigDict:
  """configs/scared.py at batch 1; ``tiny``: the network sizes of tests/real_task.py."""
  config = train_step.paper_config(1, remat=remat, fence=fence)
  if tiny:
    small = real_task.tiny_config(data_root='')
    config.data.height, config.data.width = TINY_FRAMES
    for network, fields in TINY_FIELDS.items():
      config.model[network].update({f: small.model[network][f] for f in fields})
    config.model.depth.adapter.ranks = small.model.depth.adapter.ranks
    for adapter in ('adapter_encoder', 'adapter_decoder'):
      config.model.pose[adapter].ranks = small.model.pose[adapter].ranks
  return config


# ------------------------------------------------------------------------------------ torch nets
class TorchFlowNet(nn.Module):
  """AF-SfMLearner's pair network: transformers' ResNet-18 on concat([source, target])
  (6 channels) and the Monodepth2 decoder of tests/test_flow_nets.py; 4 scales, finest first."""

  def __init__(self, kind: str, seed: int, flow_cfg: ml_collections.ConfigDict):
    super().__init__()
    width = flow_cfg.resnet_width
    self.encoder = _hf_resnet18(6, seed, width)
    torch.manual_seed(seed + 1)
    self.decoder = _TorchDecoder(kind, tuple(c * width // ENCODER_CHANNELS[0]
                                             for c in ENCODER_CHANNELS),
                                 tuple(flow_cfg.decoder_channels))

  def forward(self, source: torch.Tensor, target: torch.Tensor) -> list[torch.Tensor]:
    stem = self.encoder.embedder.embedder(torch.cat([source, target], 1))
    features, x = [stem], self.encoder.embedder.pooler(stem)
    for stage in self.encoder.encoder.stages:
      x = stage(x)
      features.append(x)
    return self.decoder(features)


class TorchNetworks(nn.Module):
  """The four networks of the step at ``config.model``'s sizes (DA V2 Small's where the depth
  config leaves them to the variant; its out_indices must be the evenly spaced ones)."""

  def __init__(self, config: ml_collections.ConfigDict):
    super().__init__()
    depth_cfg, pose_cfg = config.model.depth, config.model.pose
    vits = dinov2.VARIANTS['vits']
    features, out_channels = depth_anything.DPT_SIZES['vits']
    self.depth = TorchEndoFASt3rDepth(
        depth_cfg.depth or vits.depth, tuple(depth_cfg.adapter.ranks),
        width=depth_cfg.width or vits.width, heads=depth_cfg.num_heads or vits.num_heads,
        features=depth_cfg.features or features,
        out_channels=depth_cfg.out_channels or out_channels)
    self.pose = torch_reloc3rx(
        pose_cfg.enc_depth, pose_cfg.dec_depth, tuple(pose_cfg.adapter_encoder.ranks),
        tuple(pose_cfg.adapter_decoder.ranks),
        **{k: pose_cfg[k] for k in ('enc_width', 'enc_heads', 'dec_width', 'dec_heads',
                                    'head_width')})
    self.optical_flow = TorchFlowNet('optical_flow', 3, config.model.flow)
    self.appearance_flow = TorchFlowNet('appearance_flow', 5, config.model.flow)
    # precision.remat: the transformer blocks that the JAX model rematerialises, checkpointed.
    self.remat = bool(config.precision.remat)
    if self.remat:
      self.depth.model_depth.backbone.activation_checkpointing_enable({'use_reentrant': False})


def _adapter_parameters(module: nn.Module) -> list[nn.Parameter]:
  """DoRA's magnitude, bias, A and B and MoRA's square matrix (not the frozen ``weight_v``)."""
  params = []
  for m in module.modules():
    if isinstance(m, TorchDoRA):
      params += [m.weight_m, m.bias, m.lora_A, m.lora_B]
    elif isinstance(m, TorchVectorMoRA):
      params.append(m.lora_A.weight)
  return params


def trainable_parameters(nets: TorchNetworks) -> list[nn.Parameter]:
  """The main phase's partition (config.trainable); every other parameter gets
  ``requires_grad=False``. Sets the networks' modes as the main phase runs them."""
  pose = nets.pose
  trainable = (_adapter_parameters(nets.depth) + list(nets.depth.model_depth.neck.parameters())
               + list(nets.depth.model_depth.head.parameters()) + _adapter_parameters(pose)
               + [p for m in (pose.patch_embed, pose.dec_norm, pose.pose_head)
                  for p in m.parameters()]
               + list(nets.appearance_flow.parameters()))
  chosen = {id(p) for p in trainable}
  for p in nets.parameters():
    p.requires_grad_(id(p) in chosen)
  nets.train()
  nets.optical_flow.eval()
  return trainable


# ------------------------------------------------------------------------------------ torch step
def reloc3r_input(frames01: torch.Tensor, target_width: int) -> torch.Tensor:
  """``reloc3r.preprocess_for_reloc3r`` on NCHW: torch's bicubic resize, the centre crop,
  clip, [-1, 1]."""
  (new_h, new_w), (top, left, crop_h, crop_w) = reloc3r.reloc3r_input_geometry(
      frames01.shape[2], frames01.shape[3], size=target_width)
  x = F.interpolate(frames01, (new_h, new_w), mode='bicubic', align_corners=False)
  return 2.0 * x[:, :, top:top + crop_h, left:left + crop_w].clamp(0.0, 1.0) - 1.0


def _run_block(block: nn.Module, remat: bool, *args: torch.Tensor):
  if remat:
    return torch_checkpoint.checkpoint(block, *args, use_reentrant=False)
  return block(*args)


def pair_poses(pose: TorchReloc3r, frames_aug: torch.Tensor, target_width: int,
               remat: bool) -> torch.Tensor:
  """T_f = pose(view1 = f, view2 = 0) [n, B, 4, 4] of frames [B, F, 3, H, W] (target first),
  as ``Reloc3r.pair_poses``: each frame encoded once, both views of a decoder layer in one
  batch, view 1's last layer skipped (the head reads view 2); ``remat`` checkpoints every
  encoder and decoder block."""
  batch, num_frames = frames_aug.shape[:2]
  n = num_frames - 1
  views = reloc3r_input(frames_aug.transpose(0, 1).flatten(0, 1), target_width)
  grid = (views.shape[2] // 16, views.shape[3] // 16)
  x = pose.patch_embed(views)
  positions = pose.position_getter(len(x), grid[0], grid[1], x.device)
  for block in pose.enc_blocks:
    x = _run_block(block, remat, x, positions)
  x = pose.decoder_embed(pose.enc_norm(x))
  pairs = n * batch
  x = torch.cat([x[batch:], x[:batch].repeat(n, 1, 1)])  # [view 1 = sources; view 2 = targets]
  positions = pose.position_getter(2 * pairs, grid[0], grid[1], x.device)
  for i, block in enumerate(pose.dec_blocks):
    if i == len(pose.dec_blocks) - 1:
      x = _run_block(block, remat, x[pairs:], x[:pairs], positions[pairs:],
                     positions[:pairs])[0]
    else:
      x = _run_block(block, remat, x, torch.cat([x[pairs:], x[:pairs]]), positions,
                     positions)[0]
  return pose.pose_head(pose.dec_norm(x), grid).reshape(n, batch, 4, 4)


def torch_main_phase_loss(nets: TorchNetworks, reference: ReleasedObjective, inputs: dict,
                          frames_aug: torch.Tensor, pose_width: int,
                          frame_ids: Sequence[int]) -> torch.Tensor:
  """``process_batch``: the networks, then the released trainer's ``compute_losses``.

  ``inputs``: the trainer's ('color', f, s), ('K', 0), ('inv_K', 0); ``frames_aug``
  [B, F, 3, H, W] what the networks see, target first."""
  sources = frame_ids[1:]
  outputs = {('disp', s): d for s, d in enumerate(nets.depth(frames_aug[:, 0]))}
  poses = pair_poses(nets.pose, frames_aug, pose_width, nets.remat)
  n, batch = len(sources), frames_aug.shape[0]
  target_aug = frames_aug[:, 0].repeat(n, 1, 1, 1)
  sources_aug = frames_aug[:, 1:].transpose(0, 1).flatten(0, 1)
  with torch.no_grad():  # forward OF(aug_f, aug_0) and reverse OF(aug_0, aug_f), one batch
    flows = nets.optical_flow(torch.cat([sources_aug, target_aug]),
                              torch.cat([target_aug, sources_aug]))
  size = frames_aug.shape[3:]
  for i, f in enumerate(sources):
    own = slice(i * batch, (i + 1) * batch)
    reverse = slice((n + i) * batch, (n + i + 1) * batch)
    outputs[('cam_T_cam', 0, f)] = poses[i]
    outputs[('position_reverse', 0, f)] = flows[0][reverse]
    for s, flow in enumerate(flows):
      outputs[('position', s, f)] = flow[own]
    registration = spatial_transformer(
        inputs[('color', f, 0)],
        F.interpolate(flows[0][own], size, mode='bilinear', align_corners=True),
        reference.flow_align_corners)
    for s, transform in enumerate(nets.appearance_flow(registration, inputs[('color', 0, 0)])):
      outputs[('transform', s, f)] = transform
  losses, _ = reference.main_phase(inputs, outputs)
  return losses['loss']


def released_inputs(batch: dict[str, np.ndarray], num_scales: int,
                    frame_ids: Sequence[int]) -> tuple[dict, torch.Tensor]:
  """The trainer's ``inputs`` (NCHW, 4x4 intrinsics, the target's Lanczos pyramid as the
  JAX step makes it) and the augmented frames [B, F, 3, H, W]."""
  nchw = lambda x: torch.from_numpy(np.ascontiguousarray(np.moveaxis(np.asarray(x), -1, -3)))
  frames = batch['frames']
  inputs = {('color', 0, s): nchw(c)
            for s, c in enumerate(objective.image_pyramid(frames[:, 0], num_scales))}
  for i, f in enumerate(frame_ids[1:]):
    inputs[('color', f, 0)] = nchw(frames[:, 1 + i])
  for key, m in (('K', batch['K']), ('inv_K', batch['K_inv'])):
    m4 = np.tile(np.eye(4, dtype=np.float32), (len(m), 1, 1))
    m4[:, :3, :3] = m
    inputs[(key, 0)] = torch.from_numpy(m4)
  return inputs, nchw(batch['frames_aug'])


def torch_step(nets: TorchNetworks, config: ml_collections.ConfigDict,
               batch: dict[str, np.ndarray]) -> tuple[Callable[[], float], list[nn.Parameter]]:
  """(one torch step -> its loss, the trainable parameters): Adam (lr, betas 0.9 / 0.999,
  eps 1e-8) after ``clip_grad_norm_``, as the reference's optimizer_1."""
  trainable = trainable_parameters(nets)
  adam = torch.optim.Adam(trainable, lr=config.optim.learning_rate, betas=(0.9, 0.999),
                          eps=1e-8)
  reference = ReleasedObjective(config.data.height, config.data.width,
                                flow_align_corners=config.loss.flow_align_corners)
  frame_ids = tuple(config.data.frame_ids)
  inputs, frames_aug = released_inputs(batch, config.loss.num_scales, frame_ids)

  def step() -> float:
    adam.zero_grad(set_to_none=True)
    loss = torch_main_phase_loss(nets, reference, inputs, frames_aug,
                                 config.model.pose.image_width, frame_ids)
    loss.backward()
    nn.utils.clip_grad_norm_(trainable, config.optim.grad_clip_norm)
    adam.step()
    return float(loss.detach())

  return step, trainable


# ------------------------------------------------------------------------------------ JAX step
def jax_variables(template: dict, nets: TorchNetworks) -> dict:
  """The torch networks' weights in the JAX tree, through the released-weights importer."""
  numpy = lambda state: {k: v.detach().numpy() for k, v in state.items()}
  params, stats = dict(template['params']), dict(template['batch_stats'])
  for network, state, naming in (
      ('depth', released_depth_state(nets.depth), released.DEPTH_NAMING),
      ('pose', nets.pose.state_dict(), released.POSE_NAMING)):
    params[network] = released.fill_released(template['params'][network], numpy(state), naming,
                                             f'torch {network}')
  for network in ('optical_flow', 'appearance_flow'):
    net = getattr(nets, network)
    flow_params, flow_stats = af_sfmlearner.convert_flow_net(
        _hf_to_torchvision(net.encoder.state_dict()), _reference_state_dict(net.decoder, network),
        network)
    params[network] = common.fill_params(template['params'][network], flow_params, network)
    stats[network] = common.fill_params(template['batch_stats'][network], flow_stats, network)
  return {'params': params, 'batch_stats': stats}


class JaxStep:
  """A compiled step and the state it advances; a call runs one step and returns its loss."""

  def __init__(self, compiled, state: state_lib.TrainState, batch: dict[str, jax.Array]):
    self.compiled, self.state, self.batch = compiled, state, batch

  def __call__(self) -> float:
    self.state, metrics, _ = self.compiled(self.state, self.batch)
    return float(metrics['main/loss'])

  def release(self) -> None:
    """Frees the state and the executable."""
    del self.compiled, self.state


def jax_step(config: ml_collections.ConfigDict, nets: TorchNetworks,
             batch: dict[str, np.ndarray]) -> tuple[JaxStep, dict]:
  """(the project's train step with the main phase only, its clipped Adam included, on the
  torch networks' weights; {'jax_trainable_params', 'jax_compile_s', 'xla_buffers_gib'})."""
  task = train_step.benchmark_task(config)
  rng = jax.random.PRNGKey(0)
  shapes = jax.eval_shape(task.init_variables, rng)
  template = jax.tree.map(lambda s: np.broadcast_to(np.zeros((), s.dtype), s.shape), shapes)
  (main,) = (p for p in loop.build_phases(task, shapes['params'], config.optim)
             if p.name == 'main')
  mesh = step_lib.DataParallel.create()
  state = jax.jit(lambda v: state_lib.create(v, {'main': main.tx}, rng),
                  out_shardings=mesh.replicated)(jax_variables(template, nets))
  jax_batch = mesh.shard_batch(batch)
  schedule = optim.schedule_from_config(config.optim, task.steps_per_epoch)
  start = time.perf_counter()
  compiled = mesh.jit_step(step_lib.make_train_step((main,), schedule)).lower(
      state, jax_batch).compile()
  compile_s = time.perf_counter() - start
  sizes = [leaf.size for m, leaf in zip(jax.tree.leaves(main.mask),
                                        jax.tree.leaves(shapes['params'])) if m]
  return JaxStep(compiled, state, jax_batch), {
      'jax_trainable_params': sum(sizes), 'jax_compile_s': round(compile_s, 1),
      'xla_buffers_gib': train_step.buffer_sizes_gib(compiled)}


# ------------------------------------------------------------------------------------ timing
def timed(step: Callable[[], float], steps: int) -> tuple[float, float]:
  """(median seconds of ``steps`` steps after a warm-up one, the warm-up step's loss)."""
  first_loss = step()
  times = []
  for _ in range(steps):
    start = time.perf_counter()
    step()
    times.append(time.perf_counter() - start)
  return statistics.median(times), first_loss


def _peak_rss_gib() -> float:
  return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)


def main(argv: Sequence[str] | None = None) -> dict:
  parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  parser.add_argument('--steps', type=int, default=3, help='timed steps after a warm-up (3)')
  parser.add_argument('--threads', type=int, default=None, help='torch intra-op threads')
  parser.add_argument('--remat', action='store_true',
                      help='rematerialise (JAX) / checkpoint (torch) the frozen transformer blocks')
  parser.add_argument('--fence', action='store_true', help='JAX: precision.gradient_fence')
  parser.add_argument('--tiny', action='store_true', help='the reduced model, for the test')
  args = parser.parse_args(argv)
  if args.steps < 1:
    parser.error('--steps must be at least 1')
  if args.threads:
    torch.set_num_threads(args.threads)
  command = ' '.join(['python', 'benchmarks/train_step_torch.py']
                     + list(sys.argv[1:] if argv is None else argv))
  print('command:', command, flush=True)

  config = step_config(args.tiny, args.remat, args.fence)
  batch = train_step.synthetic_batch(config, 1)
  torch.manual_seed(0)
  nets = TorchNetworks(config)
  run_jax, jax_figures = jax_step(config, nets, batch)
  print('JAX step compiled:', json.dumps(jax_figures), f'peak RSS {_peak_rss_gib()} GiB',
        flush=True)
  run_torch, trainable = torch_step(nets, config, batch)
  jax_s, jax_loss = timed(run_jax, args.steps)
  run_jax.release()  # the torch step runs without the JAX state beside it
  rss_after_jax = _peak_rss_gib()
  print(f'JAX step {jax_s:.3f} s; peak RSS {rss_after_jax} GiB', flush=True)
  torch_s, torch_loss = timed(run_torch, args.steps)
  # The DPT neck's first fusion layer has a residual unit that the forward pass never uses
  # (the JAX model omits it): count what the step gives a gradient.
  torch_trainable = sum(p.numel() for p in trainable if p.grad is not None)
  result = {
      'command': command, 'tiny': args.tiny, 'batch': 1,
      'frames': [config.data.height, config.data.width],
      'remat': args.remat, 'gradient_fence': args.fence, 'steps_timed': args.steps,
      'jax': jax.__version__, 'torch': torch.__version__, 'cpu_count': os.cpu_count(),
      'torch_threads': torch.get_num_threads(), 'xla_flags': os.environ.get('XLA_FLAGS', ''),
      'malloc': xla_cpu.malloc_library(),
      **jax_figures, 'jax_step_s': round(jax_s, 3),
      'torch_step_s': round(torch_s, 3), 'torch_over_jax': round(torch_s / jax_s, 3),
      'jax_first_loss': jax_loss, 'torch_first_loss': torch_loss,
      'torch_trainable_params': torch_trainable,
      'peak_rss_gib_after_jax': rss_after_jax, 'peak_rss_gib': _peak_rss_gib(),
  }
  print(f'torch step {torch_s:.3f} s; torch / JAX step time = {result["torch_over_jax"]} '
        '(above 1: JAX is faster)', flush=True)
  print(json.dumps(result), flush=True)
  return result


if __name__ == '__main__':
  main()
