"""RoPE2D: the formula of docs/pose.md, croco's PyTorch RoPE2D and patch positions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from endofast3r_jax.models import croco
from tests.pose_torch_reference import mini_dust3r_module


def _rope_formula(x: np.ndarray, pos: np.ndarray, base: float = 100.0) -> np.ndarray:
  """Element-wise: half h ∈ {y, x}; pairs (k, k + D/4) rotate by pos_h · base^(−k/(D/4))."""
  out = np.empty_like(x, dtype=np.float64)
  quarter = x.shape[-1] // 4
  for half, coord in enumerate((pos[:, 0], pos[:, 1])):
    for k in range(quarter):
      theta = coord[None, :, None] * base ** (-k / quarter)  # [1, N, 1]
      u = x[..., half * 2 * quarter + k]
      v = x[..., half * 2 * quarter + quarter + k]
      out[..., half * 2 * quarter + k] = u * np.cos(theta) - v * np.sin(theta)
      out[..., half * 2 * quarter + quarter + k] = v * np.cos(theta) + u * np.sin(theta)
  return out


def _rope(x, pos):
  return croco.apply_rope(jnp.asarray(x), croco.rope_tables(pos, x.shape[-1]))


def test_patch_positions_row_major():
  pos = croco.patch_positions(2, 3)
  np.testing.assert_array_equal(pos, [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]])
  torch_pos = mini_dust3r_module('blocks').PositionGetter()(1, 25, 32, 'cpu')[0].numpy()
  np.testing.assert_array_equal(croco.patch_positions(25, 32), torch_pos)


def test_rope_matches_formula(rng):
  x = rng.standard_normal((2, 20, 3, 64)).astype(np.float32)
  pos = croco.patch_positions(4, 5)
  np.testing.assert_allclose(np.asarray(_rope(x, pos)), _rope_formula(x, pos),
                             atol=2e-6, rtol=0)


def test_rope_matches_croco_torch(rng):
  """At Reloc3r's largest grid (25×32) so the x frequencies see positions up to 31."""
  x = rng.standard_normal((2, 800, 2, 64)).astype(np.float32)
  pos = croco.patch_positions(25, 32)
  rope = mini_dust3r_module('pos_embed').RoPE2D(freq=100.0)
  # croco's layout is [B, heads, N, D]; ours is [B, N, heads, D].
  ref = rope(torch.from_numpy(x).transpose(1, 2),
             torch.from_numpy(pos).long()[None].expand(2, -1, -1)).transpose(1, 2).numpy()
  ours = np.asarray(_rope(x, pos))
  assert np.max(np.abs(ours - ref)) <= 1e-5 * np.max(np.abs(ref))


def test_rope_preserves_norm_and_relative_positions(rng):
  """A rotation keeps each pair's norm; q·k depends only on the position difference."""
  q = rng.standard_normal((1, 1, 1, 64)).astype(np.float32)
  k = rng.standard_normal((1, 1, 1, 64)).astype(np.float32)
  rotate = lambda t, y, x: np.asarray(_rope(t, np.array([[y, x]])))
  np.testing.assert_allclose(np.linalg.norm(rotate(q, 7, 3)), np.linalg.norm(q), rtol=1e-5)
  a = np.sum(rotate(q, 2, 5) * rotate(k, 1, 1))
  b = np.sum(rotate(q, 11, 9) * rotate(k, 10, 5))
  np.testing.assert_allclose(a, b, rtol=1e-4)


def test_rope_tables_are_host_constants_not_graph_ops(rng):
  """The cos/sin are computed once per position on the host: a block's program evaluates no
  sine or cosine (in the graph, XLA fused them into the rotation, once per head; docs/pose.md)."""
  x = jnp.asarray(rng.standard_normal((1, 20, 32)), jnp.float32)
  rope = croco.rope_tables(croco.patch_positions(4, 5), head_dim=8)
  assert rope[0].shape == rope[1].shape == (1, 20, 1, 8)
  block = croco.EncoderBlock(4)
  params = block.init(jax.random.key(0), x, rope)
  hlo = jax.jit(lambda p, x: block.apply(p, x, rope)).lower(params, x).as_text()
  assert 'cosine' not in hlo and 'sine' not in hlo
  with pytest.raises(TypeError, match='host'):
    jax.jit(lambda pos: croco.rope_tables(pos, 8))(croco.patch_positions(4, 5))
  with pytest.raises(ValueError, match='do not match'):
    croco.apply_rope(jnp.zeros((1, 21, 4, 8)), rope)
