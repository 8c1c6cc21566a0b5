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
import functools
import json
import multiprocessing
import os
import pathlib
import time
from typing import Sequence

import cv2
import numpy as np
import scipy.fft

from endofast3r_jax.data import images
from endofast3r_jax.data import scared
from endofast3r_jax.data import splits as splits_lib
from endofast3r_jax.data.errors import DataError
from endofast3r_jax.data.splits import SplitLine

DEPTH_SCALE = 100.0  # uint16 depth PNG units per mm (0.01 mm steps, up to 655 mm)
MAX_DEPTH = 150.0  # mm; farther surface is marked invalid (0) in the GT
TABLE_STEP = 0.005  # mm between tabulated z samples of the tube
CONVERGED = 2e-2  # mm of radial distance that counts as on the wall
LIGHT_DISTANCE = 13.0  # mm at which a wall facing the light is exposed at 1.0
MIN_STEP = 0.25  # mm, the fallback march's smallest step
LIPSCHITZ = 1.4  # bound on |d(ρ − r)/ds| / |d| for the tube parameters below
TEXEL = 0.1  # mm per texel along the tube
TEXTURE_AROUND = 768  # texels around the tube (the full 2π)
EVAL_STRIDE = 5  # val/test lines take every 5th frame of their sequences
METADATA = 'synthetic.json'
VERSION = 2  # 2: SCARED's per-frame rotation (1 turned ~4x faster)


@dataclasses.dataclass(frozen=True)
class Tube:
  """The cavity: centre line c(z), radius r(z, θ) = R0 (1 + folds(z) + lobes(z, θ)).

  folds(z) = −A ((1 + cos(2πz/P + φ)) / 2)² and lobes = Σ_{m=2,3} a_m cos(mθ + κ_m z + ψ_m).
  The z-dependent terms are tabulated every ``TABLE_STEP`` mm, so one evaluation costs a
  gather and a dozen element-wise operations.
  """
  radius: float
  centre_amp: tuple[tuple[float, float], tuple[float, float]]  # (x/y, term), mm
  centre_freq: tuple[tuple[float, float], tuple[float, float]]  # rad/mm
  centre_phase: tuple[tuple[float, float], tuple[float, float]]
  fold_amp: float
  fold_period: float
  fold_phase: float
  lobe_amp: tuple[float, float]  # cross-section harmonics m = 2, 3
  lobe_twist: tuple[float, float]  # rad/mm
  lobe_phase: tuple[float, float]
  z_range: tuple[float, float] = (-400.0, 800.0)

  def centre(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, f, p = (np.asarray(v) for v in (self.centre_amp, self.centre_freq, self.centre_phase))
    z = np.asarray(z, np.float64)[..., None]
    return tuple((a[i] * np.sin(f[i] * z + p[i])).sum(-1) for i in range(2))

  @functools.cached_property
  def table(self) -> np.ndarray:
    """[N, 7] float32 over z: cx, cy, folds, cos ψ2, sin ψ2, cos ψ3, sin ψ3."""
    z = np.arange(self.z_range[0], self.z_range[1] + TABLE_STEP, TABLE_STEP)
    cx, cy = self.centre(z)
    ridge = 0.5 + 0.5 * np.cos(2 * np.pi * z / self.fold_period + self.fold_phase)
    psi = [np.asarray(self.lobe_twist)[i] * z + self.lobe_phase[i] for i in range(2)]
    return np.stack([cx, cy, -self.fold_amp * ridge ** 2, np.cos(psi[0]), np.sin(psi[0]),
                     np.cos(psi[1]), np.sin(psi[1])], -1).astype(np.float32)

  def _rows(self, z: np.ndarray) -> np.ndarray:
    # Nearest tabulated sample: at TABLE_STEP the interpolation error is far below CONVERGED.
    i = np.rint((z - np.float32(self.z_range[0])) * np.float32(1 / TABLE_STEP)).astype(np.int32)
    return self.table[np.clip(i, 0, len(self.table) - 1)]

  def signed(self, p: np.ndarray) -> np.ndarray:
    """ρ − r(z, θ) at points [..., 3]: negative inside the tube (a radial distance, mm)."""
    row = self._rows(p[..., 2])
    dx, dy = p[..., 0] - row[..., 0], p[..., 1] - row[..., 1]
    rho = np.sqrt(dx * dx + dy * dy) + np.float32(1e-6)
    c, s = dx / rho, dy / rho
    cos2, sin2 = c * c - s * s, 2 * c * s
    cos3, sin3 = c * (4 * c * c - 3), s * (3 - 4 * s * s)
    lobes = (np.float32(self.lobe_amp[0]) * (cos2 * row[..., 3] - sin2 * row[..., 4])
             + np.float32(self.lobe_amp[1]) * (cos3 * row[..., 5] - sin3 * row[..., 6]))
    return rho - np.float32(self.radius) * (1 + row[..., 2] + lobes)

  def angle(self, p: np.ndarray) -> np.ndarray:
    """θ of points [..., 3] around the centre line."""
    row = self._rows(p[..., 2])
    return np.arctan2(p[..., 1] - row[..., 1], p[..., 0] - row[..., 0])


def random_tube(rng: np.random.Generator, length: float) -> Tube:
  """A random tube long enough for a camera travelling ``length`` mm (and looking 300 mm on)."""
  pair = lambda lo, hi: tuple(tuple(float(v) for v in row) for row in rng.uniform(lo, hi, (2, 2)))
  return Tube(
      radius=float(rng.uniform(10.0, 14.0)),
      centre_amp=pair(3.0, 7.0),
      centre_freq=pair(0.008, 0.02),
      centre_phase=pair(0, 2 * np.pi),
      fold_amp=float(rng.uniform(0.12, 0.2)),
      fold_period=float(rng.uniform(14.0, 22.0)),
      fold_phase=float(rng.uniform(0, np.pi)),
      lobe_amp=tuple(float(v) for v in rng.uniform(0.03, 0.07, 2)),
      lobe_twist=tuple(float(v) for v in rng.uniform(-0.03, 0.03, 2)),
      lobe_phase=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 2)),
      z_range=(-400.0, float(length) + 400.0))


# ---------------------------------------------------------------- texture

def _fractal(rng: np.random.Generator, shape: tuple[int, int], beta: float,
             low_cut: float = 0.0, high_cut: float = 1.0) -> np.ndarray:
  """Periodic 1/f^beta noise (FFT synthesis), band-limited, normalised to zero mean, unit std."""
  fy = np.fft.fftfreq(shape[0])[:, None]
  fx = np.fft.rfftfreq(shape[1])[None, :]
  f = np.sqrt(fx ** 2 + fy ** 2)
  amplitude = np.where((f > low_cut) & (f < high_cut), np.maximum(f, 1e-4) ** (-beta / 2), 0.0)
  spectrum = amplitude * (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape))
  noise = scipy.fft.irfft2(spectrum.astype(np.complex64), s=shape, workers=1)
  return ((noise - noise.mean()) / (noise.std() + 1e-12)).astype(np.float32)


def make_texture(rng: np.random.Generator, along: int) -> tuple[np.ndarray, np.ndarray]:
  """(albedo [A, L, 3] linear RGB, wetness [A, L]) over (around, along) the tube.

  Periodic both ways (FFT synthesis): no seam around the tube, and it repeats every
  ``along × TEXEL`` mm down the tube.
  """
  shape = (TEXTURE_AROUND, along)
  base = _fractal(rng, shape, 2.2)
  detail = _fractal(rng, shape, 1.0, low_cut=0.05)
  cells = _fractal(rng, shape, 0.0, low_cut=0.02, high_cut=0.06)
  vessels = np.exp(-(_fractal(rng, shape, 2.0, high_cut=0.05) / 0.08) ** 2)
  capillaries = np.exp(-(_fractal(rng, shape, 1.5, low_cut=0.01, high_cut=0.15) / 0.1) ** 2)
  fat = 0.7 * np.clip(_fractal(rng, shape, 3.0) - 1.2, 0.0, 1.0)
  hue = rng.uniform(-0.04, 0.04, 3)
  mucosa = np.array([0.70, 0.13, 0.09]) + hue
  vessel = np.array([0.30, 0.02, 0.03])
  fat_colour = np.array([0.75, 0.45, 0.15])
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
  # Amplitudes for SCARED's angular rate: its pose-test trajectories turn by a median 0.0032 and
  # 0.0035 rad per frame (gt_poses_sq{1,2}); these give ~0.0045 (version 1 turned 4x faster).
  yaw = _smooth(rng, t, np.deg2rad(7), (70, 180))
  pitch = _smooth(rng, t, np.deg2rad(5.5), (70, 180))
  roll = _smooth(rng, t, np.deg2rad(10), (150, 300)) + rng.uniform(0, 2 * np.pi)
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
           secant_steps: int) -> tuple[np.ndarray, np.ndarray]:
  """Sphere tracing from ``s`` (conservative: a step never crosses the wall while the
  Lipschitz bound holds), then secant steps on the radial distance along the ray.

  Returns (s, residual ρ − r at s).
  """
  step_scale = 1.0 / (LIPSCHITZ * np.linalg.norm(rays, axis=-1))
  prev_s = prev_f = None
  for _ in range(sphere_steps):
    f = tube.signed(origin + s[:, None] * rays)
    prev_s, prev_f, s = s, f, s - f * step_scale
  f = tube.signed(origin + s[:, None] * rays)
  for _ in range(secant_steps):
    slope = (f - prev_f) / np.where(s == prev_s, np.float32(1e-6), s - prev_s)
    step = np.where(slope > 1e-3, -f / np.maximum(slope, 1e-3), -f * step_scale)
    prev_s, prev_f = s, f
    s = s + np.clip(step, -10.0, 10.0)
    f = tube.signed(origin + s[:, None] * rays)
  return s, f


def cast(tube: Tube, origin: np.ndarray, rays: np.ndarray, height: int, width: int,
         coarse: int = 4) -> tuple[np.ndarray, np.ndarray]:
  """First wall hit of the rays o + s·d of an image ([H·W, 3] float32, s = depth).

  Coarse to fine: every ``coarse``-th pixel is traced from the camera; each full-resolution
  ray then starts from 0.9 × the smallest coarse hit around it. Rays that have not converged
  get two more rounds. Returns (s [N], converged [N] bool).
  """
  grid = np.ascontiguousarray(rays.reshape(height, width, 3)[::coarse, ::coarse]).reshape(-1, 3)
  s, _ = _trace(tube, origin, grid, np.zeros(len(grid), np.float32), 40, 3)
  s = np.clip(s, 0.0, 2 * MAX_DEPTH).reshape(-1, -(-width // coarse)).astype(np.float32)
  s = cv2.erode(s, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
  start = np.repeat(np.repeat(s, coarse, 0), coarse, 1)[:height, :width].reshape(-1)
  s, f = _trace(tube, origin, rays, np.float32(0.9) * start, 5, 3)
  bad = np.flatnonzero(np.abs(f) > CONVERGED)
  if bad.size:
    s[bad], f[bad] = _bracket(tube, origin, rays[bad], np.float32(0.5) * s[bad])
  return s, (np.abs(f) < CONVERGED) & (s > 0)


def _bracket(tube: Tube, origin: np.ndarray, rays: np.ndarray,
             s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Fallback for grazing rays: sphere steps of at least ``MIN_STEP`` until the wall is
  crossed, then bisection. Returns (s, residual)."""
  step_scale = 1.0 / (LIPSCHITZ * np.linalg.norm(rays, axis=-1))
  lo, hi = s.copy(), s.copy()
  f = tube.signed(origin + lo[:, None] * rays)
  open_ = f < 0
  for _ in range(int(2 * MAX_DEPTH / MIN_STEP)):
    if not open_.any():
      break
    idx = np.flatnonzero(open_)
    hi[idx] = lo[idx] + np.maximum(-f[idx] * step_scale[idx], MIN_STEP)
    f_hi = tube.signed(origin + hi[idx, None] * rays[idx])
    crossed = (f_hi >= 0) | (hi[idx] > 2 * MAX_DEPTH)
    moved = idx[~crossed]
    lo[moved], f[moved] = hi[moved], f_hi[~crossed]
    open_[idx[crossed]] = False
  for _ in range(12):
    mid = 0.5 * (lo + hi)
    inside = tube.signed(origin + mid[:, None] * rays) < 0
    lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
  s = 0.5 * (lo + hi)
  return s, tube.signed(origin + s[:, None] * rays)


def render(tube: Tube, albedo: list[np.ndarray], wetness: list[np.ndarray], pose: np.ndarray,
           k: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
  """(RGB float32 [H, W, 3] in [0, 1], depth float32 [H, W] mm with 0 = invalid)."""
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
  pixels = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3)
  rays_cam = pixels @ np.linalg.inv(k).T  # z = 1: the ray parameter is the depth
  rays = (rays_cam @ pose[:3, :3].T).astype(np.float32)
  origin = pose[:3, 3].astype(np.float32)
  depth, valid = cast(tube, origin, rays, height, width)
  points = origin + depth[:, None] * rays
  # Surface normal: the gradient of the radial distance field, by forward differences.
  h = np.float32(1e-2)
  f0 = tube.signed(points)
  normal = np.stack([tube.signed(points + h * e) - f0 for e in np.eye(3, dtype=np.float32)], -1)
  normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
  view = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
  cos = np.clip((normal * view).sum(-1), 0.0, 1.0)  # the field grows outwards
  distance = depth * np.linalg.norm(rays_cam, axis=-1).astype(np.float32)
  # Texture coordinates: around = θ on the full circle, along = z; the footprint picks the mip.
  around = ((tube.angle(points) / (2 * np.pi)) % 1.0) * albedo[0].shape[0]
  along = points[:, 2] / TEXEL
  footprint = distance / (k[0, 0] * np.maximum(cos, 0.25)) / TEXEL
  lod = np.clip(np.log2(np.maximum(footprint, 1.0)), 0, len(albedo) - 1)
  shape = (height, width)
  around, along, lod = around.reshape(shape), along.reshape(shape), lod.reshape(shape)
  colour = _sample(albedo, around, along, lod)
  wet = _sample(wetness, around, along, lod)
  cos, distance = cos.reshape(shape), distance.reshape(shape)
  falloff = (LIGHT_DISTANCE / np.maximum(distance, 1.0)) ** 2
  specular = 0.5 * wet * cos ** 40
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
  travel = frames * 1.0 + 20.0  # mm, more than the path below covers
  tube = random_tube(rng, length=travel)
  # Texture long enough for the path and the farthest rendered depth, a power of two.
  along = 1 << int(np.ceil(np.log2((travel + 2 * MAX_DEPTH) / TEXEL)))
  albedo, wetness = make_texture(rng, along)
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
    # spawn, not fork: the caller may be a training process with JAX's threads running.
    context = multiprocessing.get_context('spawn')
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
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
  """Generates ``data_cfg.synthetic`` into ``data_cfg.root`` unless it already holds a set;
  a set from another version of the generator is an error (its motion differs)."""
  root = pathlib.Path(data_cfg.root)
  if not is_generated(root):
    s = data_cfg.synthetic
    generate(root, s.sequences, s.frames, s.seed, data_cfg.height, data_cfg.width)
    return root
  path = root / METADATA
  try:
    version = json.loads(path.read_text()).get('version')
  except (OSError, ValueError, AttributeError) as e:
    raise DataError(f'{path}: cannot read the synthetic set\'s metadata: {e}') from e
  if version != VERSION:
    raise DataError(f'{path}: written by version {version} of the synthetic generator; this '
                    f'code reads version {VERSION}. Delete {root} and regenerate it: '
                    f'python -m endofast3r_jax.data.synthetic --out {root}')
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
        raise DataError(f'{path}: cannot read cam_to_world (split line {line.where}): '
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
