"""End to end on the synthetic set: a tiny configs/demo.py checkpoint -> eval.py prints the
table; predict writes every output and the PLY / PNGs open with standard readers."""

import json
import pathlib
import subprocess
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import demo
from endofast3r_jax.data import stereomis
from endofast3r_jax.data import synthetic
from endofast3r_jax.models import endofast3r
from endofast3r_jax.training import checkpoint
from endofast3r_jax.training import state

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def demo_run(tmp_path_factory):
  """(config, workdir, data root): 1 synthetic sequence of 8 frames and a step-0 checkpoint."""
  root = tmp_path_factory.mktemp('run')
  data = root / 'data'
  config = demo.get_config()
  config.data.root = str(data)
  synthetic.generate(data, sequences=1, frames=8, seed=0, height=config.data.height,
                     width=config.data.width, workers=1)
  model = endofast3r.build_model(config)
  # Only the depth and pose networks: evaluation and prediction never touch the flow nets,
  # and initialising just these two keeps the test lean (the full init compiles for minutes).
  x = jnp.zeros((1, config.data.height, config.data.width, 3))
  view = model.pose_preprocess(x)
  variables = {'params': {
      'depth': jax.jit(model.depth.init)(jax.random.PRNGKey(0), x)['params'],
      'pose': jax.jit(model.pose.init)(jax.random.PRNGKey(1), view, view)['params'],
  }, 'batch_stats': {}}
  train_state = state.create(variables, {'main': optax.sgd(1e-3)}, jax.random.PRNGKey(0))
  ckpt = checkpoint.Checkpointer(str(root / 'work'), keep=1, best_metric='abs_rel',
                                 async_save=False)
  ckpt.save(train_state, data_position={'step': 0}, config_json=config.to_dict())
  ckpt.close()
  return config, root / 'work', data


def test_eval_on_demo_checkpoint_prints_table(demo_run):
  config, work, data = demo_run
  out = subprocess.run(
      [sys.executable, 'eval.py', '--config', 'configs/demo.py', '--checkpoint', str(work),
       '--step', '0', f'--config.data.root={data}', '--config.eval.batch_size=4'],
      capture_output=True, text=True, cwd=REPO, timeout=600)
  assert out.returncode == 0, out.stderr[-3000:]
  assert '| Dataset | Method | AbsRel↓ | SqRel↓ | RMSE↓ | δ↑ | ATE-T1↓ | ATE-T2↓' in out.stdout
  assert f'| synthetic | Endo-FASt3r ({work}, step 0) |' in out.stdout
  assert '| synthetic 1 |' in out.stdout
  # A --step report goes beside the run's own, which it must not overwrite.
  report = work / 'eval_step_0'
  assert not (work / 'eval_results.json').exists()
  results = json.loads((report / 'eval_results.json').read_text())
  depth = results['depth']['synthetic']
  assert depth['num_frames'] == 6 and 0.0 <= depth['a1'] <= 1.0 and depth['abs_rel'] > 0.0
  pose = results['pose']['synthetic']['1']
  assert pose['num_snippets'] == 6 and np.isfinite(pose['ate_mean'])
  # configs/demo.py keeps the paper's partition: DoMoRA, the DPT neck and head train, the ViT
  # backbone stays frozen.
  model = endofast3r.build_model(config)
  x = jax.ShapeDtypeStruct((1, config.data.height, config.data.width, 3), jnp.float32)
  sizes = {'/'.join(str(k.key) for k in path): leaf.size for path, leaf in
           jax.tree_util.tree_flatten_with_path(
               jax.eval_shape(model.depth.init, jax.random.PRNGKey(0), x)['params'])[0]}
  trains = lambda p: '/adapter/' in p or p.startswith(('neck/', 'head/'))
  np.testing.assert_allclose(results['total_m'], sum(sizes.values()) / 1e6, rtol=1e-9)
  np.testing.assert_allclose(results['train_m'],
                             sum(n for p, n in sizes.items() if trains(p)) / 1e6, rtol=1e-9)
  assert (report / 'eval_results.md').read_text().startswith('| Dataset | Method |')
  exported = report / 'eval_exports'
  assert cv2.imread(str(exported / 'trajectories' / 'synthetic_sq1.png')) is not None
  stamps, c2w = stereomis.read_tum(str(exported / 'trajectories' / 'synthetic_sq1_pred.tum'))
  assert c2w.shape == (8, 4, 4)


def _ply_header(path):
  with open(path, 'rb') as f:
    lines = []
    while not lines or lines[-1] != 'end_header':
      lines.append(f.readline().decode('ascii').strip())
    body = f.read()
  count = int(next(l for l in lines if l.startswith('element vertex')).split()[-1])
  return lines, count, body


def test_predict_with_merged_adapters_writes_all_outputs(demo_run, tmp_path):
  """The un-merged path is the one eval.py runs above; this one folds the adapters."""
  _, work, data = demo_run
  frames = data / synthetic.sequence_folder(1) / 'image_02' / 'data'
  args = [sys.executable, '-m', 'endofast3r_jax.predict', '--checkpoint', str(work),
          '--frames', str(frames), '--out', str(tmp_path), '--max_frames=5', '--ply_every=2',
          '--merge_adapters']
  out = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=600)
  assert out.returncode == 0, out.stderr[-3000:]
  assert 'latency per frame: depth' in out.stdout and 'pose' in out.stdout
  for i in range(5):
    depth = np.load(tmp_path / 'depth' / f'{i:06d}.npy')
    assert depth.shape == (128, 160) and np.isfinite(depth).all() and (depth > 0).all()
    png = cv2.imread(str(tmp_path / 'depth' / f'{i:06d}.png'))
    assert png.shape == (128, 160, 3)
  _, c2w = stereomis.read_tum(str(tmp_path / 'trajectory.tum'))
  assert c2w.shape == (5, 4, 4)
  np.testing.assert_allclose(c2w[0], np.eye(4), atol=1e-7)
  assert cv2.imread(str(tmp_path / 'trajectory.png')) is not None
  header, count, body = _ply_header(tmp_path / 'points.ply')
  assert header[:2] == ['ply', 'format binary_little_endian 1.0'] and count > 0
  assert len(body) == count * (3 * 4 + 3)
