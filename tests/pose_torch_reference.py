"""PyTorch reference for the pose tests and benchmark: mini-dust3r's CroCo blocks plus a torch head.

The encoder/decoder blocks and RoPE2D are mini-dust3r's (byte-identical to naver/croco). They are
loaded from their files directly, because ``import mini_dust3r`` pulls in beartype, gradio and
friends. The Reloc3r wiring (shared encoder, symmetric decoder) and both pose heads are written
here from models.md §B and endofast3r_reference.md §3.3, independently of the JAX code.
State-dict keys follow the Reloc3r checkpoints (models.md Appendix 2).
"""

from __future__ import annotations

import contextlib
import functools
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
