"""SCARED loader on generated synthetic data: shapes, K, neighbours, bad inputs, GT export."""

import shutil

import cv2
import numpy as np
import pytest

from configs import default
from endofast3r_jax.data import images, pipeline, scared, splits, synthetic
from endofast3r_jax.data.errors import DataError


@pytest.fixture(scope='module')
def root(tmp_path_factory):
  path = tmp_path_factory.getbasetemp() / 'synthetic_3x6'
  if not synthetic.is_generated(path):
    synthetic.generate(path, sequences=3, frames=6, seed=0, workers=1)
  return path


def dataset(root, lines, frame_ids=(0, -1, 1), **kw):
  return scared.ScaredDataset(root, lines, frame_ids, 256, 320, **kw)


def test_intrinsics_at_256x320():
  k, k_inv = scared.intrinsics(256, 320)
  np.testing.assert_allclose(k, [[262.4, 0, 160], [0, 261.12, 128], [0, 0, 1]], rtol=1e-6)
  np.testing.assert_allclose(k @ k_inv, np.eye(3), atol=1e-6)


def test_sample_shapes_k_and_neighbours(root):
  lines = splits.read_split(root / 'splits' / 'train_files.txt')
  sample = dataset(root, lines).load(2)
  assert sample['frames'].shape == (3, 256, 320, 3) and sample['frames'].dtype == np.float32
  np.testing.assert_allclose(sample['K'][[0, 1, 0, 1], [0, 1, 2, 2]], [262.4, 261.12, 160, 128],
                             rtol=1e-6)
  line = lines[2]
  for i, offset in enumerate((0, -1, 1)):
    path = scared.image_path(root, line.folder, line.frame + offset)
    np.testing.assert_array_equal(sample['frames'][i], images.read_rgb(path))


def test_batch_from_the_pipeline(root):
  config = default.get_config()
  config.data.update(dataset='synthetic', root=str(root), num_workers=2)
  batch = next(iter(pipeline.eval_batches(config, 'val_files.txt', 3, frame_ids=(0, -1, 1))))
  assert batch['frames'].shape == (3, 3, 256, 320, 3)
  assert batch['K'].shape == batch['K_inv'].shape == (3, 3, 3)
  assert batch['depth_gt'].shape == (3, 256, 320)
  np.testing.assert_allclose(batch['pose_gt'][:, 0], np.tile(np.eye(4), (3, 1, 1)), atol=1e-6)


def test_resize_shrinks_with_area_average():
  image = np.random.default_rng(0).uniform(size=(1024, 1280, 3)).astype(np.float32)
  small = images.resize(image, 256, 320)
  np.testing.assert_allclose(small, image.reshape(256, 4, 320, 4, 3).mean((1, 3)), atol=1e-5)


@pytest.fixture
def broken(root, tmp_path):
  copy = tmp_path / 'data'
  shutil.copytree(root / 'dataset1', copy / 'dataset1')
  return copy


def line_of(root, text='dataset1/keyframe1 3 l', name='bad.txt'):
  (root / name).write_text(f'dataset1/keyframe1 2 l\n{text}\n')
  return splits.read_split(root / name)[1]


def test_missing_neighbour_names_file_and_line(broken):
  (scared.image_path(broken, 'dataset1/keyframe1', 4)).unlink()
  line = line_of(broken)
  with pytest.raises(DataError, match=r'0000000004\.png: image file not found') as info:
    dataset(broken, [line]).load(0)
  assert f'{broken / "bad.txt"}:2' in str(info.value)


def test_corrupt_image_names_file_and_line(broken):
  scared.image_path(broken, 'dataset1/keyframe1', 3).write_bytes(b'\x89PNG not really')
  with pytest.raises(DataError, match=r'0000000003\.png: cannot decode image.*bad\.txt:2'):
    dataset(broken, [line_of(broken)]).load(0)


@pytest.mark.parametrize('size', [(256, 256), (128, 160)])
def test_wrong_size_image_names_file_and_line(broken, size):
  path = scared.image_path(broken, 'dataset1/keyframe1', 2)
  cv2.imwrite(str(path), np.zeros(size + (3,), np.uint8))
  with pytest.raises(DataError, match=rf'0000000002\.png: image is {size[0]}x{size[1]}.*bad\.txt:2'):
    dataset(broken, [line_of(broken)]).load(0)


def test_export_gt_reads_z_channel_and_left_rows(tmp_path):
  data = tmp_path / 'scared'
  rng = np.random.default_rng(0)
  xyz = rng.uniform(1, 100, (2, 1030, 16, 3)).astype(np.float32)  # stacked taller than 1024
  for i, frame in enumerate((5, 9)):
    path = scared.scene_points_path(data, 'dataset1/keyframe3', frame)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), xyz[i][..., ::-1])  # stored in the file as X, Y, Z
  split = tmp_path / 'split'
  split.mkdir()
  (split / 'test_files.txt').write_text('dataset1/keyframe3\t5\tl\ndataset1/keyframe3   9 l')
  out = tmp_path / 'gt_depths.npz'
  scared.main(['export-gt', '--data_path', str(data), '--split', str(split), '--out', str(out)])
  gt = np.load(out)['data']
  assert gt.shape == (2, 1024, 16) and gt.dtype == np.float32
  np.testing.assert_array_equal(gt, xyz[:, :1024, :, 2])
  (split / 'test_files.txt').write_text('dataset1/keyframe3 7 l\n')
  with pytest.raises(DataError, match=r'scene_points000006\.tiff.*test_files\.txt:1'):
    scared.main(['export-gt', '--data_path', str(data), '--split', str(split), '--out', str(out)])
