"""Camera geometry: pure, jit-able, differentiable functions (rotations, poses, warping)."""

from __future__ import annotations

import jax.numpy as jnp

RODRIGUES_EPS = 1e-7  # Monodepth2's rot_from_axisangle: a = v / (theta + 1e-7)


def _skew(a: jnp.ndarray) -> jnp.ndarray:
  x, y, z = a[..., 0], a[..., 1], a[..., 2]
  zero = jnp.zeros_like(x)
  return jnp.stack([
      jnp.stack([zero, -z, y], -1),
      jnp.stack([z, zero, -x], -1),
      jnp.stack([-y, x, zero], -1),
  ], -2)


def rodrigues(axis_angle: jnp.ndarray) -> jnp.ndarray:
  """[..., 3] axis-angle -> [..., 3, 3] rotation: R = cos θ I + (1 - cos θ) a aᵀ + sin θ [a]×."""
  theta = jnp.linalg.norm(axis_angle, axis=-1, keepdims=True)
  axis = axis_angle / (theta + RODRIGUES_EPS)
  cos = jnp.cos(theta)[..., None]
  sin = jnp.sin(theta)[..., None]
  outer = axis[..., :, None] * axis[..., None, :]
  eye = jnp.eye(3, dtype=axis_angle.dtype)
  return cos * eye + (1.0 - cos) * outer + sin * _skew(axis)


def pose_from_axis_angle(axis_angle: jnp.ndarray, translation: jnp.ndarray) -> jnp.ndarray:
  """[..., 3] rotation and [..., 3] translation -> [..., 4, 4] T = [R | t] (Trans(t)·R)."""
  rotation = rodrigues(axis_angle)
  top = jnp.concatenate([rotation, translation[..., :, None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype),
                            top.shape[:-2] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def invert_pose(pose: jnp.ndarray) -> jnp.ndarray:
  """Inverse of a rigid [..., 4, 4] transform: [Rᵀ | -Rᵀ t]."""
  rotation_t = jnp.swapaxes(pose[..., :3, :3], -1, -2)
  translation = -(rotation_t @ pose[..., :3, 3:4])
  top = jnp.concatenate([rotation_t, translation], axis=-1)
  return jnp.concatenate([top, pose[..., 3:4, :]], axis=-2)
