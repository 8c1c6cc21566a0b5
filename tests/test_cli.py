"""Guardrails of the entry points: checks before anything is built, user errors as one message,
quiet logs, and the persistent compilation cache (train.py, eval.py, predict)."""

import importlib
import logging
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import optax
import pytest

from configs import demo
from configs import scared
from endofast3r_jax import compile_cache
from endofast3r_jax import preflight
from endofast3r_jax import pretrained
from endofast3r_jax.errors import ConfigError
from endofast3r_jax.models import endofast3r
from endofast3r_jax.training import checkpoint
from endofast3r_jax.training import state

REPO = pathlib.Path(__file__).resolve().parents[1]
ALL_EMPTY = ('model.depth.checkpoint, model.pose.checkpoint, model.flow.position_encoder_checkpoint, '
             'model.flow.position_checkpoint, model.flow.transform_encoder_checkpoint, '
             'model.flow.transform_checkpoint are empty: ')


def _run(*args: str, **env: str | None) -> subprocess.CompletedProcess:
  """``python *args`` in the repository; ``env`` entries set (or, with None, unset) variables."""
  merged = {**os.environ, 'JAX_PLATFORMS': 'cpu', **env}
  return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                        timeout=300, env={k: v for k, v in merged.items() if v is not None})


@pytest.mark.parametrize('name', ['scared', 'scared_released', 'hamlyn', 'stereomis',
                                  'ablations.domora', 'ablations.dora', 'ablations.mora',
                                  'ablations.vector_lora'])
def test_configs_for_the_official_weights_refuse_empty_checkpoints(name):
  config = importlib.import_module(f'configs.{name}').get_config()
  [problem] = preflight.checkpoint_problems(config.model)
  assert problem.startswith(ALL_EMPTY) and '--config.model.allow_random_init=True' in problem
  config.model.allow_random_init = True
  assert preflight.checkpoint_problems(config.model) == []


def test_the_demo_loads_its_shipped_foundation_models_and_only_the_flow_nets_start_random():
  model_cfg = demo.get_config().model
  assert preflight.checkpoint_problems(model_cfg) == []
  for path in (model_cfg.depth.checkpoint, model_cfg.pose.checkpoint):
    assert pathlib.Path(path).is_file()
    assert pathlib.Path(path).parent == REPO / 'endofast3r_jax' / 'data' / 'foundation'
  flow = [model_cfg.flow[f'{p}_checkpoint'] for p in ('position_encoder', 'position',
                                                        'transform_encoder', 'transform')]
  assert flow == [''] * 4 and model_cfg.allow_random_init
  # Without the opt-in only the flow nets are named: depth and pose have their files.
  model_cfg.allow_random_init = False
  [problem] = preflight.checkpoint_problems(model_cfg)
  assert problem.startswith(ALL_EMPTY.replace('model.depth.checkpoint, model.pose.checkpoint, ', ''))


def test_load_pretrained_refuses_random_init_unless_opted_in(caplog):
  variables = {'params': {n: {'kernel': np.ones(2)} for n in endofast3r.NETWORKS},
               'batch_stats': {'optical_flow': {}, 'appearance_flow': {}}}
  config = scared.get_config()
  with pytest.raises(ConfigError, match=r'^model\.depth\.checkpoint, model\.pose\.checkpoint'):
    pretrained.load_pretrained(variables, config.model)
  config.model.allow_random_init = True
  with caplog.at_level(logging.WARNING):
    assert pretrained.load_pretrained(variables, config.model) is variables
  assert sum('starts from RANDOM weights' in r.getMessage() for r in caplog.records) == 4


def test_a_given_checkpoint_must_exist_and_flow_paths_come_in_pairs(tmp_path):
  config = demo.get_config()
  missing = tmp_path / 'Reloc3r-512.pth'
  decoder = tmp_path / 'position.pth'
  decoder.write_bytes(b'')
  config.model.pose.checkpoint = str(missing)
  config.model.flow.position_checkpoint = str(decoder)
  assert preflight.checkpoint_problems(config.model) == [
      f'model.pose.checkpoint: {missing} is not a file',
      f"model.flow: give both position_encoder_checkpoint and position_checkpoint, or neither "
      f"(got '', '{decoder}')"]


def test_the_train_splits_first_and_last_samples_are_checked(tmp_path):
  config = scared.get_config()
  config.data.root = str(tmp_path)
  split = REPO / 'endofast3r_jax' / 'data' / 'splits' / 'endovis'
  first_image = tmp_path / 'dataset2' / 'keyframe2' / 'image_02' / 'data' / '0000000626.png'
  val_image = tmp_path / 'dataset2' / 'keyframe3' / 'image_02' / 'data' / '0000000002.png'
  problems = preflight.train_problems(config)
  assert problems[:2] == [
      f'{first_image}: image file not found (split line {split / "train_files.txt"}:1)',
      f'{val_image}: image file not found (split line {split / "val_files.txt"}:1)']
  assert problems[2].startswith(ALL_EMPTY)


def test_train_refuses_the_scared_config_without_checkpoints_and_writes_nothing(tmp_path):
  workdir = tmp_path / 'run'
  proc = _run('train.py', '--config', 'configs/scared.py', f'--workdir={workdir}')
  assert proc.returncode == 1
  assert proc.stderr.splitlines() == [
      'error: data.root is empty: pass --config.data.root=PATH (the layouts: docs/data.md)',
      'error: ' + preflight.checkpoint_problems(scared.get_config().model)[0]]
  assert not workdir.exists()


def test_a_bogus_data_root_is_one_message_and_debug_shows_the_traceback(tmp_path):
  root = tmp_path / 'SCARED'
  args = ('train.py', '--config', 'configs/scared.py', f'--workdir={tmp_path / "run"}',
          f'--config.data.root={root}', '--config.model.allow_random_init=True')
  proc = _run(*args)
  assert proc.returncode == 1
  assert proc.stderr.splitlines() == [f'error: data.root: {root} is not a folder']
  debug = _run(*args, '--debug')
  assert debug.returncode == 1
  assert 'Traceback (most recent call last)' in debug.stderr
  assert f'endofast3r_jax.errors.ConfigError: data.root: {root} is not a folder' in debug.stderr
  assert not (tmp_path / 'run').exists()


def test_eval_and_predict_check_their_inputs_first(tmp_path):
  run = tmp_path / 'run'
  (run / 'checkpoints' / '40').mkdir(parents=True)
  proc = _run('eval.py', '--config', 'configs/scared.py', f'--checkpoint={run}')
  assert proc.returncode == 1
  assert proc.stderr.splitlines() == [
      'error: data.root is empty: pass --config.data.root=PATH (the layouts: docs/data.md)']
  empty = tmp_path / 'empty'
  empty.mkdir()
  proc = _run('-m', 'endofast3r_jax.predict', f'--checkpoint={empty}',
              f'--frames={tmp_path / "video.mp4"}', f'--out={tmp_path / "out"}')
  assert proc.returncode == 1
  assert proc.stderr.splitlines() == [f'error: --checkpoint: no checkpoint in {empty}',
                                      f'error: --frames: {tmp_path / "video.mp4"} does not exist']


RESTORE = """
from endofast3r_jax import cli
from endofast3r_jax.training import checkpoint
cli.run(lambda argv: print(sorted(checkpoint.restore_params(argv[1])['params'])))
"""


def test_orbax_logs_only_with_verbose(tmp_path):
  variables = {'params': {'depth': {'kernel': jax.numpy.ones(3)}}, 'batch_stats': {}}
  ckpt = checkpoint.Checkpointer(str(tmp_path), keep=1, best_metric='abs_rel', async_save=False)
  ckpt.save(state.create(variables, {'main': optax.sgd(1e-3)}, jax.random.PRNGKey(0)),
            data_position={'step': 0}, config_json={})
  ckpt.close()
  quiet = _run('-c', RESTORE, str(tmp_path))
  assert quiet.returncode == 0 and quiet.stdout == "['depth']\n"
  assert quiet.stderr == ''
  verbose = _run('-c', RESTORE, '--verbose', str(tmp_path))
  assert verbose.stdout == "['depth']\n"
  assert 'Restoring checkpoint from' in verbose.stderr and 'read only' in verbose.stderr


def _save_variables(workdir: pathlib.Path, kernel: np.ndarray) -> None:
  variables = {'params': {'depth': {'kernel': jax.numpy.asarray(kernel)},
                          'pose': {'bias': jax.numpy.zeros(2)}},
               'batch_stats': {}}
  ckpt = checkpoint.Checkpointer(str(workdir), keep=1, best_metric='abs_rel', async_save=False)
  ckpt.save(state.create(variables, {'main': optax.sgd(1e-3)}, jax.random.PRNGKey(0)),
            data_position={'step': 0}, config_json={})
  ckpt.close()


def test_compare_checkpoints_names_the_arrays_that_differ(tmp_path):
  """tools/compare_checkpoints.py: the same variables compare equal (status 0); one value
  changed by 1e-7 is found, named, and makes the status 1."""
  kernel = np.linspace(0.0, 1.0, 6, dtype=np.float32)
  changed = kernel.copy()
  changed[3] += np.float32(1e-7)
  for name, values in (('a', kernel), ('b', kernel.copy()), ('c', changed)):
    _save_variables(tmp_path / name, values)
  same = _run('tools/compare_checkpoints.py', str(tmp_path / 'a'), str(tmp_path / 'b'))
  assert same.returncode == 0, same.stderr[-2000:]
  assert same.stdout == 'step latest: 2 arrays, 8 values; 0 differ\n' and same.stderr == ''
  other = _run('tools/compare_checkpoints.py', str(tmp_path / 'a'), str(tmp_path / 'c'),
               '--step', '0')
  assert other.returncode == 1, other.stderr[-2000:]
  lines = other.stdout.splitlines()
  assert lines[0] == 'step 0: 2 arrays, 8 values; 1 differ'
  assert lines[1].startswith("  ['params']['depth']['kernel']: max |difference| ")
  assert float(lines[1].rsplit(' ', 1)[1]) == pytest.approx(float(changed[3] - kernel[3]),
                                                           rel=1e-2)


CACHED = """
import sys
import jax
import jax.numpy as jnp
from configs import demo
from endofast3r_jax import compile_cache
config = demo.get_config()
config.compile_cache_dir = sys.argv[1]
print(compile_cache.enable(config.compile_cache_dir))

def unrolled(x):  # compiles for well over compile_cache.MIN_COMPILE_TIME_SECS
  for i in range(30):
    x = jnp.sin(x @ x.T) + i
  return x

jax.jit(unrolled)(jnp.ones((8, 8))).block_until_ready()
print(jax.config.jax_compilation_cache_dir)
"""


def test_compile_cache_dir_takes_effect(tmp_path):
  cache = tmp_path / 'jax_cache'
  env = {'HOME': str(tmp_path), compile_cache.ENV_VAR: None}
  first = _run('-c', CACHED, '~/jax_cache', **env)
  assert first.returncode == 0, first.stderr[-2000:]
  assert first.stdout.splitlines() == [str(cache)] * 2
  assert any(p.name.startswith('jit_unrolled') for p in cache.iterdir())
  second = _run('-c', CACHED, '~/jax_cache', **env, JAX_LOG_COMPILES='1')
  assert "Persistent compilation cache hit for 'jit_unrolled'" in second.stderr
  off = _run('-c', CACHED, '', **env)
  assert off.stdout.splitlines() == ['None', 'None']


def test_jax_compilation_cache_dir_wins_over_the_config(tmp_path):
  """What keeps the entry points that the tests start out of the user's cache (conftest)."""
  own = tmp_path / 'own'
  proc = _run('-c', CACHED, str(tmp_path / 'config'), **{compile_cache.ENV_VAR: str(own)})
  assert proc.stdout.splitlines() == [str(own)] * 2
  assert not (tmp_path / 'config').exists()


def test_eval_and_train_name_a_missing_released_file(tmp_path):
  """eval.py --weights_folder (run) and train.py's --config.init_from (its checks) name the
  file before anything is built."""
  (tmp_path / 'depth_model.pth').write_bytes(b'')
  data = tmp_path / 'data'
  data.mkdir()
  missing = f'{tmp_path / "pose.pth"} not found'
  proc = _run('eval.py', '--config=configs/scared.py', f'--weights_folder={tmp_path}',
              f'--config.data.root={data}')
  assert proc.returncode == 1 and 'Traceback' not in proc.stderr, proc.stderr
  assert f'error: --weights_folder: {missing}' in proc.stderr, proc.stderr
  config = scared.get_config()
  config.data.root, config.init_from = str(tmp_path / 'no_data'), str(tmp_path)
  problems = preflight.train_problems(config)
  assert f'init_from: {missing}' in '\n'.join(problems)


def test_pose_offset_finds_a_constant_direction_offset(tmp_path):
  """tools/pose_offset.py: a prediction whose unit translations are the GT's plus one constant
  offset (lengths and rotations right) has that offset, and without it the GT's ATE of 0; with
  the GT's lengths it is unchanged; the figures printed are the function's."""
  sys.path.insert(0, str(REPO / 'tools'))
  import pose_offset  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  gt = np.tile(np.eye(4), (40, 1, 1))
  gt[:, :3, 3] = rng.normal([0.0, 0.0, 1.0], 0.3, size=(40, 3)) * rng.uniform(0.5, 1.0, (40, 1))
  length = np.linalg.norm(gt[:, :3, 3], axis=-1, keepdims=True)
  unit = gt[:, :3, 3] / length
  shifted = unit + np.array([0.0, 0.1, 0.0])
  pred = gt.copy()
  pred[:, :3, 3] = shifted / np.linalg.norm(shifted, axis=-1, keepdims=True) * length
  report = pose_offset.offset_report(pred, gt)
  direction = pred[:, :3, 3] / length
  np.testing.assert_allclose(report['offset'], direction.mean(0) - unit.mean(0), atol=1e-12)
  assert report['offset'][1] > 0.05 and report['ate'] > 1e-3
  assert report['ate_gt_length'] == pytest.approx(report['ate'], abs=1e-12)
  assert report['ate_without_offset'] < 0.2 * report['ate']
  assert report['direction_deg_median'] > 1.0
  np.savez(tmp_path / 'gt.npz', data=gt)
  np.savez(tmp_path / 'pred.npz', data=pred)
  out = _run('tools/pose_offset.py', '--gt', str(tmp_path / 'gt.npz'), str(tmp_path / 'pred.npz'))
  assert out.returncode == 0, out.stderr[-2000:]
  assert f'ate {report["ate"]:.4f} ' in out.stdout
