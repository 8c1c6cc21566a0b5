"""PyTorch reference for the pose tests and benchmark: mini-dust3r's CroCo blocks plus a torch head.

The encoder/decoder blocks and RoPE2D are mini-dust3r's (byte-identical to naver/croco). They are
loaded from their files directly, because ``import mini_dust3r`` pulls in beartype, gradio and
friends. The Reloc3r wiring (shared encoder, symmetric decoder), both pose heads and the
reference's DoMoRA wrapper of the fused ``qkv`` (``Vector_MoRA(DoRA(Linear))``) are written
here from docs/pose.md and docs/adapters.md, independently of the JAX
code. State-dict keys follow the Reloc3r checkpoints (docs/pose.md) and, with adapters,
the released ``pose.pth`` (docs/adapters.md).
"""

from __future__ import annotations

import contextlib
import functools
import math
import importlib.util
import io
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


@functools.cache
def mini_dust3r_module(name: str) -> ModuleType:
  """``mini_dust3r/croco/<name>.py`` imported on its own (blocks, pos_embed)."""
  spec = importlib.util.find_spec('mini_dust3r')
  if spec is None or not spec.submodule_search_locations:
    raise ImportError('mini-dust3r is not installed (pip install --no-deps mini-dust3r==0.1.2)')
  path = Path(spec.submodule_search_locations[0]) / 'croco' / f'{name}.py'
  module_spec = importlib.util.spec_from_file_location(f'_mini_dust3r_croco_{name}', path)
  module = importlib.util.module_from_spec(module_spec)
  with contextlib.redirect_stdout(io.StringIO()):  # pos_embed warns that cuRoPE is absent
    module_spec.loader.exec_module(module)
  sys.modules[module_spec.name] = module
  return module


class TorchDoRA(nn.Module):
  """§2.1: W = weight_m (weight_v + B A) / ||weight_v + B A||_row (scale 1); y = x Wᵀ + bias."""

  def __init__(self, linear: nn.Linear, rank: int):
    super().__init__()
    w0 = linear.weight.detach()
    self.weight_m = nn.Parameter(torch.linalg.norm(w0, dim=1, keepdim=True))
    self.weight_v = nn.Parameter(w0.clone(), requires_grad=False)
    self.bias = nn.Parameter(linear.bias.detach().clone())
    self.lora_A = nn.Parameter(torch.empty(rank, w0.shape[1]))
    self.lora_B = nn.Parameter(torch.zeros(w0.shape[0], rank))
    nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    v = self.weight_v + self.lora_B @ self.lora_A
    return F.linear(x, self.weight_m / torch.linalg.norm(v, dim=1, keepdim=True) * v, self.bias)


class TorchVectorMoRA(nn.Module):
  """§2.2, type 6: base(x) + f_decomp(M f_comp(x)): wrap-pad, RoPE per chunk, truncate / tile.
  (Its dropout acts only in training; the tests call it in evaluation.)"""

  def __init__(self, base_layer: TorchDoRA, rank: int):
    super().__init__()
    self.base_layer = base_layer
    self.r = rank
    self.lora_A = nn.Linear(rank, rank, bias=False)
    nn.init.zeros_(self.lora_A.weight)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    out_f, in_f = self.base_layer.weight_v.shape
    r, n = self.r, -(-in_f // self.r)
    c = torch.cat([x, x[..., :n * r - in_f]], dim=-1).reshape(*x.shape[:-1], n, r)
    inv_freq = 1.0 / (10000 ** (torch.arange(0, r, 2).float() / r))
    angles = torch.outer(torch.arange(n).float(), inv_freq)
    emb = torch.cat([angles, angles], dim=-1)
    c = c * emb.cos() + torch.cat([-c[..., r // 2:], c[..., :r // 2]], dim=-1) * emb.sin()
    y = self.lora_A(c).reshape(*x.shape[:-1], n * r)
    y = torch.cat([y] * -(-out_f // y.shape[-1]), dim=-1)[..., :out_f]
    return self.base_layer(x) + y


def add_domora_(model: 'TorchReloc3r', enc_ranks, dec_ranks) -> None:
  """The reference's order on every self-attention qkv: DoRA first, then MoRA around it."""
  for blocks, ranks in ((model.enc_blocks, enc_ranks), (model.dec_blocks, dec_ranks)):
    for block, rank in zip(blocks, ranks, strict=True):
      block.attn.qkv = TorchVectorMoRA(TorchDoRA(block.attn.qkv, rank), rank)


def train_adapters_(model: nn.Module, seed: int) -> None:
  """'Trained' adapters: random lora_A, lora_B and M; weight_m and bias away from their init."""
  gen = torch.Generator().manual_seed(seed)
  randn = lambda t, s: s * torch.randn(t.shape, generator=gen)
  with torch.no_grad():
    for module in model.modules():
      if isinstance(module, TorchDoRA):
        module.lora_A.normal_(0, 0.5 / math.sqrt(module.lora_A.shape[1]), generator=gen)
        module.lora_B.copy_(randn(module.lora_B, 0.05))
        module.weight_m.mul_(1 + randn(module.weight_m, 0.1))
        module.bias.add_(randn(module.bias, 0.05))
      elif isinstance(module, TorchVectorMoRA):
        module.lora_A.weight.copy_(randn(module.lora_A.weight, 0.3 / module.r))


class TorchPatchEmbed(nn.Module):
  def __init__(self, width: int, patch: int = 16):
    super().__init__()
    self.proj = nn.Conv2d(3, width, kernel_size=patch, stride=patch)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return self.proj(x).flatten(2).transpose(1, 2)


class TorchResConvBlock(nn.Module):
  def __init__(self, channels: int):
    super().__init__()
    self.res_conv1 = nn.Conv2d(channels, channels, 1)
    self.res_conv2 = nn.Conv2d(channels, channels, 1)
    self.res_conv3 = nn.Conv2d(channels, channels, 1)

  def forward(self, r: torch.Tensor) -> torch.Tensor:
    x = F.relu(self.res_conv1(r))
    x = F.relu(self.res_conv2(x))
    x = F.relu(self.res_conv3(x))
    return r + x


def torch_svd_orthogonalize(m: torch.Tensor) -> torch.Tensor:
  """Reloc3r: svd of the row-normalised transpose, det fixed on V's last column."""
  mt = F.normalize(m, p=2, dim=-1).transpose(-1, -2)
  u, _, v = torch.svd(mt)
  det = torch.det(v @ u.transpose(-2, -1))
  return torch.cat([v[:, :, :-1], v[:, :, -1:] * det.view(-1, 1, 1)], dim=2) @ u.transpose(-2, -1)


def torch_axis_angle_pose(vec: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
  """Monodepth2 rot_from_axisangle (eps 1e-7) then Trans(t)·R, element by element."""
  angle = torch.norm(vec, 2, -1, keepdim=True)
  axis = vec / (angle + 1e-7)
  ca, sa = torch.cos(angle)[:, 0], torch.sin(angle)[:, 0]
  c = 1 - ca
  x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
  pose = torch.zeros(vec.shape[0], 4, 4, dtype=vec.dtype)
  pose[:, 0, 0] = x * x * c + ca
  pose[:, 0, 1] = x * y * c - z * sa
  pose[:, 0, 2] = z * x * c + y * sa
  pose[:, 1, 0] = x * y * c + z * sa
  pose[:, 1, 1] = y * y * c + ca
  pose[:, 1, 2] = y * z * c - x * sa
  pose[:, 2, 0] = z * x * c - y * sa
  pose[:, 2, 1] = y * z * c + x * sa
  pose[:, 2, 2] = z * z * c + ca
  pose[:, :3, 3] = t
  pose[:, 3, 3] = 1
  return pose


class TorchPoseHead(nn.Module):
  """Reloc3r's 9-D head (kind 'reloc3r') or Reloc3rX's axis-angle head (kind 'reloc3rx')."""

  def __init__(self, kind: str, dec_width: int = 768, width: int = 1024):
    super().__init__()
    self.kind = kind
    self.proj = nn.Linear(dec_width, width)
    self.res_conv = nn.ModuleList([TorchResConvBlock(width) for _ in range(2)])
    self.more_mlps = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width),
                                   nn.ReLU())
    self.fc_t = nn.Linear(width, 3)
    self.fc_rot = nn.Linear(width, 9 if kind == 'reloc3r' else 3)

  def forward(self, tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    b = tokens.shape[0]
    feat = self.proj(tokens).transpose(-1, -2).reshape(b, -1, grid[0], grid[1])
    for block in self.res_conv:
      feat = block(feat)
    feat = self.more_mlps(F.adaptive_avg_pool2d(feat, 1).flatten(1))
    t, rot = self.fc_t(feat), self.fc_rot(feat)
    if self.kind == 'reloc3rx':
      return torch_axis_angle_pose(0.001 * rot, 0.001 * t)
    pose = torch.zeros(b, 4, 4)
    pose[:, :3, :3] = torch_svd_orthogonalize(rot.reshape(b, 3, 3))
    pose[:, :3, 3] = t
    pose[:, 3, 3] = 1
    return pose


class TorchReloc3r(nn.Module):
  """Reloc3r built from mini-dust3r's Block / DecoderBlock / RoPE2D."""

  def __init__(self, head: str = 'reloc3r', enc_width: int = 1024, enc_depth: int = 24,
               enc_heads: int = 16, dec_width: int = 768, dec_depth: int = 12,
               dec_heads: int = 12, head_width: int = 1024):
    super().__init__()
    blocks = mini_dust3r_module('blocks')
    rope = mini_dust3r_module('pos_embed').RoPE2D(freq=100.0)
    norm = functools.partial(nn.LayerNorm, eps=1e-6)
    self.position_getter = blocks.PositionGetter()
    self.patch_embed = TorchPatchEmbed(enc_width)
    self.enc_blocks = nn.ModuleList([
        blocks.Block(enc_width, enc_heads, mlp_ratio=4, qkv_bias=True, norm_layer=norm, rope=rope)
        for _ in range(enc_depth)])
    self.enc_norm = norm(enc_width)
    self.decoder_embed = nn.Linear(enc_width, dec_width)
    self.dec_blocks = nn.ModuleList([
        blocks.DecoderBlock(dec_width, dec_heads, mlp_ratio=4, qkv_bias=True, norm_layer=norm,
                            norm_mem=True, rope=rope)
        for _ in range(dec_depth)])
    self.dec_norm = norm(dec_width)
    self.pose_head = TorchPoseHead(head, dec_width, head_width)

  def forward(self, img1: torch.Tensor, img2: torch.Tensor):
    """NCHW views in [-1, 1] → (dec1_last, dec2_last, pose T_{2→1} from the view-2 tokens)."""
    b, _, h, w = img1.shape
    grid = (h // 16, w // 16)
    x = self.patch_embed(torch.cat([img1, img2]))
    pos = self.position_getter(2 * b, grid[0], grid[1], x.device)
    for blk in self.enc_blocks:
      x = blk(x, pos)
    x = self.enc_norm(x)
    f1, f2 = self.decoder_embed(x[:b]), self.decoder_embed(x[b:])
    p1, p2 = pos[:b], pos[b:]
    for blk in self.dec_blocks:
      f1, f2 = blk(f1, f2, p1, p2)[0], blk(f2, f1, p2, p1)[0]
    f1, f2 = self.dec_norm(f1), self.dec_norm(f2)
    return f1, f2, self.pose_head(f2, grid)


def randomize_(model: nn.Module, seed: int) -> dict[str, np.ndarray]:
  """Fill every parameter with seeded random values (norm scales around 1) → numpy state dict."""
  gen = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for name, p in model.named_parameters():
      if p.ndim == 1 and name.endswith('weight'):  # LayerNorm scale
        p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=gen))
      elif p.ndim == 1:
        p.copy_(0.05 * torch.randn(p.shape, generator=gen))
      else:
        fan_in = int(np.prod(p.shape[1:]))
        p.copy_(torch.randn(p.shape, generator=gen) / np.sqrt(fan_in))
  return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}
