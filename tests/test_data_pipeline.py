"""Input pipeline: resumable deterministic order, per-host shards, worker errors, shutdown."""

import numpy as np
import pytest

from configs import default
from endofast3r_jax.data import pipeline, scared, synthetic
from endofast3r_jax.data.errors import DataError


@pytest.fixture(scope='module')
def root(tmp_path_factory):
  path = tmp_path_factory.getbasetemp() / 'synthetic_4x8_small'
  if not synthetic.is_generated(path):
    synthetic.generate(path, sequences=4, frames=8, seed=1, height=32, width=40, workers=1)
  return path


def make_config(root, batch_size=4, workers=2):
  config = default.get_config()
  config.data.update(dataset='synthetic', root=str(root), height=32, width=40,
                     num_workers=workers, prefetch=2)
  config.optim.update(batch_size=batch_size, epochs=2)
  return config


def collect(iterator):
  with iterator as it:
    return list(it)


def assert_same(batches_a, batches_b):
  assert len(batches_a) == len(batches_b)
  for a, b in zip(batches_a, batches_b):
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_epochs_visit_every_sample_once_in_seeded_order(root):
  config = make_config(root)
  spe = pipeline.steps_per_epoch(config)
  assert spe == 12 // 4  # two train sequences of 6 lines
  batches = collect(pipeline.train_batches(config))
  assert len(batches) == 2 * spe
  for epoch in range(2):
    seen = np.concatenate([b['index'] for b in batches[epoch * spe:(epoch + 1) * spe]])
    np.testing.assert_array_equal(np.sort(seen), np.arange(12))
  first = np.concatenate([b['index'] for b in batches[:spe]])
  second = np.concatenate([b['index'] for b in batches[spe:]])
  assert not np.array_equal(first, second)
  b = batches[0]
  assert b['frames'].shape == b['frames_aug'].shape == (4, 3, 32, 40, 3)
  assert b['K'].shape == (4, 3, 3)


def test_resume_at_any_step_and_worker_count_give_identical_batches(root):
  full = collect(pipeline.train_batches(make_config(root)))
  resumed = collect(pipeline.train_batches(make_config(root, workers=3), start_step=4))
  assert_same(full[4:], resumed)
  two = collect(pipeline.train_batches(make_config(root, workers=1), start_step=1, num_steps=2))
  assert_same(full[1:3], two)


def test_host_shards_are_disjoint_and_cover_the_global_batch(root):
  full = collect(pipeline.train_batches(make_config(root), num_steps=3))
  shards = [collect(pipeline.train_batches(make_config(root), num_steps=3, process_index=p,
                                           process_count=2)) for p in range(2)]
  for step, batch in enumerate(full):
    a, b = shards[0][step], shards[1][step]
    assert not set(a['index']) & set(b['index'])
    for key in batch:
      np.testing.assert_array_equal(np.concatenate([a[key], b[key]]), batch[key])
  with pytest.raises(ValueError, match='not divisible'):
    pipeline.train_batches(make_config(root, batch_size=3), process_count=2)


def test_worker_error_is_reraised_naming_step_file_and_line(root, tmp_path):
  copy = tmp_path / 'data'
  synthetic.generate(copy, sequences=1, frames=5, seed=2, height=32, width=40)
  scared.image_path(copy, 'dataset1/keyframe1', 4).unlink()
  config = make_config(copy, batch_size=1)
  with pytest.raises(DataError) as info:
    collect(pipeline.train_batches(config))
  message = str(info.value)
  assert 'train step' in message and '0000000004.png: image file not found' in message
  assert 'train_files.txt:' in message


def test_close_stops_and_eval_batches_keep_order(root):
  iterator = pipeline.train_batches(make_config(root))
  next(iterator)
  iterator.close()
  with pytest.raises(StopIteration):
    next(iterator)
  batches = collect(pipeline.eval_batches(make_config(root), 'test_files.txt', 4))
  assert [len(b['index']) for b in batches] == [4, 2]
  np.testing.assert_array_equal(np.concatenate([b['index'] for b in batches]), np.arange(6))
  assert batches[0]['frames'].shape == (4, 1, 32, 40, 3)
  np.testing.assert_array_equal(batches[0]['frames'], batches[0]['frames_aug'])
  assert batches[0]['depth_gt'].shape == (4, 32, 40)
