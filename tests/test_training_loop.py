"""End-to-end runs of the training loop on the toy task, in subprocesses (CPU).

- a run killed with SIGKILL mid-epoch, after a checkpoint, and resumed ends bitwise equal to
  an uninterrupted run;
- 2 simulated devices give the 1-device losses at the same global batch (1e-5), and their
  checkpoint restores onto 1 device;
- an injected NaN is skipped and counted; N in a row stop the run with a clear message;
- what a user gets: metrics.csv, TensorBoard events, depth PNGs, checkpoints, validation.

The subprocesses share one persistent compilation cache so that only the first compiles.
"""

import csv
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import training_toy  # pylint: disable=g-import-not-at-top,wrong-import-position
from endofast3r_jax.training import checkpoint as ckpt_lib  # pylint: disable=wrong-import-position
from endofast3r_jax.training import loop  # pylint: disable=wrong-import-position
from endofast3r_jax.training import partition  # pylint: disable=wrong-import-position
from endofast3r_jax.training import step as step_lib  # pylint: disable=wrong-import-position

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'training_toy.py')
# jax's events for one trace of a jitted function and one XLA compile (or cache load) of it.
STEP_EVENTS = {'/jax/core/compile/jaxpr_trace_duration': 'trace',
               '/jax/core/compile/backend_compile_duration': 'compile'}
TRAIN_COLUMNS = ('flow/loss', 'main/loss', 'flow/l1', 'main/reprojection', 'lr')



def _args(workdir, **overrides):
  return [sys.executable, SCRIPT, str(workdir)] + [f'{k}={json.dumps(v)}'
                                                   for k, v in overrides.items()]


def _run(workdir, env, check=True, **overrides):
  proc = subprocess.run(_args(workdir, **overrides), env=env, capture_output=True, text=True,
                        timeout=300)
  if check and proc.returncode:
    raise AssertionError(f'toy run failed ({proc.returncode}):\n{proc.stderr[-4000:]}')
  return proc


def _final_params(workdir):
  with np.load(os.path.join(workdir, 'final_params.npz')) as f:
    return dict(f)


def _train_rows(workdir):
  with open(os.path.join(workdir, 'metrics.csv'), newline='') as f:
    return [r for r in csv.DictReader(f) if r['split'] == 'train']


# Every run below gets a NaN in its 4th batch: resume and multi-device also cover a skip.
NAN = {'nan_steps': [3]}


@pytest.fixture(scope='module')
def reference_proc(tmp_path_factory, subprocess_env):
  """The uninterrupted run: 2 epochs of 6 steps, 1 device, TensorBoard on."""
  workdir = tmp_path_factory.mktemp('reference')
  return workdir, _run(workdir, subprocess_env, **NAN)


@pytest.fixture(scope='module')
def reference_run(reference_proc):
  return reference_proc[0]


def test_run_writes_what_a_user_sees(reference_run):
  rows = _train_rows(reference_run)
  assert [int(r['step']) for r in rows] == [2, 4, 6, 8, 10, 12]
  assert [float(r['lr']) for r in rows] == pytest.approx([3e-3] * 3 + [3e-4] * 3)
  with open(os.path.join(reference_run, 'metrics.csv'), newline='') as f:
    val = [r for r in csv.DictReader(f) if r['split'] == 'val']
  assert [int(r['step']) for r in val] == [0, 6, 12]  # the step-0 baseline, then each epoch
  assert all(0.0 < float(r['abs_rel']) < 1.0 for r in val)
  assert sorted(os.listdir(os.path.join(reference_run, 'images'))) == [
      'step_0000006.png', 'step_0000012.png']
  assert any(n.startswith('events') for n in os.listdir(os.path.join(reference_run,
                                                                     'tensorboard')))
  # keep=2 latest (8, 12) plus the best validated one.
  steps = sorted(int(s) for s in os.listdir(os.path.join(reference_run, 'checkpoints'))
                 if s.isdigit())
  assert steps[-2:] == [8, 12] and set(steps) <= {6, 8, 12}
  variables = ckpt_lib.restore_params(reference_run)
  assert set(variables) == {'params', 'batch_stats'}
  assert set(variables['params']) == {'optical_flow', 'depth', 'pose', 'appearance_flow'}
  config = ckpt_lib.restore_config(reference_run)
  assert config['optim']['steps_per_epoch'] == 6
  best = ckpt_lib.restore_params(reference_run, step='best')
  assert jax.tree.structure(best) == jax.tree.structure(variables)


def test_sigkill_mid_epoch_then_resume_is_bitwise_equal(reference_run, tmp_path,
                                                        subprocess_env):
  workdir = tmp_path / 'killed'
  proc = subprocess.Popen(_args(workdir, sleep_per_step=0.4, **NAN), env=subprocess_env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
  committed = workdir / 'checkpoints' / '4'
  deadline = time.time() + 240
  while not committed.is_dir() and proc.poll() is None and time.time() < deadline:
    time.sleep(0.05)
  assert committed.is_dir(), 'no checkpoint at step 4 before the run ended'
  proc.send_signal(signal.SIGKILL)  # mid-epoch 1: steps 5-6 not done
  proc.wait()
  assert proc.returncode == -signal.SIGKILL
  assert not (workdir / 'final_params.npz').exists()
  _run(workdir, subprocess_env, **NAN)
  want, got = _final_params(reference_run), _final_params(workdir)
  assert want.keys() == got.keys()
  for k in want:
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  assert [r['step'] for r in _train_rows(workdir)] == [r['step'] for r in
                                                       _train_rows(reference_run)]


def test_two_devices_match_one_device_and_restore_on_one(reference_run, tmp_path, subprocess_env):
  workdir = tmp_path / 'two_devices'
  env2 = dict(subprocess_env, XLA_FLAGS=subprocess_env['XLA_FLAGS'] +
              ' --xla_force_host_platform_device_count=2')
  proc = _run(workdir, env2, **NAN, **{'logging.tensorboard': False})
  assert 'data mesh: 2 devices' in proc.stderr
  assert 'malloc: ' in proc.stderr  # on CPU, the malloc the run has (xla_cpu.malloc_library)
  one, two = _train_rows(reference_run), _train_rows(workdir)
  assert len(one) == len(two) == 6
  for r1, r2 in zip(one, two):
    for col in TRAIN_COLUMNS:
      np.testing.assert_allclose(float(r2[col]), float(r1[col]), rtol=1e-5, atol=1e-6,
                                 err_msg=f'step {r1["step"]} {col}')
  want = _final_params(reference_run)
  for k, v in _final_params(workdir).items():
    np.testing.assert_allclose(v, want[k], rtol=1e-5, atol=1e-6, err_msg=k)
  # The checkpoint written on 2 devices restores, whole, onto this 1-device process.
  config = training_toy.toy_config()
  task = training_toy.toy_task(config)
  init_rng, train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
  abstract_vars = jax.eval_shape(task.init_variables, init_rng)
  phases = loop.build_phases(task, abstract_vars['params'], config.optim)
  mesh = loop.step_lib.DataParallel.create()
  abstract = mesh.abstract(jax.eval_shape(
      lambda v: loop.state_lib.create(v, {p.name: p.tx for p in phases}, train_rng),
      abstract_vars))
  checkpointer = ckpt_lib.Checkpointer.from_config(str(workdir), config.checkpoint)
  state, position = checkpointer.restore(abstract)
  checkpointer.close()
  assert int(state.step) == 12 and position['step'] == 12 and position['epoch'] == 2
  assert state.params['depth']['head']['kernel'].sharding.num_devices == 1


def test_nan_is_skipped_and_training_goes_on(reference_proc):
  workdir, proc = reference_proc
  assert 'step 4: non-finite loss or gradient, update skipped (1 in a row, 1 in total)' in \
      proc.stderr
  summary = json.loads(proc.stdout.split('LOSSES ', 1)[1])
  assert summary['total_skips'] == 1 and summary['consecutive_skips'] == 0
  assert np.isfinite(summary['main/loss'])
  rows = _train_rows(workdir)
  assert np.isnan(float(rows[1]['main/loss']))  # steps 3-4: the window holding the NaN
  assert all(np.isfinite(float(r['main/loss'])) for r in rows[2:])


def test_consecutive_nans_stop_with_a_clear_message(tmp_path, subprocess_env):
  proc = _run(tmp_path / 'diverged', subprocess_env, check=False, nan_steps=[1, 2, 3, 4],
              **{'optim.epochs': 1, 'logging.tensorboard': False})
  assert proc.returncode != 0
  assert 'TrainingDivergedError' in proc.stderr
  assert '3 updates in a row had a non-finite loss or gradient' in proc.stderr
  assert 'optim.max_consecutive_skips=3' in proc.stderr


def test_the_train_step_compiles_once_beside_the_initialisation(tmp_path, monkeypatch):
  """The step is traced and compiled on a thread while the run initialises; the loop's first
  step then uses that program, on a fresh run and on a resume, instead of compiling again. The
  init is traced once: its shapes and its program come from one trace."""
  events = []
  traces = []
  toy_init = training_toy.init_variables
  monkeypatch.setattr(training_toy, 'init_variables',
                      lambda rng: traces.append(rng) or toy_init(rng))

  def listen(event, duration, **kwargs):
    del duration
    if event in STEP_EVENTS and kwargs.get('fun_name') in ('train_step', 'jit(train_step)'):
      events.append((STEP_EVENTS[event], threading.current_thread().name))

  init = loop._initial_variables
  init_threads = []

  def recording_init(*args):
    init_threads.append(threading.current_thread().name)
    return init(*args)

  monkeypatch.setattr(loop, '_initial_variables', recording_init)
  once = [('trace', 'compile-train-step'), ('compile', 'compile-train-step')]
  jax.monitoring.register_event_duration_secs_listener(listen)
  try:
    training_toy.run(str(tmp_path), **{'optim.epochs': 1})
    assert events == once and init_threads == ['MainThread'] and len(traces) == 1
    training_toy.run(str(tmp_path), **{'optim.epochs': 2})  # resumes at step 6
    # The resume restores instead; its init shapes come from jit's cache of the same trace.
    assert events == once * 2 and len(init_threads) == 1 and len(traces) == 1
  finally:
    jax.monitoring.unregister_event_duration_listener(listen)
  assert [int(r['step']) for r in _train_rows(tmp_path)] == [2, 4, 6, 8, 10, 12]


def _leaves_by_name(tree):
  return {partition.path_str(path): leaf
          for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_the_init_skips_what_load_pretrained_overwrites():
  """The leaves ``Task.overwritten`` marks start as NaN placeholders and the others are the full
  init's bit for bit; a marked leaf that ``load_pretrained`` leaves alone stops the run."""
  config = training_toy.toy_config()
  full_task = training_toy.toy_task(config)
  rng = jax.random.PRNGKey(3)
  full = _leaves_by_name(jax.jit(full_task.init_variables)(rng))
  marked = sorted(name for name in full if '/depth/' in name)
  assert marked and len(marked) < len(full)
  task = dataclasses.replace(full_task, overwritten=lambda name: name in marked)
  mesh = step_lib.DataParallel.create()
  variables = loop._initial_variables(task, mesh, rng)
  initial = _leaves_by_name(variables)
  assert initial.keys() == full.keys()
  for name, value in initial.items():
    if name in marked:
      assert value.shape == full[name].shape and np.isnan(value).all(), name
    else:
      np.testing.assert_array_equal(np.asarray(value), np.asarray(full[name]), err_msg=name)

  filled = jax.tree_util.tree_map_with_path(
      lambda path, x: np.zeros(x.shape, x.dtype) if partition.path_str(path) in marked else x,
      variables)
  assert loop._check_loaded(task, filled) is filled
  with pytest.raises(RuntimeError, match=re.escape(marked[0])):
    loop._check_loaded(task, variables)
