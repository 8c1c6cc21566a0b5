"""Pose heads vs a PyTorch head on the same tokens; SVD orthogonalisation; Rodrigues."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import traverse_util
from scipy.spatial.transform import Rotation

from endofast3r_jax import geometry
from endofast3r_jax.models.reloc3r import PoseHead, svd_orthogonalize
from endofast3r_jax.weights.reloc3r import convert_reloc3r_state_dict
from tests.pose_torch_reference import TorchPoseHead, randomize_, torch_svd_orthogonalize

GRID = (4, 5)


@pytest.mark.parametrize('kind', ['reloc3r', 'reloc3rx'])
def test_head_matches_torch(kind, rng):
  """Real widths (768 → 1024), 2 pairs, tokens on a 4×5 grid."""
  torch_head = TorchPoseHead(kind)
  sd = randomize_(torch_head, seed=1)
  if kind == 'reloc3rx':  # larger outputs so the 0.001 scale still gives visible rotations
    torch_head.fc_rot.weight.data *= 300.0
    torch_head.fc_t.weight.data *= 300.0
    sd = {k: v.detach().numpy().copy() for k, v in torch_head.state_dict().items()}
  flat = convert_reloc3r_state_dict({f'pose_head.{k}': v for k, v in sd.items()})
  params = traverse_util.unflatten_dict({k[len('head/'):]: v for k, v in flat.items()}, sep='/')
  tokens = rng.standard_normal((2, GRID[0] * GRID[1], 768)).astype(np.float32)
  ref = torch_head(torch.from_numpy(tokens), GRID).detach().numpy()
  head = PoseHead(kind)
  template = jax.eval_shape(lambda key: head.init(key, tokens, GRID), jax.random.PRNGKey(0))
  assert jax.tree.map(np.shape, params) == jax.tree.map(lambda t: t.shape, template['params'])
  ours = np.asarray(head.apply({'params': params}, tokens, GRID))
  np.testing.assert_allclose(ours, ref, atol=2e-5, rtol=0)
  rotation = ours[:, :3, :3]
  np.testing.assert_allclose(rotation @ rotation.transpose(0, 2, 1),
                             np.broadcast_to(np.eye(3), rotation.shape), atol=1e-5)
  np.testing.assert_allclose(ours[:, 3], np.broadcast_to([0, 0, 0, 1], (2, 4)))
  if kind == 'reloc3rx':
    assert np.max(np.abs(rotation - np.eye(3))) > 1e-3  # a real rotation was exercised


def test_head_param_count_and_fresh_init():
  """9,196,556 parameters for the 9-D head (docs/pose.md); reloc3rx uses torch's init."""
  tokens = jnp.zeros((1, 20, 768))
  shapes = jax.eval_shape(lambda k: PoseHead('reloc3r').init(k, tokens, GRID),
                          jax.random.PRNGKey(0))
  assert sum(x.size for x in jax.tree.leaves(shapes)) == 9_196_556
  fresh = jax.jit(lambda k: PoseHead('reloc3rx').init(k, tokens, GRID))(jax.random.PRNGKey(0))
  fresh = fresh['params']
  for leaf, fan_in in ((fresh['fc_t']['kernel'], 1024), (fresh['proj']['bias'], 768),
                       (fresh['res_conv_0']['res_conv1']['kernel'], 1024)):
    bound = 1.0 / np.sqrt(fan_in)  # kaiming_uniform(a=√5) and torch's bias rule
    assert 0.95 * bound < np.max(np.abs(leaf)) <= bound
  assert fresh['fc_rot']['kernel'].shape == (1024, 3)


def test_svd_orthogonalize_matches_torch_and_is_proper(rng):
  m = rng.standard_normal((64, 3, 3)).astype(np.float32)
  m[:8] = -np.abs(m[:8]) * np.array([1, 1, -1])  # mixed signs, several with det < 0
  ours = np.asarray(svd_orthogonalize(m))
  ref = torch_svd_orthogonalize(torch.from_numpy(m)).numpy()
  np.testing.assert_allclose(ours, ref, atol=2e-5)
  np.testing.assert_allclose(np.linalg.det(ours), 1.0, atol=1e-5)
  np.testing.assert_allclose(ours @ ours.transpose(0, 2, 1),
                             np.broadcast_to(np.eye(3), ours.shape), atol=1e-5)
  reflection = np.diag([1.0, 1.0, -1.0]).astype(np.float32)
  assert np.linalg.det(np.asarray(svd_orthogonalize(reflection[None])))[0] == pytest.approx(1.0)
  rot = Rotation.random(4, random_state=0).as_matrix().astype(np.float32)
  np.testing.assert_allclose(np.asarray(svd_orthogonalize(rot * 3.0)), rot, atol=1e-5)


def _closed_form(v: np.ndarray) -> np.ndarray:
  theta = np.linalg.norm(v, axis=-1, keepdims=True)
  a = v / (theta + 1e-7)
  k = np.zeros(v.shape[:-1] + (3, 3))
  k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
  k = k - np.swapaxes(k, -1, -2)
  c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
  return c * np.eye(3) + (1 - c) * a[..., :, None] * a[..., None, :] + s * k


@pytest.mark.parametrize('scale', [1.0, 1e-3, 1e-6, 0.0])
def test_rodrigues_closed_form_and_scipy(scale, rng):
  v = (rng.standard_normal((32, 3)) * scale).astype(np.float32)
  ours = np.asarray(geometry.rodrigues(jnp.asarray(v)))
  np.testing.assert_allclose(ours, _closed_form(v.astype(np.float64)), atol=1e-6)
  # scipy is exact at any angle; the 1e-7 eps costs at most ~|v|·1e-7/(|v|+1e-7) near zero.
  scipy_rotation = Rotation.from_rotvec(v.astype(np.float64)).as_matrix()
  np.testing.assert_allclose(ours, scipy_rotation, atol=2e-6)


def test_reloc3rx_pose_composition(rng):
  """T = [R | t] = Trans(t)·R with both network outputs scaled by 0.001."""
  v, t = rng.standard_normal((5, 3)), rng.standard_normal((5, 3))
  pose = np.asarray(geometry.pose_from_axis_angle(jnp.asarray(v, jnp.float32),
                                                  jnp.asarray(t, jnp.float32)))
  np.testing.assert_allclose(pose[:, :3, :3], Rotation.from_rotvec(v).as_matrix(), atol=2e-6)
  np.testing.assert_allclose(pose[:, :3, 3], t, atol=1e-6)
