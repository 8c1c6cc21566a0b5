"""A procedural endoscopy data set: textured, folded, bending tubes seen by a moving camera.

The embedded default and the test data of the project, in two domains:

- ``endoscope``: tissue textures (fractal mucosa, darker vessels, yellowish fat, a wetness map;
  hue and tone vary per sequence), SCARED intrinsics, a light near the camera;
- ``foundation``: a generic pretraining domain unlike surgery: grey, blue, green, sand or stone
  palettes in blobs or stripes at several scales, broader lighting, a field of view that varies
  per sequence (fx, fy × 0.7–1.4) and a wider radius range.

Each sequence is a rigid tube whose centre line bends, whose radius changes along it and between
sequences, with haustra-like folds whose depth varies along it, and a lobed cross-section. The
camera moves down it at 0.45–0.75 mm/frame, displaced from the centre line (sometimes close to
the wall), and looks along the centre line's tangent turned by a per-sequence bias plus slow,
large yaw and pitch drifts (the far lumen moves to a corner or out of view) and roll. The
light sits near the camera (a per-sequence offset of a few mm) with a per-sequence power and a
slow exposure drift: Lambertian shading and a Blinn-Phong highlight with inverse-square falloff,
then sRGB gamma. Rays are cast for all pixels at once in numpy (sphere tracing, then secant
steps).

Written in the SCARED layout, so ``ScaredDataset`` reads it::

  <out>/datasetN/keyframe1/image_02/data/{n:010d}.png          frames, n = 1..F
  <out>/datasetN/keyframe1/image_02/data/groundtruth/depth{n-1:06d}.png
                                    depth along the optical axis, uint16, DEPTH_SCALE per mm
  <out>/datasetN/keyframe1/camera_poses.npz                     cam_to_world [F, 4, 4], mm
  <out>/datasetN/keyframe1/intrinsics.npy                       normalised K [3, 3] (as SCARED's)
  <out>/splits/{train,val,test}_files.txt                       SCARED split lines
  <out>/splits/gt_depths.npz                                    test-split GT, key data [N, H, W]
  <out>/splits/test_files_sequence{k}.txt, gt_poses_sq{k}.npz   pose-test trajectories
  <out>/synthetic.json                                          what was generated

Conventions: OpenCV camera axes (x right, y down, z forward); pixel (x, y) is the ray through
image coordinates (x, y), as the training back-projection uses integer pixel indices;
millimetres everywhere. ``gt_poses_sq{k}.npz`` line n holds C_n⁻¹·C_{n+1}, the transform that
maps camera-(n+1) coordinates into camera n — what the pose network returns for
(view1 = frame n, view2 = frame n+1) (docs/data.md, StereoMIS).

  python -m endofast3r_jax.data.synthetic --out DIR [--domain endoscope|foundation]
      [--sequences S] [--frames F] [--held_out_frames F_val_test] [--seed N]
      [--height H --width W]
  python -m endofast3r_jax.data.synthetic stats --root DIR [--split test]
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
import sys
import threading
import time
import warnings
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
LIGHT_DISTANCE = 13.0  # mm at which a wall facing a light of power 1 is exposed at 1.0
MIN_STEP = 0.25  # mm, the fallback march's smallest step
TEXEL = 0.1  # mm per texel along the tube
TEXTURE_AROUND = 768  # texels around the tube (the full 2π)
EVAL_STRIDE = 5  # val/test lines take every 5th frame of their sequences
MAX_OFFSET = 0.75  # largest camera distance from the centre line, a fraction of the free radius
METADATA = 'synthetic.json'
# 3: two domains; bends, off-axis camera, views towards the wall, radius, folds and lighting that
# vary (2: SCARED's per-frame rotation; 1 turned ~4x faster).
VERSION = 3
# (sequences, frames) of the command line per domain: each renders in ~1-3 min at 128x160.
DEFAULT_SIZE = {'endoscope': (8, 150), 'foundation': (12, 80)}


@dataclasses.dataclass(frozen=True)
class Domain:
  """Ranges (uniform draws) of one domain's per-sequence scene parameters."""
  radius: tuple[float, float]  # mm, the tube's mean radius
  radius_change: tuple[float, float]  # relative amplitude of the radius change along the tube
  fold_amp: tuple[float, float]  # mean fold depth, a fraction of the radius
  focal_scale: tuple[float, float]  # multiplies SCARED's fx and fy
  light_power: tuple[float, float]
  light_offset: float  # mm, the largest distance of the light from the camera centre
  ambient: tuple[float, float]
  specular: tuple[float, float]
  tint: float  # largest relative change of the light colour per channel
  texture: str  # 'tissue' | 'generic'


DOMAINS = {
    'endoscope': Domain(radius=(9.0, 15.0), radius_change=(0.05, 0.25), fold_amp=(0.1, 0.4),
                        focal_scale=(1.0, 1.0), light_power=(0.8, 1.8), light_offset=2.0,
                        ambient=(0.02, 0.05), specular=(0.15, 0.4), tint=0.04,
                        texture='tissue'),
    'foundation': Domain(radius=(6.0, 24.0), radius_change=(0.05, 0.35), fold_amp=(0.0, 0.35),
                         focal_scale=(0.7, 1.4), light_power=(0.4, 1.8), light_offset=6.0,
                         ambient=(0.02, 0.25), specular=(0.0, 1.0), tint=0.15,
                         texture='generic'),
}


def _sines(z: np.ndarray, amp, freq, phase) -> np.ndarray:
  """Σ_i amp_i sin(freq_i z + phase_i) over the last axis of the parameters."""
  a, f, p = (np.asarray(v, np.float64) for v in (amp, freq, phase))
  return (a * np.sin(f * np.asarray(z, np.float64)[..., None] + p)).sum(-1)


@dataclasses.dataclass(frozen=True)
class Tube:
  """The cavity: centre line c(z), radius r(z, θ) = R(z) (1 + folds(z) + lobes(z, θ)).

  R(z) = R0 (1 + Σ b_i sin(ω_i z + χ_i)); folds(z) = −A(z) ((1 + cos(2πz/P + φ)) / 2)² with
  A(z) = A0 (1 + Σ v_i sin(...)) ≥ 0; lobes = Σ_{m=2,3} a_m cos(mθ + κ_m z + ψ_m).
  The z-dependent terms are tabulated every ``TABLE_STEP`` mm, so one evaluation costs a
  gather and a dozen element-wise operations.
  """
  radius: float
  centre_amp: tuple[tuple[float, ...], tuple[float, ...]]  # (x/y, term), mm
  centre_freq: tuple[tuple[float, ...], tuple[float, ...]]  # rad/mm
  centre_phase: tuple[tuple[float, ...], tuple[float, ...]]
  bend_amp: tuple[float, float]  # x/y, mm: shorter bends on top of the course
  bend_freq: tuple[float, float]  # rad/mm
  bend_phase: tuple[float, float]
  radius_amp: tuple[float, ...]  # relative
  radius_freq: tuple[float, ...]  # rad/mm
  radius_phase: tuple[float, ...]
  fold_amp: float
  fold_change: tuple[float, ...]  # relative change of the fold depth along the tube
  fold_change_freq: tuple[float, ...]  # rad/mm
  fold_change_phase: tuple[float, ...]
  fold_period: float
  fold_phase: float
  lobe_amp: tuple[float, float]  # cross-section harmonics m = 2, 3
  lobe_twist: tuple[float, float]  # rad/mm
  lobe_phase: tuple[float, float]
  z_range: tuple[float, float] = (-400.0, 800.0)

  def course(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The slow part of the centre line (x, y), mm: the camera looks along its tangent."""
    return tuple(_sines(z, self.centre_amp[i], self.centre_freq[i], self.centre_phase[i])
                 for i in range(2))

  def centre(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The centre line (x, y), mm: the course plus the bends."""
    return tuple(c + _sines(z, self.bend_amp[i:i + 1], self.bend_freq[i:i + 1],
                            self.bend_phase[i:i + 1]) for i, c in enumerate(self.course(z)))

  def mean_radius(self, z: np.ndarray) -> np.ndarray:
    """R(z), mm: the radius without folds and lobes."""
    return self.radius * (1 + _sines(z, self.radius_amp, self.radius_freq, self.radius_phase))

  def fold_depth(self, z: np.ndarray) -> np.ndarray:
    """A(z): the local fold depth, a fraction of R(z)."""
    change = _sines(z, self.fold_change, self.fold_change_freq, self.fold_change_phase)
    return self.fold_amp * np.maximum(1 + change, 0.0)

  def free_radius(self, z: np.ndarray) -> np.ndarray:
    """A lower bound of the wall's distance from the centre line near z, mm."""
    return self.mean_radius(z) * (1 - self.fold_depth(z) - sum(self.lobe_amp))

  @functools.cached_property
  def table(self) -> np.ndarray:
    """[N, 8] float32 over z: cx, cy, R, folds, cos ψ2, sin ψ2, cos ψ3, sin ψ3."""
    z = np.arange(self.z_range[0], self.z_range[1] + TABLE_STEP, TABLE_STEP)
    cx, cy = self.centre(z)
    ridge = 0.5 + 0.5 * np.cos(2 * np.pi * z / self.fold_period + self.fold_phase)
    psi = [np.asarray(self.lobe_twist)[i] * z + self.lobe_phase[i] for i in range(2)]
    return np.stack([cx, cy, self.mean_radius(z), -self.fold_depth(z) * ridge ** 2,
                     np.cos(psi[0]), np.sin(psi[0]), np.cos(psi[1]), np.sin(psi[1])],
                    -1).astype(np.float32)

  @functools.cached_property
  def lipschitz(self) -> float:
    """A bound on |∇(ρ − r)| near the wall: the cross-section's angular slope, and along z
    the centre line's and the radius's slopes (finite differences of the table)."""
    t = self.table.astype(np.float64)
    centre_slope = np.hypot(np.diff(t[:, 0]), np.diff(t[:, 1])).max() / TABLE_STEP
    wall = t[:, 2] * (1 + t[:, 3])
    radius_slope = (np.abs(np.diff(wall)).max() / TABLE_STEP
                    + t[:, 2].max() * np.dot(self.lobe_amp, np.abs(self.lobe_twist)))
    around = 1 + 2 * self.lobe_amp[0] + 3 * self.lobe_amp[1]
    return float(1.05 * np.hypot(around, centre_slope + radius_slope))

  def _rows(self, z: np.ndarray) -> np.ndarray:
    # Nearest tabulated sample: at TABLE_STEP the interpolation error is far below CONVERGED.
    i = np.rint((z - np.float32(self.z_range[0])) * np.float32(1 / TABLE_STEP)).astype(np.int32)
    # np.take, not fancy indexing: the same rows several times faster; 'clip' keeps the ends.
    return np.take(self.table, i, axis=0, mode='clip')

  def signed(self, p: np.ndarray) -> np.ndarray:
    """ρ − r(z, θ) at points [..., 3]: negative inside the tube (a radial distance, mm)."""
    row = self._rows(p[..., 2])
    dx, dy = p[..., 0] - row[..., 0], p[..., 1] - row[..., 1]
    rho = np.sqrt(dx * dx + dy * dy) + np.float32(1e-6)
    c, s = dx / rho, dy / rho
    cos2, sin2 = c * c - s * s, 2 * c * s
    cos3, sin3 = c * (4 * c * c - 3), s * (3 - 4 * s * s)
    lobes = (np.float32(self.lobe_amp[0]) * (cos2 * row[..., 4] - sin2 * row[..., 5])
             + np.float32(self.lobe_amp[1]) * (cos3 * row[..., 6] - sin3 * row[..., 7]))
    return rho - row[..., 2] * (1 + row[..., 3] + lobes)

  def angle(self, p: np.ndarray) -> np.ndarray:
    """θ of points [..., 3] around the centre line."""
    row = self._rows(p[..., 2])
    return np.arctan2(p[..., 1] - row[..., 1], p[..., 0] - row[..., 0])


def random_tube(rng: np.random.Generator, length: float,
                domain: Domain = DOMAINS['endoscope']) -> Tube:
  """A random tube long enough for a camera travelling ``length`` mm (and looking 300 mm on)."""
  floats = lambda lo, hi, n: tuple(float(v) for v in rng.uniform(lo, hi, n))
  pairs = lambda lo, hi: tuple(floats(lo, hi, 2) for _ in range(2))
  # The course bends gently (curvature up to ~1/80 mm⁻¹); shorter bends (periods 100-200 mm),
  # which the camera does not turn with, sweep the lumen ahead and the walls across the view.
  return Tube(
      radius=float(rng.uniform(*domain.radius)),
      centre_amp=pairs(3.0, 12.0),
      centre_freq=pairs(0.008, 0.025),
      centre_phase=pairs(0, 2 * np.pi),
      bend_amp=floats(4.0, 10.0, 2),
      bend_freq=floats(0.035, 0.07, 2),
      bend_phase=floats(0, 2 * np.pi, 2),
      radius_amp=tuple(np.array(floats(0.5, 1.0, 2)) * rng.uniform(*domain.radius_change) / 2),
      radius_freq=floats(0.02, 0.08, 2),
      radius_phase=floats(0, 2 * np.pi, 2),
      fold_amp=float(rng.uniform(*domain.fold_amp)),
      fold_change=floats(0.15, 0.35, 2),
      fold_change_freq=floats(0.03, 0.1, 2),
      fold_change_phase=floats(0, 2 * np.pi, 2),
      fold_period=float(rng.uniform(12.0, 24.0)),
      fold_phase=float(rng.uniform(0, np.pi)),
      lobe_amp=floats(0.02, 0.07, 2),
      lobe_twist=floats(-0.03, 0.03, 2),
      lobe_phase=floats(0, 2 * np.pi, 2),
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


def tissue_texture(rng: np.random.Generator, along: int) -> tuple[np.ndarray, np.ndarray]:
  """(albedo [A, L, 3] linear RGB, wetness [A, L]) over (around, along) the tube: mucosa with
  vessels, capillaries and fat; hue, tone and paleness vary per sequence.

  Periodic both ways (FFT synthesis): no seam around the tube, and it repeats every
  ``along × TEXEL`` mm down the tube.
  """
  shape = (TEXTURE_AROUND, along)
  base = _fractal(rng, shape, 2.2)
  detail = _fractal(rng, shape, 1.0, low_cut=0.05)
  cells = _fractal(rng, shape, 0.0, low_cut=0.02, high_cut=0.06)
  vessels = np.exp(-(_fractal(rng, shape, 2.0, high_cut=0.05) / 0.08) ** 2)
  capillaries = np.exp(-(_fractal(rng, shape, 1.5, low_cut=0.01, high_cut=0.15) / 0.1) ** 2)
  fat = 0.7 * np.clip(_fractal(rng, shape, 3.0) - rng.uniform(1.0, 1.6), 0.0, 1.0)
  pale = rng.uniform(0.0, 0.4)
  mucosa = ((1 - pale) * np.array([0.70, 0.13, 0.09]) + pale * np.array([0.78, 0.36, 0.30])
            + rng.uniform(-0.05, 0.05, 3)) * rng.uniform(0.8, 1.15)
  vessel = np.array([0.30, 0.02, 0.03]) * rng.uniform(0.8, 1.2)
  fat_colour = np.array([0.75, 0.45, 0.15])
  shade = 1.0 + 0.18 * base + 0.08 * detail + 0.06 * cells
  albedo = mucosa * shade[..., None]
  albedo = albedo * (1 - 0.8 * vessels[..., None]) + vessel * 0.8 * vessels[..., None]
  albedo = albedo * (1 - 0.4 * capillaries[..., None]) + vessel * 0.4 * capillaries[..., None]
  albedo = albedo * (1 - fat[..., None]) + fat_colour * fat[..., None]
  wetness = np.clip(0.6 * (_fractal(rng, shape, 2.5) - 0.5), 0.0, 1.0)  # wet patches
  return np.clip(albedo, 0.0, 1.0).astype(np.float32), wetness.astype(np.float32)


# Linear-RGB colours of the generic domain's palettes: no tissue reds.
PALETTES = {
    'grey': ((0.08, 0.08, 0.08), (0.35, 0.35, 0.35), (0.75, 0.75, 0.72)),
    'blue': ((0.03, 0.08, 0.25), (0.15, 0.35, 0.65), (0.6, 0.75, 0.9)),
    'green': ((0.04, 0.18, 0.05), (0.25, 0.5, 0.15), (0.65, 0.8, 0.4)),
    'sand': ((0.45, 0.35, 0.2), (0.7, 0.6, 0.4), (0.9, 0.85, 0.7)),
    'stone': ((0.15, 0.15, 0.17), (0.4, 0.38, 0.33), (0.55, 0.6, 0.62)),
}


def generic_texture(rng: np.random.Generator, along: int) -> tuple[np.ndarray, np.ndarray, str]:
  """(albedo, wetness, palette name) of the generic domain: a palette's three colours laid out
  as blobs or stripes at a random scale, with fractal shading; periodic like the tissue."""
  shape = (TEXTURE_AROUND, along)
  name = str(rng.choice(sorted(PALETTES)))
  colours = np.array(PALETTES[name]) * rng.uniform(0.85, 1.15, 3)
  scale = float(np.exp(rng.uniform(np.log(0.004), np.log(0.08))))  # cycles per texel
  if rng.uniform() < 0.5:  # blobs
    fields = [_fractal(rng, shape, rng.uniform(1.0, 3.0), high_cut=scale) for _ in range(2)]
  else:  # stripes: integer cycles around and along, so the texture stays periodic
    warp = 1.5 * _fractal(rng, shape, 3.0, high_cut=scale)
    cycles_around = rng.integers(0, int(np.clip(scale * TEXTURE_AROUND, 2, 64)) + 1, 2)
    cycles_along = np.round(rng.uniform(-1, 1, 2) * scale * along)
    i, j = np.meshgrid(np.arange(shape[0]) / shape[0], np.arange(shape[1]) / shape[1],
                       indexing='ij')
    fields = [np.sin(2 * np.pi * (cycles_around[n] * i + cycles_along[n] * j) + warp
                     + n * np.pi / 3).astype(np.float32) for n in range(2)]
  sharp = rng.uniform(1.5, 6.0)
  w1 = 1 / (1 + np.exp(-sharp * fields[0]))
  w2 = 1 / (1 + np.exp(-sharp * (fields[1] - 0.5)))
  albedo = (colours[0] * (1 - w1)[..., None] + colours[1] * w1[..., None])
  albedo = albedo * (1 - w2)[..., None] + colours[2] * w2[..., None]
  albedo = albedo * (1 + 0.15 * _fractal(rng, shape, 2.0))[..., None]
  albedo = albedo * (1 + 0.08 * _fractal(rng, shape, 0.5, low_cut=0.1))[..., None]
  wetness = np.clip(rng.uniform(0.1, 0.8) + 0.3 * _fractal(rng, shape, 2.5), 0.0, 1.0)
  return np.clip(albedo, 0.0, 1.0).astype(np.float32), wetness.astype(np.float32), name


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


def _swing(rng: np.random.Generator, t: np.ndarray, amp: float,
           periods: tuple[float, float]) -> np.ndarray:
  """amp (1 − cos(2πt/P + φ)) / 2 [F]: between 0 and amp, period P frames in ``periods``."""
  return amp * 0.5 * (1 - np.cos(2 * np.pi * t / rng.uniform(*periods) + rng.uniform(0, 2 * np.pi)))


def _heading(rng: np.random.Generator, t: np.ndarray, drift: float) -> np.ndarray:
  """Unit 2-vectors [2, F] in a random direction that drifts by up to ``drift`` rad."""
  angle = rng.uniform(0, 2 * np.pi) + _smooth(rng, t, drift, (300, 600))
  return np.stack([np.cos(angle), np.sin(angle)])


def camera_path(rng: np.random.Generator, tube: Tube, frames: int) -> np.ndarray:
  """Smooth camera-to-world poses [F, 4, 4]: forward 0.45–0.75 mm/frame, off the centre line,
  looking along its tangent turned by a bias and slow drifts in yaw and pitch, and rolled."""
  t = np.arange(frames, dtype=np.float64)
  speed = rng.uniform(0.45, 0.75)
  z = 10.0 + speed * t + _smooth(rng, t, 3.0, (60, 160))
  cx, cy = tube.centre(z)
  # Off-axis: the distance from the centre line swings between ~0 and MAX_OFFSET of the free
  # radius (squashed smoothly below it, so the wall stays a few mm away) while its direction
  # drifts, plus sway.
  offset = _swing(rng, t, MAX_OFFSET, (150, 300)) * _heading(rng, t, 1.5)
  offset = offset + np.stack([_smooth(rng, t, 0.15, (50, 120)) for _ in range(2)])
  norm = np.linalg.norm(offset, axis=0) + 1e-12
  offset *= MAX_OFFSET * np.tanh(norm / MAX_OFFSET) / norm * tube.free_radius(z)
  position = np.stack([cx + offset[0], cy + offset[1], z], -1)
  eps = 1e-3
  tx = (np.array(tube.course(z + eps)) - np.array(tube.course(z - eps))) / (2 * eps)
  forward = np.stack([tx[0], tx[1], np.ones_like(z)], -1)
  forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
  # Views towards the wall: the tilt from the tangent swings between ~0 and 35-50 degrees over a
  # few hundred frames (the far lumen goes from the centre to a corner or out of view) while its
  # direction drifts; slow swings keep the rate near SCARED's (test_camera_turns_at_a_learnable_rate).
  tilt = _swing(rng, t, np.deg2rad(rng.uniform(35, 50)), (260, 420)) * _heading(rng, t, 0.6)
  yaw, pitch = tilt
  roll = _smooth(rng, t, np.deg2rad(8), (200, 400)) + rng.uniform(0, 2 * np.pi)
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


@dataclasses.dataclass(frozen=True)
class Lighting:
  """A point light near the camera: position in camera coordinates (mm), power, ambient term,
  highlight strength and colour."""
  offset: tuple[float, float, float]
  power: float
  ambient: float
  specular: float
  tint: tuple[float, float, float]


def random_lighting(rng: np.random.Generator, domain: Domain, radius: float) -> Lighting:
  """A random light; its power is relative to a wall ``radius`` mm away (auto exposure)."""
  direction = rng.standard_normal(2)
  offset = rng.uniform(0, domain.light_offset) * direction / np.linalg.norm(direction)
  return Lighting(offset=(float(offset[0]), float(offset[1]), 0.0),
                  power=float(rng.uniform(*domain.light_power) * (radius / LIGHT_DISTANCE) ** 2),
                  ambient=float(rng.uniform(*domain.ambient)),
                  specular=float(rng.uniform(*domain.specular)),
                  tint=tuple(float(v) for v in 1 + rng.uniform(-domain.tint, domain.tint, 3)))


def exposure_drift(rng: np.random.Generator, frames: int) -> np.ndarray:
  """A slow exposure factor per frame [F], within about ×/÷ 1.3."""
  return np.exp(_smooth(rng, np.arange(frames, dtype=np.float64), 0.25, (80, 250)))


# ---------------------------------------------------------------- rendering

def _trace(tube: Tube, origin: np.ndarray, rays: np.ndarray, s: np.ndarray, sphere_steps: int,
           secant_steps: int) -> tuple[np.ndarray, np.ndarray]:
  """Sphere tracing from ``s`` (conservative: a step never crosses the wall while the
  Lipschitz bound holds), then secant steps on the radial distance along the ray.

  Returns (s, residual ρ − r at s).
  """
  step_scale = 1.0 / (tube.lipschitz * np.linalg.norm(rays, axis=-1))
  prev_s = prev_f = None
  for _ in range(sphere_steps):
    f = tube.signed(origin + s[:, None] * rays)
    prev_s, prev_f, s = s, f, s - f * step_scale
  f = tube.signed(origin + s[:, None] * rays)
  for _ in range(secant_steps):
    slope = (f - prev_f) / np.where(s == prev_s, np.float32(1e-6), s - prev_s)
    step = np.where(slope > 1e-3, -f / np.maximum(slope, 1e-3), -f * step_scale)
    prev_s, prev_f = s, f
    s = s + np.minimum(np.maximum(step, -10.0), 10.0)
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
  step_scale = 1.0 / (tube.lipschitz * np.linalg.norm(rays, axis=-1))
  lo, hi = s.copy(), s.copy()
  f = tube.signed(origin + lo[:, None] * rays)
  # The rays still inside march as one compact set; each writes (lo, hi) back when it crosses.
  open_ = np.flatnonzero(f < 0)
  lo_o, f_o, scale_o, rays_o = lo[open_], f[open_], step_scale[open_], rays[open_]
  for _ in range(int(2 * MAX_DEPTH / MIN_STEP)):
    if not open_.size:
      break
    hi_o = lo_o + np.maximum(-f_o * scale_o, MIN_STEP)
    f_hi = tube.signed(origin + hi_o[:, None] * rays_o)
    crossed = (f_hi >= 0) | (hi_o > 2 * MAX_DEPTH)
    lo[open_[crossed]], hi[open_[crossed]] = lo_o[crossed], hi_o[crossed]
    stay = ~crossed
    open_, lo_o, f_o = open_[stay], hi_o[stay], f_hi[stay]
    scale_o, rays_o = scale_o[stay], rays_o[stay]
  lo[open_] = hi[open_] = lo_o
  for _ in range(12):
    mid = 0.5 * (lo + hi)
    inside = tube.signed(origin + mid[:, None] * rays) < 0
    lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
  s = 0.5 * (lo + hi)
  return s, tube.signed(origin + s[:, None] * rays)


def _shoulder(x: np.ndarray, knee: float = 0.6) -> np.ndarray:
  """Identity below ``knee``, then a smooth (C¹) roll-off towards 1: near walls saturate softly."""
  x = np.maximum(x, 0.0)
  return np.where(x < knee, x, knee + (1 - knee) * (1 - np.exp(-(x - knee) / (1 - knee))))


def render(tube: Tube, albedo: list[np.ndarray], wetness: list[np.ndarray], pose: np.ndarray,
           k: np.ndarray, height: int, width: int, lighting: Lighting,
           exposure: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
  """(RGB float32 [H, W, 3] in [0, 1], depth float32 [H, W] mm with 0 = invalid)."""
  ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
  pixels = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3)
  rays_cam = pixels @ np.linalg.inv(k).T  # z = 1: the ray parameter is the depth
  rays = (rays_cam @ pose[:3, :3].T).astype(np.float32)
  origin = pose[:3, 3].astype(np.float32)
  depth, valid = cast(tube, origin, rays, height, width)
  points = origin + depth[:, None] * rays
  # Surface normal: the gradient of the radial distance field, by forward differences.
  h = np.float32(5e-2)  # 10 table rows: the nearest-row lookup adds little noise
  f0 = tube.signed(points)
  normal = np.stack([tube.signed(points + h * e) - f0 for e in np.eye(3, dtype=np.float32)], -1)
  normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
  view = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
  cos_view = np.clip((normal * view).sum(-1), 0.0, 1.0)  # the field grows outwards
  light = (pose[:3, :3] @ np.asarray(lighting.offset) + pose[:3, 3]).astype(np.float32)
  to_point = points - light
  light_distance = np.linalg.norm(to_point, axis=-1)
  to_point /= light_distance[:, None] + 1e-12
  cos = np.clip((normal * to_point).sum(-1), 0.0, 1.0)
  half = to_point + view  # Blinn-Phong, both vectors pointing away from the surface's side
  half /= np.linalg.norm(half, axis=-1, keepdims=True) + 1e-12
  cos_half = np.clip((normal * half).sum(-1), 0.0, 1.0)
  distance = depth * np.linalg.norm(rays_cam, axis=-1).astype(np.float32)
  # Texture coordinates: around = θ on the full circle, along = z; the footprint picks the mip.
  around = ((tube.angle(points) / (2 * np.pi)) % 1.0) * albedo[0].shape[0]
  along = points[:, 2] / TEXEL
  footprint = distance / (k[0, 0] * np.maximum(cos_view, 0.25)) / TEXEL
  lod = np.clip(np.log2(np.maximum(footprint, 1.0)), 0, len(albedo) - 1)
  shape = (height, width)
  around, along, lod = around.reshape(shape), along.reshape(shape), lod.reshape(shape)
  colour = _sample(albedo, around, along, lod)
  wet = _sample(wetness, around, along, lod)
  cos, cos_half = cos.reshape(shape), cos_half.reshape(shape)
  falloff = (lighting.power * exposure
             * (LIGHT_DISTANCE / np.maximum(light_distance.reshape(shape), 1.0)) ** 2)
  specular = lighting.specular * wet * cos_half ** 150
  shading = lighting.ambient + (1 - lighting.ambient) * cos
  radiance = ((colour * shading[..., None] + specular[..., None]) * falloff[..., None]
              * np.asarray(lighting.tint, np.float32))
  rgb = _shoulder(radiance) ** (1 / 2.2)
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


def intrinsics_path(root: str | os.PathLike[str], folder: str) -> pathlib.Path:
  return pathlib.Path(root) / folder / 'intrinsics.npy'


def normalised_intrinsics(rng: np.random.Generator, domain: Domain) -> np.ndarray:
  """SCARED's normalised K with fx and fy scaled by one draw from ``domain.focal_scale``."""
  k = scared.NORMALISED_K.copy()
  k[[0, 1], [0, 1]] *= rng.uniform(*domain.focal_scale)
  return k


def _render_sequence(out: str, index: int, frames: int, seed: int, height: int, width: int,
                     domain_name: str) -> dict:
  """Renders and writes one sequence; returns its scene parameters for the metadata."""
  domain = DOMAINS[domain_name]
  rng = np.random.default_rng([seed, index, list(DOMAINS).index(domain_name)])
  travel = frames * 1.0 + 20.0  # mm, more than the path below covers
  tube = random_tube(rng, travel, domain)
  # Texture long enough for the path and the farthest rendered depth, a power of two.
  along = 1 << int(np.ceil(np.log2((travel + 2 * MAX_DEPTH) / TEXEL)))
  if domain.texture == 'tissue':
    (albedo, wetness), texture = tissue_texture(rng, along), 'tissue'
  else:
    albedo, wetness, texture = generic_texture(rng, along)
  albedo_mips, wet_mips = _pyramid(albedo, 5), _pyramid(wetness, 5)
  poses = camera_path(rng, tube, frames)
  lighting = random_lighting(rng, domain, tube.radius)
  exposure = exposure_drift(rng, frames)
  k_normalised = normalised_intrinsics(rng, domain)
  k, _ = scared.intrinsics(height, width, k_normalised)
  folder = sequence_folder(index)
  for n in range(1, frames + 1):
    rgb, depth = render(tube, albedo_mips, wet_mips, poses[n - 1], k.astype(np.float64),
                        height, width, lighting, float(exposure[n - 1]))
    path = scared.image_path(out, folder, n)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    dpath = depth_path(out, folder, n)
    dpath.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dpath), np.round(depth * DEPTH_SCALE).astype(np.uint16))
  np.savez(poses_path(out, folder), cam_to_world=poses)
  np.save(intrinsics_path(out, folder), k_normalised)
  return {'radius': tube.radius, 'fold_amp': tube.fold_amp, 'texture': texture,
          'focal_scale': float(k_normalised[0, 0] / scared.NORMALISED_K[0, 0]),
          'light_power': lighting.power, 'ambient': lighting.ambient,
          'light_offset': list(lighting.offset)}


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


def sequence_frames(sequences: int, frames: int, held_out_frames: int | None) -> list[int]:
  """Frames of each sequence (1-based order): ``held_out_frames`` (default ``frames``) for the
  val and test sequences, ``frames`` for the others."""
  roles = split_roles(sequences)
  held_out = set(roles['val'] + roles['test']) - set(roles['train'])
  return [(held_out_frames or frames) if s in held_out else frames
          for s in range(1, sequences + 1)]


def _write_splits(out: pathlib.Path, frames: list[int]) -> dict[str, int]:
  roles = split_roles(len(frames))
  inner = lambda s: range(2, frames[s - 1])  # lines need frames n - 1 and n + 1
  every = lambda s: inner(s)[::EVAL_STRIDE if frames[s - 1] > 10 * EVAL_STRIDE else 1]
  lines = {
      'train': [(sequence_folder(s), n, 'l') for s in roles['train'] for n in inner(s)],
      'val': [(sequence_folder(s), n, 'l') for s in roles['val'] for n in every(s)],
      'test': [(sequence_folder(s), n, 'l') for s in roles['test'] for n in every(s)],
  }
  split_dir = out / 'splits'
  for role, rows in lines.items():
    splits_lib.write_split(split_dir / f'{role}_files.txt', rows)
  # Pose trajectories: the test sequences, then the val ones (SCARED's "sequence1/2").
  pose_sequences = list(dict.fromkeys(roles['test'] + roles['val']))
  for k, s in enumerate(pose_sequences, start=1):
    folder = sequence_folder(s)
    splits_lib.write_split(split_dir / f'test_files_sequence{k}.txt',
                           [(folder, n, 'l') for n in range(1, frames[s - 1])])
    poses = np.load(poses_path(out, folder))['cam_to_world']
    np.savez(split_dir / f'gt_poses_sq{k}.npz', data=relative_poses(poses))
  test = splits_lib.read_split(split_dir / 'test_files.txt')
  depths = np.stack([read_depth(out, line) for line in test])
  np.savez_compressed(split_dir / 'gt_depths.npz', data=depths)
  return {role: len(rows) for role, rows in lines.items()} | {'pose_sequences': len(pose_sequences)}


def generate(out_dir: str | os.PathLike[str], sequences: int, frames: int, seed: int,
             height: int = 256, width: int = 320, workers: int | None = None,
             domain: str = 'endoscope', held_out_frames: int | None = None) -> dict:
  """Renders ``sequences`` × ``frames`` frames of ``domain`` into ``out_dir``, the val and test
  sequences ``held_out_frames`` long if given; returns the metadata written.

  A sequence's scene and camera path depend on the seed and its index alone, so a longer
  rendering starts with the same poses; its texture draw follows its length.
  """
  if sequences < 1 or frames < 3 or (held_out_frames is not None and held_out_frames < 3):
    raise ValueError(f'need at least 1 sequence of 3 frames, got {sequences} x {frames} '
                     f'(held out: {held_out_frames})')
  if domain not in DOMAINS:
    raise ValueError(f'unknown domain {domain!r}; one of {sorted(DOMAINS)}')
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  workers = workers or min(sequences, os.cpu_count() or 1)
  lengths = sequence_frames(sequences, frames, held_out_frames)
  args = [(str(out), s, n, seed, height, width, domain) for s, n in enumerate(lengths, start=1)]
  if workers > 1:
    # spawn, not fork: the caller may be a training process with JAX's threads running.
    context = multiprocessing.get_context('spawn')
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
      scenes = list(pool.map(_render_sequence, *zip(*args)))
  else:
    scenes = [_render_sequence(*a) for a in args]
  counts = _write_splits(out, lengths)
  meta = {'version': VERSION, 'domain': domain, 'sequences': sequences, 'frames': frames,
          'held_out_frames': held_out_frames or frames,
          'seed': seed, 'height': height, 'width': width, 'depth_scale': DEPTH_SCALE,
          'units': 'mm', 'roles': split_roles(sequences), 'lines': counts, 'scenes': scenes}
  (out / METADATA).write_text(json.dumps(meta, indent=2))
  return meta


def is_generated(root: str | os.PathLike[str]) -> bool:
  return (pathlib.Path(root) / METADATA).is_file()


def read_metadata(root: str | os.PathLike[str]) -> dict:
  """The set's ``synthetic.json`` (what :func:`generate` wrote); unreadable is a DataError."""
  path = pathlib.Path(root) / METADATA
  try:
    meta = json.loads(path.read_text())
  except (OSError, ValueError) as e:
    raise DataError(f'{path}: cannot read the synthetic set\'s metadata: {e}') from e
  if not isinstance(meta, dict):
    raise DataError(f'{path}: cannot read the synthetic set\'s metadata: not a JSON object')
  return meta


def ensure(data_cfg) -> pathlib.Path:
  """Generates ``data_cfg.synthetic`` into ``data_cfg.root`` unless it already holds a set;
  a set from another version of the generator is an error (its scenes differ)."""
  root = pathlib.Path(data_cfg.root)
  s = data_cfg.synthetic
  if not is_generated(root):
    generate(root, s.sequences, s.frames, s.seed, data_cfg.height, data_cfg.width,
             domain=s.domain, held_out_frames=s.held_out_frames or None)
    return root
  path = root / METADATA
  meta = read_metadata(root)
  version, domain = meta.get('version'), meta.get('domain')
  regenerate = (f'Delete {root} and regenerate it: python -m endofast3r_jax.data.synthetic '
                f'--out {root} --domain {s.domain} --sequences {s.sequences} --frames '
                f'{s.frames} --held_out_frames {s.held_out_frames or s.frames} --seed {s.seed} '
                f'--height {data_cfg.height} --width {data_cfg.width}')
  if version != VERSION:
    raise DataError(f'{path}: written by version {version} of the synthetic generator; this '
                    f'code reads version {VERSION}. {regenerate}')
  if domain != s.domain:
    raise DataError(f'{path}: holds the {domain!r} domain, the config asks for {s.domain!r}. '
                    f'{regenerate}')
  return root


# ---------------------------------------------------------------- baselines

def depth_baselines(depths: Sequence[np.ndarray]) -> dict[str, float]:
  """Image-blind references on GT depths (each [H, W] mm, 0 = invalid), scored like a
  prediction (median-scaled per image, ``evaluate_depth``):

  - ``blind_abs_rel``: the mean GT inverse depth over the images, per pixel, for every image;
  - ``constant_abs_rel``: a constant map;
  - ``gt_spread``: mean over pixels of the across-image std of median-normalised inverse
    depth, over the mean over pixels of its across-image mean.
  """
  from endofast3r_jax.evaluation import depth_metrics  # imports JAX; the renderers need none
  gt = np.stack(depths).astype(np.float64)
  valid = (gt > depth_metrics.MIN_DEPTH) & (gt < depth_metrics.MAX_DEPTH)
  inverse = np.where(valid, 1 / np.where(valid, gt, 1.0), np.nan)
  with warnings.catch_warnings():  # pixels that no image sees give NaN, then are ignored
    warnings.simplefilter('ignore', RuntimeWarning)
    mean_map = np.nanmean(inverse, 0)
    normalised = inverse / np.nanmedian(inverse, axis=(1, 2), keepdims=True)
    spread = np.nanmean(np.nanstd(normalised, 0)) / np.nanmean(np.nanmean(normalised, 0))
  mean_map = np.where(np.isnan(mean_map), np.nanmean(inverse), mean_map)
  score = lambda disp: depth_metrics.evaluate_depth([disp] * len(gt), list(gt))['abs_rel']
  return {'blind_abs_rel': score(mean_map), 'constant_abs_rel': score(np.ones(gt.shape[1:])),
          'gt_spread': float(spread), 'frames': len(gt)}


def split_baselines(root: str | os.PathLike[str], split: str = 'test') -> dict[str, float]:
  """:func:`depth_baselines` over the GT of ``<root>/splits/<split>_files.txt``."""
  lines = splits_lib.read_split(pathlib.Path(root) / 'splits' / f'{split}_files.txt')
  return depth_baselines([read_depth(root, line) for line in lines])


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
  # The pipeline's worker threads share the cache. One lock: each file is read once, and no two
  # np.load calls parse .npy headers (ast.literal_eval) at once, which CPython 3.11.7 can fail
  # with "SystemError: AST constructor recursion depth mismatch".
  lock = threading.Lock()

  def poses(line: SplitLine, frame_ids: Sequence[int]) -> np.ndarray:
    with lock:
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


def _generate_main(argv: Sequence[str]) -> None:
  parser = argparse.ArgumentParser(
      prog='python -m endofast3r_jax.data.synthetic',
      description='Render the synthetic endoscopy data set in the SCARED layout '
                  '(or "stats --root DIR": its image-blind depth baselines).')
  parser.add_argument('--out', required=True, help='output folder (created)')
  parser.add_argument('--domain', choices=sorted(DOMAINS), default='endoscope')
  parser.add_argument('--sequences', type=int, default=None,
                      help='number of sequences (endoscope 8, foundation 12)')
  parser.add_argument('--frames', type=int, default=None,
                      help='frames per sequence (endoscope 150, foundation 80)')
  parser.add_argument('--held_out_frames', type=int, default=None,
                      help='frames of the val and test sequences (default: --frames)')
  parser.add_argument('--seed', type=int, default=0, help='random seed (0)')
  parser.add_argument('--height', type=int, default=256)
  parser.add_argument('--width', type=int, default=320)
  parser.add_argument('--workers', type=int, default=None,
                      help='processes (default: one per sequence, at most the CPU count)')
  args = parser.parse_args(argv)
  sequences, frames = DEFAULT_SIZE[args.domain]
  sequences, frames = args.sequences or sequences, args.frames or frames
  start = time.perf_counter()
  meta = generate(args.out, sequences, frames, args.seed, args.height, args.width,
                  args.workers, args.domain, args.held_out_frames)
  held_out = f' (val and test {meta["held_out_frames"]})' if args.held_out_frames else ''
  print(f'wrote {sequences} x {frames}{held_out} {args.domain} frames of '
        f'{args.height}x{args.width} to {args.out} in {time.perf_counter() - start:.1f} s; '
        f'lines {meta["lines"]}')


def _stats_main(argv: Sequence[str]) -> None:
  parser = argparse.ArgumentParser(
      prog='python -m endofast3r_jax.data.synthetic stats',
      description='Image-blind depth baselines of a generated set\'s split.')
  parser.add_argument('--root', required=True)
  parser.add_argument('--split', default='test', help='train | val | test (test)')
  args = parser.parse_args(argv)
  print(json.dumps(split_baselines(args.root, args.split)))


def main(argv: Sequence[str] | None = None) -> None:
  argv = sys.argv[1:] if argv is None else list(argv)
  if argv[:1] == ['stats']:
    _stats_main(argv[1:])
  else:
    _generate_main(argv)


if __name__ == '__main__':
  main()
