"""A procedural endoscopy data set: a textured, folded tissue tube seen by a moving camera.

The embedded default and the test data of the project. Each sequence is a rigid, smoothly
curving tube (radius ~12 mm, haustra-like folds, lobed cross-section) with a periodic
tissue texture (fractal mucosa, darker vessels, yellowish fat, a wetness map), seen by a
pinhole camera with the SCARED intrinsics that moves smoothly down the tube while yawing,
pitching and rolling. The only light sits at the camera: Lambertian shading and a Blinn-Phong
highlight (the half vector equals the view direction for a co-located light) with
inverse-square falloff, then sRGB gamma. Rays are cast for all pixels at once in numpy
(sphere tracing, then Newton steps), so the default set renders in about a minute on 2 cores.

Written in the SCARED layout, so ``ScaredDataset`` reads it::

  <out>/datasetN/keyframe1/image_02/data/{n:010d}.png          frames, n = 1..F
  <out>/datasetN/keyframe1/image_02/data/groundtruth/depth{n-1:06d}.png
                                    depth along the optical axis, uint16, DEPTH_SCALE per mm
  <out>/datasetN/keyframe1/camera_poses.npz                     cam_to_world [F, 4, 4], mm
  <out>/splits/{train,val,test}_files.txt                       SCARED split lines
  <out>/splits/gt_depths.npz                                    test-split GT, key data [N, H, W]
  <out>/splits/test_files_sequence{k}.txt, gt_poses_sq{k}.npz   pose-test trajectories
  <out>/synthetic.json                                          what was generated

Conventions: OpenCV camera axes (x right, y down, z forward); pixel (x, y) is the ray through
image coordinates (x, y), as the training back-projection uses integer pixel indices;
millimetres everywhere. ``gt_poses_sq{k}.npz`` line n holds C_n⁻¹·C_{n+1}, the transform that
maps camera-(n+1) coordinates into camera n — what the pose network returns for
(view1 = frame n, view2 = frame n+1) (endofast3r_reference.md §3.6, datasets.md §2.6).

  python -m endofast3r_jax.data.synthetic --out DIR --sequences S --frames F [--seed N]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import pathlib
import time
from typing import Sequence

import cv2
import numpy as np

from endofast3r_jax.data import images
from endofast3r_jax.data import scared
from endofast3r_jax.data import splits as splits_lib
from endofast3r_jax.data.splits import SplitLine

DEPTH_SCALE = 100.0  # uint16 depth PNG units per mm (0.01 mm steps, up to 655 mm)
MAX_DEPTH = 150.0  # mm; farther surface is marked invalid (0) in the GT
LIPSCHITZ = 1.4  # bound on |d(ρ − r)/ds| / |d| for the tube parameters below
TEXEL = 0.1  # mm per texel along the tube
TEXTURE_SHAPE = (768, 4096)  # (around, along); around spans 2π
EVAL_STRIDE = 5  # val/test lines take every 5th frame of their sequences
METADATA = 'synthetic.json'
VERSION = 1


@dataclasses.dataclass(frozen=True)
class Tube:
  """The cavity: centre line c(z), radius r(z, θ) = R0 (1 + folds(z) + lobes(z, θ))."""
  radius: float
  centre_amp: np.ndarray  # [2, 2] (x/y, term) mm
  centre_freq: np.ndarray  # [2, 2] rad/mm
  centre_phase: np.ndarray  # [2, 2]
  fold_amp: float
  fold_period: float
  fold_phase: float
  lobe_amp: np.ndarray  # [2] for cross-section harmonics m = 2, 3
  lobe_twist: np.ndarray  # [2] rad/mm
  lobe_phase: np.ndarray  # [2]

  def centre(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    terms = [sum(self.centre_amp[a, k] * np.sin(self.centre_freq[a, k] * z + self.centre_phase[a, k])
                 for k in range(2)) for a in range(2)]
    return terms[0], terms[1]

  def wall(self, z: np.ndarray, theta: np.ndarray) -> np.ndarray:
    ridge = 0.5 + 0.5 * np.cos(2 * np.pi * z / self.fold_period + self.fold_phase)
    folds = -self.fold_amp * ridge * ridge
    lobes = sum(self.lobe_amp[i] * np.cos((i + 2) * theta + self.lobe_twist[i] * z
                                          + self.lobe_phase[i]) for i in range(2))
    return self.radius * (1.0 + folds + lobes)

  def signed(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ρ − r, θ) at points [..., 3]: negative inside the tube."""
    cx, cy = self.centre(p[..., 2])
    dx, dy = p[..., 0] - cx, p[..., 1] - cy
    theta = np.arctan2(dy, dx)
    return np.hypot(dx, dy) - self.wall(p[..., 2], theta), theta


def random_tube(rng: np.random.Generator) -> Tube:
  return Tube(
      radius=rng.uniform(10.0, 14.0),
      centre_amp=rng.uniform(3.0, 7.0, (2, 2)),
      centre_freq=rng.uniform(0.008, 0.02, (2, 2)),
      centre_phase=rng.uniform(0, 2 * np.pi, (2, 2)),
      fold_amp=rng.uniform(0.12, 0.2),
      fold_period=rng.uniform(14.0, 22.0),
      fold_phase=rng.uniform(0, np.pi),
      lobe_amp=rng.uniform(0.03, 0.07, 2),
      lobe_twist=rng.uniform(-0.03, 0.03, 2),
      lobe_phase=rng.uniform(0, 2 * np.pi, 2))


# ---------------------------------------------------------------- texture

def _fractal(rng: np.random.Generator, shape: tuple[int, int], beta: float,
             low_cut: float = 0.0, high_cut: float = 1.0) -> np.ndarray:
  """Periodic 1/f^beta noise (FFT synthesis), band-limited, normalised to zero mean, unit std."""
  fy = np.fft.fftfreq(shape[0])[:, None]
  fx = np.fft.rfftfreq(shape[1])[None, :]
  f = np.sqrt(fx ** 2 + fy ** 2)
  amplitude = np.where((f > low_cut) & (f < high_cut), np.maximum(f, 1e-4) ** (-beta / 2), 0.0)
  spectrum = amplitude * (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape))
  noise = np.fft.irfft2(spectrum, s=shape)
  return ((noise - noise.mean()) / (noise.std() + 1e-12)).astype(np.float32)


def make_texture(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """(albedo [A, L, 3] linear RGB, wetness [A, L]) over (around, along) the tube."""
  shape = TEXTURE_SHAPE
  base = _fractal(rng, shape, 2.2)
  detail = _fractal(rng, shape, 1.0, low_cut=0.05)
  cells = _fractal(rng, shape, 0.0, low_cut=0.02, high_cut=0.06)
  vessels = np.exp(-(_fractal(rng, shape, 2.0, high_cut=0.05) / 0.08) ** 2)
  capillaries = np.exp(-(_fractal(rng, shape, 1.5, low_cut=0.01, high_cut=0.15) / 0.1) ** 2)
  fat = np.clip(_fractal(rng, shape, 3.0) - 1.0, 0.0, 1.0)
  hue = rng.uniform(-0.04, 0.04, 3)
  mucosa = np.array([0.62, 0.20, 0.16]) + hue
  vessel = np.array([0.30, 0.04, 0.05])
  fat_colour = np.array([0.75, 0.55, 0.25])
  shade = 1.0 + 0.18 * base + 0.08 * detail + 0.06 * cells
  albedo = mucosa * shade[..., None]
  albedo = albedo * (1 - 0.8 * vessels[..., None]) + vessel * 0.8 * vessels[..., None]
  albedo = albedo * (1 - 0.4 * capillaries[..., None]) + vessel * 0.4 * capillaries[..., None]
  albedo = albedo * (1 - fat[..., None]) + fat_colour * fat[..., None]
  wetness = np.clip(0.5 + 0.4 * _fractal(rng, shape, 2.5), 0.0, 1.0)
  return np.clip(albedo, 0.0, 1.0).astype(np.float32), wetness.astype(np.float32)


def _pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
  """Mip levels that wrap around the tube (axis 0) and along it (axis 1, never reached)."""
  out = [image]
  for _ in range(levels - 1):
    padded = cv2.copyMakeBorder(out[-1], 4, 4, 4, 4, cv2.BORDER_WRAP)
    out.append(cv2.pyrDown(padded)[2:-2, 2:-2])
  return out


def _sample(pyramid: list[np.ndarray], around: np.ndarray, along: np.ndarray,
            lod: np.ndarray) -> np.ndarray:
  """Trilinear mip sampling at texel coordinates of level 0."""
  levels = []
  for level, image in enumerate(pyramid):
    scale = 0.5 ** level
    levels.append(cv2.remap(image, (along * scale - 0.5 * (1 - scale)).astype(np.float32),
                            (around * scale - 0.5 * (1 - scale)).astype(np.float32),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP))
  stack = np.stack(levels)
  lo = np.floor(lod).astype(np.int64)
  hi = np.minimum(lo + 1, len(pyramid) - 1)
  w = (lod - lo).reshape(lod.shape + (1,) * (stack.ndim - 3))
  rows, cols = np.indices(lod.shape)
  return stack[lo, rows, cols] * (1 - w) + stack[hi, rows, cols] * w


# ---------------------------------------------------------------- camera path

def _smooth(rng: np.random.Generator, t: np.ndarray, amp: float, periods: tuple[float, float],
            terms: int = 3) -> np.ndarray:
  """A sum of ``terms`` sinusoids with random periods (frames) in ``periods`` and phases."""
  period = rng.uniform(*periods, terms)
  phase = rng.uniform(0, 2 * np.pi, terms)
  weight = rng.uniform(0.5, 1.0, terms)
  signal = (weight[:, None] * np.sin(2 * np.pi * t[None] / period[:, None] + phase[:, None])).sum(0)
  return amp * signal / weight.sum()


def _rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
  """Rodrigues rotation matrices [N, 3, 3] about unit axes [N, 3]."""
  k = np.zeros(axis.shape[:-1] + (3, 3))
  k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
  k = k - np.swapaxes(k, -1, -2)
  a = angle[..., None, None]
  return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def camera_path(rng: np.random.Generator, tube: Tube, frames: int) -> np.ndarray:
  """Smooth camera-to-world poses [F, 4, 4]: forward ~0.6 mm/frame with sway, yaw, pitch, roll."""
  t = np.arange(frames, dtype=np.float64)
  speed = rng.uniform(0.45, 0.75)
  z = 10.0 + speed * t + _smooth(rng, t, 3.0, (60, 160))
  cx, cy = tube.centre(z)
  sway = 0.25 * tube.radius
  position = np.stack([cx + _smooth(rng, t, sway, (50, 140)),
                       cy + _smooth(rng, t, sway, (50, 140)), z], -1)
  # Look down the local tangent of the centre line, then yaw and pitch towards the walls.
  eps = 1e-3
  tx = (np.array(tube.centre(z + eps)) - np.array(tube.centre(z - eps))) / (2 * eps)
  forward = np.stack([tx[0], tx[1], np.ones_like(z)], -1)
  forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
  yaw = _smooth(rng, t, np.deg2rad(28), (70, 180))
  pitch = _smooth(rng, t, np.deg2rad(22), (70, 180))
  roll = _smooth(rng, t, np.deg2rad(40), (150, 300)) + rng.uniform(0, 2 * np.pi)
  x_axis = np.cross(np.array([0.0, 1.0, 0.0]), forward)
  x_axis /= np.linalg.norm(x_axis, axis=-1, keepdims=True)
  y_axis = np.cross(forward, x_axis)
  basis = np.stack([x_axis, y_axis, forward], -1)  # columns: camera axes in the world
  local = (_rotation(np.tile([0.0, 1.0, 0.0], (frames, 1)), yaw)
           @ _rotation(np.tile([1.0, 0.0, 0.0], (frames, 1)), pitch)
           @ _rotation(np.tile([0.0, 0.0, 1.0], (frames, 1)), roll))
  poses = np.tile(np.eye(4), (frames, 1, 1))
  poses[:, :3, :3] = basis @ local
  poses[:, :3, 3] = position
  return poses


# ---------------------------------------------------------------- rendering

def _trace(tube: Tube, origin: np.ndarray, rays: np.ndarray, s: np.ndarray, sphere_steps: int,
           newton_steps: int) -> np.ndarray:
  """Sphere tracing from ``s`` (conservative: the step never crosses the wall while the
  Lipschitz bound holds), then Newton steps on the radial distance along the ray."""
  step_scale = 1.0 / (LIPSCHITZ * np.linalg.norm(rays, axis=-1))
  for _ in range(sphere_steps):
    f, _ = tube.signed(origin + s[:, None] * rays)
    s = s - f * step_scale
  h = 1e-2
  for _ in range(newton_steps):
    f, _ = tube.signed(origin + s[:, None] * rays)
    f2, _ = tube.signed(origin + (s + h)[:, None] * rays)
    slope = (f2 - f) / h
    step = np.where(slope > 1e-3, -f / np.maximum(slope, 1e-3), -f * step_scale)
    s = s + np.clip(step, -10.0, 10.0)
  return s


def cast(tube: Tube, origin: np.ndarray, rays: np.ndarray, height: int, width: int,
         coarse: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """First wall hit of the rays o + s·d of an image ([H·W, 3], s = depth when d_cam,z = 1).

  Coarse to fine: every ``coarse``-th pixel is traced from the camera; each full-resolution
  ray then starts from 0.9 × the smallest coarse hit around it and is traced a few more
  steps. Returns (s [N], θ at the hit [N], converged [N] bool).
  """
  grid = rays.reshape(height, width, 3)[::coarse, ::coarse]
  hc, wc = grid.shape[:2]
  s = _trace(tube, origin, grid.reshape(-1, 3), np.zeros(hc * wc, rays.dtype), 40, 4)
  s = np.clip(s, 0.0, 2 * MAX_DEPTH).reshape(hc, wc).astype(np.float32)
  s = cv2.erode(s, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
  start = cv2.resize(s, (width, height), interpolation=cv2.INTER_NEAREST).reshape(-1)
  s = _trace(tube, origin, rays, 0.9 * start.astype(rays.dtype), 6, 3)
  f, theta = tube.signed(origin + s[:, None] * rays)
  return s, theta, (np.abs(f) < 2e-2) & (s > 0)


def render(tube: Tube, albedo: list[np.ndarray], wetness: list[np.ndarray], pose: np.ndarray,
           k: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
  """(RGB float32 [H, W, 3] in [0, 1], depth float32 [H, W] mm with 0 = invalid)."""
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
  pixels = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3)
  rays_cam = pixels @ np.linalg.inv(k).T  # z = 1: the ray parameter is the depth
  rays = rays_cam @ pose[:3, :3].T
  origin = pose[:3, 3]
  depth, theta, valid = cast(tube, origin, rays, height, width)
  points = (origin + depth[:, None] * rays).reshape(height, width, 3)
  view = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
  distance = depth * np.linalg.norm(rays_cam, axis=-1)
  # Normals from screen-space derivatives of the hit points, facing the camera.
  normal = np.cross(np.gradient(points, axis=1), np.gradient(points, axis=0)).reshape(-1, 3)
  normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
  cos = np.abs((normal * view).sum(-1))
  # Texture coordinates: around = θ on the full circle, along = z; footprint picks the mip.
  around = ((theta / (2 * np.pi)) % 1.0) * TEXTURE_SHAPE[0]
  along = points[..., 2].reshape(-1) / TEXEL
  footprint = distance / (k[0, 0] * np.maximum(cos, 0.25)) / TEXEL
  lod = np.clip(np.log2(np.maximum(footprint, 1.0)), 0, len(albedo) - 1)
  shape = (height, width)
  colour = _sample(albedo, around.reshape(shape), along.reshape(shape), lod.reshape(shape))
  wet = _sample(wetness, around.reshape(shape), along.reshape(shape), lod.reshape(shape))
  cos, distance = cos.reshape(shape), distance.reshape(shape)
  falloff = (14.0 / np.maximum(distance, 1.0)) ** 2
  specular = 0.6 * wet * cos ** 60
  radiance = (colour * (0.03 + 0.97 * cos)[..., None] + specular[..., None]) * falloff[..., None]
  rgb = np.clip(radiance, 0.0, 1.0) ** (1 / 2.2)
  depth = depth.reshape(shape)
  depth = np.where(valid.reshape(shape) & (depth < MAX_DEPTH), depth, 0.0)
  return rgb.astype(np.float32), depth.astype(np.float32)


# ---------------------------------------------------------------- writing

def sequence_folder(index: int) -> str:
  """The SCARED-style folder of 1-based sequence ``index``."""
  return f'dataset{index}/keyframe1'


def depth_path(root: str | os.PathLike[str], folder: str, frame: int) -> pathlib.Path:
  """The GT depth PNG of 1-based frame ``frame`` (0-based name, like SCARED's tiffs)."""
  return (pathlib.Path(root) / folder / 'image_02' / 'data' / 'groundtruth'
          / f'depth{frame - 1:06d}.png')


def poses_path(root: str | os.PathLike[str], folder: str) -> pathlib.Path:
  return pathlib.Path(root) / folder / 'camera_poses.npz'


def _render_sequence(out: str, index: int, frames: int, seed: int, height: int,
                     width: int) -> None:
  rng = np.random.default_rng([seed, index])
  tube = random_tube(rng)
  albedo, wetness = make_texture(rng)
  albedo_mips, wet_mips = _pyramid(albedo, 5), _pyramid(wetness, 5)
  poses = camera_path(rng, tube, frames)
  k, _ = scared.intrinsics(height, width)
  folder = sequence_folder(index)
  for n in range(1, frames + 1):
    rgb, depth = render(tube, albedo_mips, wet_mips, poses[n - 1], k.astype(np.float64),
                        height, width)
    path = scared.image_path(out, folder, n)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    dpath = depth_path(out, folder, n)
    dpath.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dpath), np.round(depth * DEPTH_SCALE).astype(np.uint16))
  np.savez(poses_path(out, folder), cam_to_world=poses)


def relative_poses(cam_to_world: np.ndarray) -> np.ndarray:
  """G_n = C_n⁻¹·C_{n+1} [F−1, 4, 4] float32: maps camera n+1 coordinates into camera n."""
  return (np.linalg.inv(cam_to_world[:-1]) @ cam_to_world[1:]).astype(np.float32)


def split_roles(sequences: int) -> dict[str, list[int]]:
  """Sequence indices per role: the last is test, the one before val, the rest train.

  With fewer than 3 sequences every role uses all of them (a smoke-test set).
  """
  if sequences < 3:
    every = list(range(1, sequences + 1))
    return {'train': every, 'val': every, 'test': every}
  return {'train': list(range(1, sequences - 1)), 'val': [sequences - 1], 'test': [sequences]}


def _write_splits(out: pathlib.Path, sequences: int, frames: int) -> dict[str, int]:
  roles = split_roles(sequences)
  inner = range(2, frames)  # lines need frames n - 1 and n + 1
  stride = EVAL_STRIDE if frames > 10 * EVAL_STRIDE else 1
  lines = {
      'train': [(sequence_folder(s), n, 'l') for s in roles['train'] for n in inner],
      'val': [(sequence_folder(s), n, 'l') for s in roles['val'] for n in inner[::stride]],
      'test': [(sequence_folder(s), n, 'l') for s in roles['test'] for n in inner[::stride]],
  }
  split_dir = out / 'splits'
  for role, rows in lines.items():
    splits_lib.write_split(split_dir / f'{role}_files.txt', rows)
  # Pose trajectories: the test sequences, then the val ones (SCARED's "sequence1/2").
  pose_sequences = list(dict.fromkeys(roles['test'] + roles['val']))
  for k, s in enumerate(pose_sequences, start=1):
    folder = sequence_folder(s)
    splits_lib.write_split(split_dir / f'test_files_sequence{k}.txt',
                           [(folder, n, 'l') for n in range(1, frames)])
    poses = np.load(poses_path(out, folder))['cam_to_world']
    np.savez(split_dir / f'gt_poses_sq{k}.npz', data=relative_poses(poses))
  test = splits_lib.read_split(split_dir / 'test_files.txt')
  depths = np.stack([read_depth(out, line) for line in test])
  np.savez_compressed(split_dir / 'gt_depths.npz', data=depths)
  return {role: len(rows) for role, rows in lines.items()} | {'pose_sequences': len(pose_sequences)}


def generate(out_dir: str | os.PathLike[str], sequences: int, frames: int, seed: int,
             height: int = 256, width: int = 320, workers: int | None = None) -> dict:
  """Renders ``sequences`` × ``frames`` frames into ``out_dir``; returns the metadata written."""
  if sequences < 1 or frames < 3:
    raise ValueError(f'need at least 1 sequence of 3 frames, got {sequences} x {frames}')
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  workers = workers or min(sequences, os.cpu_count() or 1)
  args = [(str(out), s, frames, seed, height, width) for s in range(1, sequences + 1)]
  if workers > 1:
    with concurrent.futures.ProcessPoolExecutor(workers) as pool:
      list(pool.map(_render_sequence, *zip(*args)))
  else:
    for a in args:
      _render_sequence(*a)
  counts = _write_splits(out, sequences, frames)
  meta = {'version': VERSION, 'sequences': sequences, 'frames': frames, 'seed': seed,
          'height': height, 'width': width, 'depth_scale': DEPTH_SCALE, 'units': 'mm',
          'roles': split_roles(sequences), 'lines': counts}
  (out / METADATA).write_text(json.dumps(meta, indent=2))
  return meta


def is_generated(root: str | os.PathLike[str]) -> bool:
  return (pathlib.Path(root) / METADATA).is_file()


def ensure(data_cfg) -> pathlib.Path:
  """Generates ``data_cfg.synthetic`` into ``data_cfg.root`` unless it already holds a set."""
  root = pathlib.Path(data_cfg.root)
  if not is_generated(root):
    s = data_cfg.synthetic
    generate(root, s.sequences, s.frames, s.seed, data_cfg.height, data_cfg.width)
  return root


# ---------------------------------------------------------------- reading (ScaredDataset hooks)

def read_depth(root: str | os.PathLike[str], line: SplitLine) -> np.ndarray:
  """The GT depth of a line's frame, float32 [H, W] mm (0 = invalid)."""
  return images.read_uint16_depth(depth_path(root, line.folder, line.frame), DEPTH_SCALE,
                                  line.where)


def depth_fn(root: str | os.PathLike[str]):
  return lambda line: read_depth(root, line)


def pose_fn(root: str | os.PathLike[str]):
  """``pose_gt[i] = C_{n+f_i}⁻¹·C_n``: maps frame-0 camera points into frame f_i (cam_T_cam)."""
  cache: dict[str, np.ndarray] = {}

  def poses(line: SplitLine, frame_ids: Sequence[int]) -> np.ndarray:
    if line.folder not in cache:
      path = poses_path(root, line.folder)
      try:
        cache[line.folder] = np.load(path)['cam_to_world']
      except (OSError, KeyError, ValueError) as e:
        raise scared.DataError(f'{path}: cannot read cam_to_world (split line {line.where}): '
                               f'{e}') from e
    c = cache[line.folder]
    centre = c[line.frame - 1]
    return np.stack([np.linalg.inv(c[line.frame + f - 1]) @ centre
                     for f in frame_ids]).astype(np.float32)
  return poses


def main(argv: Sequence[str] | None = None) -> None:
  parser = argparse.ArgumentParser(
      prog='python -m endofast3r_jax.data.synthetic',
      description='Render the synthetic endoscopy data set in the SCARED layout.')
  parser.add_argument('--out', required=True, help='output folder (created)')
  parser.add_argument('--sequences', type=int, default=3, help='number of sequences (3)')
  parser.add_argument('--frames', type=int, default=200, help='frames per sequence (200)')
  parser.add_argument('--seed', type=int, default=0, help='random seed (0)')
  parser.add_argument('--height', type=int, default=256)
  parser.add_argument('--width', type=int, default=320)
  parser.add_argument('--workers', type=int, default=None,
                      help='processes (default: one per sequence, at most the CPU count)')
  args = parser.parse_args(argv)
  start = time.perf_counter()
  meta = generate(args.out, args.sequences, args.frames, args.seed, args.height, args.width,
                  args.workers)
  print(f'wrote {args.sequences} x {args.frames} frames of {args.height}x{args.width} to '
        f'{args.out} in {time.perf_counter() - start:.1f} s; lines {meta["lines"]}')


if __name__ == '__main__':
  main()
