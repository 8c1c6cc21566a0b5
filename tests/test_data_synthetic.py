"""The synthetic set: determinism, layout, and geometric consistency of frames, depth and poses."""

import json
import pathlib
import sys

import cv2
import ml_collections
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from endofast3r_jax import foundation, geometry, losses
from endofast3r_jax.data import scared, splits, synthetic
from endofast3r_jax.data.errors import DataError
from endofast3r_jax.evaluation import depth_metrics


@pytest.fixture(scope='module')
def root(tmp_path_factory):
  path = tmp_path_factory.getbasetemp() / 'synthetic_3x6'
  if not synthetic.is_generated(path):
    synthetic.generate(path, sequences=3, frames=6, seed=0, workers=1)
  return path


def test_deterministic_by_seed(tmp_path):
  for name, seed in (('a', 3), ('b', 3), ('c', 4)):
    synthetic.generate(tmp_path / name, sequences=1, frames=3, seed=seed, height=32, width=40)
  read = lambda name: cv2.imread(str(scared.image_path(tmp_path / name, 'dataset1/keyframe1', 2)))
  np.testing.assert_array_equal(read('a'), read('b'))
  assert not np.array_equal(read('a'), read('c'))


def test_layout_splits_and_gt_files(root):
  for s in (1, 2, 3):
    assert scared.image_path(root, f'dataset{s}/keyframe1', 1).is_file()
  roles = {r: splits.read_split(root / 'splits' / f'{r}_files.txt') for r in ('train', 'val', 'test')}
  assert {l.folder for l in roles['train']} == {'dataset1/keyframe1'}
  assert {l.folder for l in roles['test']} == {'dataset3/keyframe1'}
  assert [l.frame for l in roles['val']] == [2, 3, 4, 5]
  gt = np.load(root / 'splits' / 'gt_depths.npz')['data']
  assert gt.shape == (4, 256, 320) and gt.dtype == np.float32
  np.testing.assert_array_equal(gt[1], synthetic.read_depth(root, roles['test'][1]))
  valid = gt[gt > 0]
  # Depth < MAX_DEPTH is kept; the uint16 PNG's 1 / DEPTH_SCALE mm steps can round it up to it.
  assert (gt > 0).mean() > 0.8 and 5 < valid.min() and valid.max() <= synthetic.MAX_DEPTH
  seq = splits.read_split(root / 'splits' / 'test_files_sequence1.txt')
  assert [l.frame for l in seq] == [1, 2, 3, 4, 5] and seq[0].folder == 'dataset3/keyframe1'
  rel = np.load(root / 'splits' / 'gt_poses_sq1.npz')['data']
  c = np.load(synthetic.poses_path(root, 'dataset3/keyframe1'))['cam_to_world']
  assert rel.shape == (5, 4, 4) and rel.dtype == np.float32
  np.testing.assert_allclose(c[0] @ rel[0] @ rel[1], c[2], atol=1e-4)


def test_held_out_sequences_can_be_longer_with_the_same_start(tmp_path):
  """held_out_frames lengthens the val and test sequences alone: their split lines and
  trajectory files cover the longer sequences, their first poses are those of the shorter
  rendering, and the training sequences are the same files."""
  size = dict(seed=0, height=24, width=30, workers=1)
  synthetic.generate(tmp_path / 'short', sequences=4, frames=5, **size)
  meta = synthetic.generate(tmp_path / 'long', sequences=4, frames=5, held_out_frames=9, **size)
  assert meta['frames'] == 5 and meta['held_out_frames'] == 9
  assert meta['lines'] == {'train': 6, 'val': 7, 'test': 7, 'pose_sequences': 2}
  long_root, short_root = tmp_path / 'long', tmp_path / 'short'
  read = lambda root, role: splits.read_split(root / 'splits' / f'{role}_files.txt')
  assert {l.folder for l in read(long_root, 'train')} == {'dataset1/keyframe1', 'dataset2/keyframe1'}
  assert [l.frame for l in read(long_root, 'test')] == list(range(2, 9))
  assert ((long_root / 'splits' / 'train_files.txt').read_text()
          == (short_root / 'splits' / 'train_files.txt').read_text())
  for k, folder in ((1, 'dataset4/keyframe1'), (2, 'dataset3/keyframe1')):
    trajectory = splits.read_split(long_root / 'splits' / f'test_files_sequence{k}.txt')
    assert [l.frame for l in trajectory] == list(range(1, 9)) and trajectory[0].folder == folder
    assert np.load(long_root / 'splits' / f'gt_poses_sq{k}.npz')['data'].shape == (8, 4, 4)
    poses = lambda root: np.load(synthetic.poses_path(root, folder))['cam_to_world']
    assert poses(long_root).shape == (9, 4, 4)
    np.testing.assert_array_equal(poses(long_root)[:5], poses(short_root))
  for n in (1, 5):
    image = lambda root: (scared.image_path(root, 'dataset2/keyframe1', n)).read_bytes()
    assert image(long_root) == image(short_root)
  assert not scared.image_path(long_root, 'dataset2/keyframe1', 6).exists()


def test_frames_depth_and_pose_agree_geometrically(root):
  """Warping frame n+1 into frame n with GT depth, K and GT pose reproduces frame n."""
  folder, n = 'dataset2/keyframe1', 3
  k, k_inv = scared.intrinsics(256, 320)
  target = cv2.imread(str(scared.image_path(root, folder, n))).astype(np.float32)
  source = cv2.imread(str(scared.image_path(root, folder, n + 1))).astype(np.float32)
  depth = synthetic.read_depth(root, splits.SplitLine(folder, n, 'l'))
  c = np.load(synthetic.poses_path(root, folder))['cam_to_world']
  g = np.linalg.inv(c[n - 1]) @ c[n]  # camera n+1 → camera n, the gt_poses convention
  ys, xs = np.mgrid[0:256, 0:320]
  pix = np.stack([xs, ys, np.ones_like(xs)], -1).reshape(-1, 3).astype(np.float64)
  points = depth.reshape(-1, 1) * (pix @ k_inv.T)

  def warp_error(source_from_target):
    moved = points @ source_from_target[:3, :3].T + source_from_target[:3, 3]
    proj = moved @ k.T
    with np.errstate(divide='ignore', invalid='ignore'):  # invalid GT pixels have depth 0
      uv = (proj[:, :2] / proj[:, 2:]).reshape(256, 320, 2).astype(np.float32)
    warped = cv2.remap(source, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR)
    inside = ((depth > 0) & (uv[..., 0] > 2) & (uv[..., 0] < 317) & (uv[..., 1] > 2)
              & (uv[..., 1] < 253))
    assert inside.mean() > 0.7
    # The light moves with the camera: compare after one global exposure ratio.
    gain = target[inside].sum() / warped[inside].sum()
    return np.abs(gain * warped - target)[inside].mean()

  right, inverted = warp_error(np.linalg.inv(g)), warp_error(g)
  still = warp_error(np.eye(4))
  assert right < 1.5, right  # grey levels of 255
  assert right < 0.25 * still and right < 0.25 * inverted, (right, still, inverted)


def test_the_gt_depth_minimises_the_objectives_photometric_term(root):
  """The demo's photometric term (geometry.warp_by_depth + losses.reprojection_loss, no
  appearance flow) with the GT pose is lowest at the GT depth: a constant map and the GT depth
  scaled by 0.8 or 1.25 all score higher, on both sources."""
  folder, n = 'dataset2/keyframe1', 3
  k, k_inv = scared.intrinsics(256, 320)
  load = lambda m: cv2.imread(str(scared.image_path(root, folder, m)))[..., ::-1].astype(
      np.float32)[None] / 255.0
  depth = synthetic.read_depth(root, splits.SplitLine(folder, n, 'l'))
  depth = np.where(depth > 0, depth, np.median(depth[depth > 0]))[None].astype(np.float32)
  c = np.load(synthetic.poses_path(root, folder))['cam_to_world']
  ones = np.ones((1, 256, 320, 1), np.float32)

  def score(d):
    total = 0.0
    for m in (n - 1, n + 1):
      target_to_source = (np.linalg.inv(c[m - 1]) @ c[n - 1]).astype(np.float32)[None]
      warped = geometry.warp_by_depth(load(m), d, k[None], k_inv[None], target_to_source)
      total += float(losses.reprojection_loss(warped, load(n), ones))
    return total / 2

  right = score(depth)
  others = {'constant': score(np.full_like(depth, np.median(depth))),
            'x0.8': score(0.8 * depth), 'x1.25': score(1.25 * depth)}
  assert all(right < 0.25 * v for v in others.values()), (right, others)


def test_command_line_help(capsys):
  with pytest.raises(SystemExit) as info:
    synthetic.main(['--help'])
  assert info.value.code == 0
  out = capsys.readouterr().out
  for flag in ('--sequences', '--frames', '--seed', '--domain', '--height', '--width'):
    assert flag in out


def _rotation_rates(c2w: np.ndarray) -> np.ndarray:
  rel = np.linalg.inv(c2w[:-1]) @ c2w[1:]
  cos = (np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2
  return np.arccos(np.clip(cos, -1, 1))


def _paths(domain: str, count: int = 6, frames: int = 150):
  """(tube, cam_to_world) of ``count`` random sequences of ``domain``."""
  rng = np.random.default_rng(0)
  for _ in range(count):
    tube = synthetic.random_tube(rng, frames + 20.0, synthetic.DOMAINS[domain])
    yield tube, synthetic.camera_path(rng, tube, frames)


@pytest.mark.parametrize('domain', sorted(synthetic.DOMAINS))
def test_camera_turns_at_a_learnable_rate(domain):
  """SCARED's pose-test trajectories turn by a median 0.0032-0.0035 rad per frame; large view
  angles must come from slow drifts and bends, not fast turns."""
  rates = []
  for _, c2w in _paths(domain):
    rates.append(np.median(_rotation_rates(c2w)))
    steps = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1)
    assert 0.4 < np.median(steps) < 0.9  # mm per frame: forward 0.45-0.75 plus sway
    assert 0.4 < np.median(np.diff(c2w[:, 2, 3])) < 0.8  # forward, down the tube
  assert 0.002 < np.median(rates) < 0.008 and max(rates) < 0.012, rates


def test_camera_goes_off_axis_and_towards_the_wall_but_stays_inside():
  off_axis, view_angles = [], []
  for tube, c2w in _paths('endoscope'):
    z = c2w[:, 2, 3]
    cx, cy = tube.centre(z)
    off_axis.append(np.max(np.hypot(c2w[:, 0, 3] - cx, c2w[:, 1, 3] - cy) / tube.mean_radius(z)))
    # The wall stays a few mm from the lens.
    assert tube.signed(c2w[:, :3, 3].astype(np.float32)).max() < -1.5
    eps = 1e-3
    tangent = np.stack([*(np.array(tube.centre(z + eps)) - np.array(tube.centre(z - eps)))
                        / (2 * eps), np.ones_like(z)], -1)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    view_angles.append(np.degrees(np.arccos((c2w[:, :3, 2] * tangent).sum(-1))))
  assert max(off_axis) > 0.45 and np.median(off_axis) > 0.3, off_axis
  # The horizontal half field of view is 31 degrees: at larger angles the lumen leaves the view.
  angles = np.concatenate(view_angles)
  assert np.percentile(angles, 90) > 25 and angles.max() > 31 and np.median(angles) > 8
  # Within a sequence the view angle changes (stretches towards the wall, not a fixed tilt).
  assert np.median([a.max() - a.min() for a in view_angles]) > 10


def test_radius_folds_and_bends_change_along_and_between_tubes():
  rng = np.random.default_rng(0)
  tubes = [synthetic.random_tube(rng, 200.0) for _ in range(6)]
  z = np.linspace(0, 200, 401)
  radius = np.stack([t.mean_radius(z) for t in tubes])
  folds = np.stack([t.fold_depth(z) for t in tubes])
  along = radius.max(1) / radius.min(1)
  assert np.median(along) > 1.08  # the radius changes along a tube
  assert np.ptp(radius.mean(1)) / radius.mean() > 0.2  # and between tubes
  assert np.median(folds.max(1) / folds.min(1)) > 1.5 and np.ptp(folds.mean(1)) > 0.1
  # Bends: the centre line's direction turns by several degrees over 100 mm.
  turn = []
  for t in tubes:
    cx, cy = t.centre(z)
    slope = np.stack([np.gradient(cx, z), np.gradient(cy, z)], -1)
    turn.append(np.degrees(np.arctan(np.linalg.norm(slope[200:] - slope[:-200], axis=1))).max())
  assert np.median(turn) > 8, turn


def test_lighting_and_field_of_view_vary_by_domain(tmp_path):
  meta = {d: synthetic.generate(tmp_path / d, sequences=2, frames=3, seed=5, height=32, width=40,
                                workers=1, domain=d) for d in synthetic.DOMAINS}
  for domain, m in meta.items():
    assert m['domain'] == domain and m['version'] == synthetic.VERSION
    powers = [s['light_power'] for s in m['scenes']]
    assert abs(powers[0] - powers[1]) > 0.01 * max(powers)
    offsets = np.array([s['light_offset'] for s in m['scenes']])
    assert offsets.shape == (2, 3) and not np.any(offsets[:, 2])
    assert np.all(np.linalg.norm(offsets, axis=1) <= synthetic.DOMAINS[domain].light_offset)
    assert not np.allclose(offsets[0], offsets[1])
    for index, scene in enumerate(m['scenes'], start=1):
      k = np.load(synthetic.intrinsics_path(tmp_path / domain, synthetic.sequence_folder(index)))
      np.testing.assert_allclose(k[[0, 1], [0, 1]],
                                 scene['focal_scale'] * scared.NORMALISED_K[[0, 1], [0, 1]])
      np.testing.assert_array_equal(k[:, 2], scared.NORMALISED_K[:, 2])
  assert [s['focal_scale'] for s in meta['endoscope']['scenes']] == [1.0, 1.0]
  assert [s['texture'] for s in meta['endoscope']['scenes']] == ['tissue', 'tissue']
  # Many draws: the foundation field of view spans 0.7-1.4 x SCARED's focal length.
  rng = np.random.default_rng(0)
  scales = [synthetic.normalised_intrinsics(rng, synthetic.DOMAINS['foundation'])[0, 0] / 0.82
            for _ in range(40)]
  assert 0.7 <= min(scales) < 0.8 and 1.3 < max(scales) <= 1.4
  lights = [synthetic.random_lighting(rng, synthetic.DOMAINS[d], 12.0)
            for d in ('endoscope', 'foundation') for _ in range(40)]
  ambient = np.array([l.ambient for l in lights]).reshape(2, 40)
  offset = np.linalg.norm([l.offset for l in lights], axis=1).reshape(2, 40)
  assert ambient[0].max() <= 0.05 < ambient[1].max() and offset[0].max() < 2 < offset[1].max()


def test_textures_tissue_is_red_generic_is_not():
  rng = np.random.default_rng(0)
  for _ in range(4):
    tissue, _ = synthetic.tissue_texture(rng, 256)
    generic, wet, name = synthetic.generic_texture(rng, 256)
    assert name in synthetic.PALETTES and generic.shape == tissue.shape and wet.shape == (768, 256)
    red_over_green = lambda a: a[..., 0].mean() / a[..., 1].mean()
    assert red_over_green(tissue) > 2.5 and red_over_green(generic) < 1.4


def test_depth_baselines_are_zero_when_images_differ_only_in_scale():
  rng = np.random.default_rng(0)
  depth = rng.uniform(5, 70, (6, 8)).astype(np.float32)  # 2x stays below MAX_DEPTH
  same = synthetic.depth_baselines([depth, 2 * depth, 0.5 * depth])
  assert same['blind_abs_rel'] < 1e-6 and same['gt_spread'] < 1e-6 and same['frames'] == 3
  flat = np.full((6, 8), 40.0, np.float32)
  other = synthetic.depth_baselines([depth, flat])
  # A constant map is exact for the flat image, the mean map exact for neither.
  assert other['gt_spread'] > 0.1 and 0 < other['blind_abs_rel']
  constant = depth_metrics.evaluate_depth([np.ones((6, 8))] * 2, [depth, flat])['abs_rel']
  assert other['constant_abs_rel'] == pytest.approx(constant)


def test_an_image_blind_depth_map_is_a_weak_baseline(tmp_path):
  """One tiny sequence: its GT varies across frames, and its mean inverse depth applied to every
  frame scores far worse than the v2 generator's 0.120 (whose GT spread was 0.127)."""
  synthetic.generate(tmp_path, sequences=1, frames=150, seed=0, height=24, width=30, workers=1)
  stats = synthetic.split_baselines(tmp_path, 'test')
  assert stats['frames'] == 30
  assert stats['gt_spread'] > 0.25 and stats['blind_abs_rel'] > 0.2, stats
  assert stats['blind_abs_rel'] < stats['constant_abs_rel']


def test_stats_command_prints_the_baselines(root, capsys):
  synthetic.main(['stats', '--root', str(root), '--split', 'val'])
  out = json.loads(capsys.readouterr().out)
  assert out == pytest.approx(synthetic.split_baselines(root, 'val'))


def test_a_set_from_another_generator_version_or_domain_is_refused(root, tmp_path):
  meta = json.loads((root / synthetic.METADATA).read_text())
  (tmp_path / synthetic.METADATA).write_text(json.dumps({**meta, 'version': 2}))
  config = ml_collections.ConfigDict({
      'root': str(tmp_path), 'height': 256, 'width': 320,
      'synthetic': {'domain': 'endoscope', 'sequences': 3, 'frames': 6, 'held_out_frames': 0,
                    'seed': 0}})
  with pytest.raises(DataError, match='version 2 of the synthetic generator') as info:
    synthetic.ensure(config)
  assert (f'--out {tmp_path} --domain endoscope --sequences 3 --frames 6 --held_out_frames 6'
          in str(info.value))
  config.root = str(root)
  assert synthetic.ensure(config) == root
  config.synthetic.domain = 'foundation'
  with pytest.raises(DataError, match="holds the 'endoscope' domain"):
    synthetic.ensure(config)


def _objective_landscape():
  sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'tools'))
  import objective_landscape  # pylint: disable=g-import-not-at-top
  return objective_landscape


def test_objective_landscape_perturbs_the_pose_by_the_angles_asked():
  tool = _objective_landscape()
  rng = np.random.default_rng(0)
  poses = np.tile(np.eye(4, dtype=np.float32), (5, 1, 1))
  poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (5, 3))).as_matrix()
  poses[:, :3, 3] = rng.normal([0, 0, 1], 0.3, (5, 3))
  out = tool.perturbed(poses, 10.0, 0.5, np.random.default_rng(1))
  t, u = poses[:, :3, 3], out[:, :3, 3]
  np.testing.assert_allclose(np.linalg.norm(u, axis=1), np.linalg.norm(t, axis=1), rtol=1e-5)
  cos = (t * u).sum(1) / np.linalg.norm(t, axis=1) / np.linalg.norm(u, axis=1)
  np.testing.assert_allclose(np.degrees(np.arccos(cos)), 10.0, atol=1e-3)
  turn = Rotation.from_matrix(out[:, :3, :3] @ np.swapaxes(poses[:, :3, :3], 1, 2))
  np.testing.assert_allclose(np.degrees(turn.magnitude()), 0.5, atol=1e-3)


def test_objective_landscape_is_lowest_at_the_gt_shape_and_flattens_with_pose_error(root):
  """With the GT pose the photometric term is lowest at slope 1 and scale 1, and a map 30 times
  farther (``scales``) costs more; a 20-degree direction error raises the term and shrinks the
  flattened map's extra cost."""
  tool = _objective_landscape()
  data = tool.pairs(foundation.load_sequences(root, 'train', 256, 320), 2)
  right = tool.landscape(data, data['pose'])
  assert np.unravel_index(right.argmin(), right.shape) == (tool.SLOPES.index(1.0),
                                                           tool.SCALES.index(1.0))
  near_far = tool.landscape(data, data['pose'], scales=(1.0, 30.0))
  np.testing.assert_allclose(near_far[:, 0], right[:, tool.SCALES.index(1.0)], rtol=1e-6)
  assert near_far[tool.SLOPES.index(1.0), 1] > near_far[tool.SLOPES.index(1.0), 0]
  wrong = tool.landscape(data, tool.perturbed(data['pose'], 20.0, 0.0, np.random.default_rng(0)))
  gap = lambda table: table[tool.SLOPES.index(0.7)].min() / table[tool.SLOPES.index(1.0)].min()
  assert wrong.min() > 2 * right.min()
  assert gap(wrong) < gap(right)
