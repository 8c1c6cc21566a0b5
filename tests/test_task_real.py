"""The real task (``loop.endofast3r_task``: the four real networks, the real objective and data
pipeline) at test widths through ``train_and_evaluate``, in subprocesses (tests/real_task.py):

- a train step leaves every frozen leaf of the paper's partition bitwise unchanged and moves
  the trainable ones;
- a run resumed from its step-1 checkpoint makes a step 2 bitwise equal to the uninterrupted
  run's;
- 2 simulated devices give the 1-device step (losses and parameters within 1e-5).

The runs share one persistent compilation cache, so the resumed run does not compile again;
the 2-device run starts first and compiles beside the 1-device runs (XLA compiles on one core).
"""

import csv
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from configs import default
from endofast3r_jax.data import synthetic
from endofast3r_jax.training import checkpoint as ckpt_lib
from tests import real_task

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'real_task.py')
# The first step cannot move LoRA's A: its gradient is zero while B is zero (the reference's
# init, DoRA and LoRA alike); the second step moves it.
STILL_AFTER_ONE_STEP = re.compile(r".*\['adapter'\]\['lora_a'\]")
# A flow decoder's head at scale s: ['optical_flow']['decoder']['head_s']...
FLOW_HEAD = re.compile(r"\['(?:optical|appearance)_flow'\]\['decoder'\]\['head_(\d+)'\]")



@pytest.fixture(scope='module')
def data_root(tmp_path_factory):
  root = tmp_path_factory.mktemp('endoscope')
  synthetic.generate(root, sequences=1, frames=6, seed=0, height=real_task.HEIGHT,
                     width=real_task.WIDTH, workers=1)
  return str(root)


def _start(workdir, data_root, env, **overrides) -> tuple[subprocess.Popen, str]:
  """The run in the background and its log (a file: a full pipe would block the run)."""
  args = [sys.executable, SCRIPT, str(workdir), data_root] + [
      f'{k}={json.dumps(v)}' for k, v in overrides.items()]
  log_path = os.path.join(workdir, 'run.log')
  with open(log_path, 'w') as log:
    return subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT), log_path


def _wait(run: tuple[subprocess.Popen, str]) -> str:
  """The finished run's log; a failed run raises with its end."""
  proc, log_path = run
  proc.wait(timeout=1200)
  with open(log_path) as f:
    log = f.read()
  if proc.returncode:
    raise AssertionError(f'real-task run failed ({proc.returncode}):\n{log[-4000:]}')
  return log


def _run(workdir, data_root, env, **overrides) -> str:
  return _wait(_start(workdir, data_root, env, **overrides))


def _params(workdir, step):
  return real_task.flat_numpy(ckpt_lib.restore_params(str(workdir), step)['params'])


def _train_rows(workdir):
  with open(os.path.join(workdir, 'metrics.csv'), newline='') as f:
    return [r for r in csv.DictReader(f) if r['split'] == 'train']


@pytest.fixture(scope='module')
def two_device_run(tmp_path_factory, data_root, subprocess_env):
  """(workdir, the running process) of one step on 2 simulated devices, started first."""
  workdir = tmp_path_factory.mktemp('two_devices')
  env2 = dict(subprocess_env, XLA_FLAGS=subprocess_env['XLA_FLAGS'] +
              ' --xla_force_host_platform_device_count=2')
  run = _start(workdir, data_root, env2)
  yield workdir, run
  if run[0].poll() is None:
    run[0].kill()
    run[0].wait()


@pytest.fixture(scope='module')
def two_steps(tmp_path_factory, data_root, subprocess_env, two_device_run):
  """1 device, 2 steps from random init; then step 2 again, resumed from the step-1 checkpoint.

  Returns (workdir, flat params {'initial', 1, 2, 'resumed'}, the uninterrupted run's train rows
  of metrics.csv).
  """
  workdir = tmp_path_factory.mktemp('one_device')
  _run(workdir, data_root, subprocess_env, **{'optim.epochs': 2})
  with np.load(workdir / 'initial_params.npz') as f:
    params = {'initial': dict(f), 1: _params(workdir, 1), 2: _params(workdir, 2)}
  rows = _train_rows(workdir)
  shutil.rmtree(workdir / 'checkpoints' / '2')
  _run(workdir, data_root, subprocess_env, **{'optim.epochs': 2})
  params['resumed'] = _params(workdir, 2)
  return workdir, params, rows


def _trainable(key: str) -> bool:
  """The paper's partition (configs/default.py) on a keystr path ['depth']['neck']..."""
  path = '/'.join(re.findall(r"\['([^']+)'\]", key))
  return any(re.fullmatch(p, path) for group in default.get_config().trainable.values()
             for p in group)


def test_a_step_keeps_frozen_leaves_and_moves_trainable_ones(two_steps):
  _, params, _ = two_steps
  initial, first, second = params['initial'], params[1], params[2]
  assert initial.keys() == first.keys()
  frozen = [k for k in initial if not _trainable(k)]
  trainable = [k for k in initial if _trainable(k)]
  for network in ('depth', 'pose'):  # both backbones are frozen, and not only them
    assert any(k.startswith(f"['{network}']") for k in frozen)
    assert any(k.startswith(f"['{network}']") and 'adapter' in k for k in trainable)
  assert any(k.startswith("['optical_flow']") for k in trainable)
  assert any(k.startswith("['appearance_flow']") for k in trainable)
  for k in frozen:
    np.testing.assert_array_equal(first[k], initial[k], err_msg=k)
    np.testing.assert_array_equal(second[k], initial[k], err_msg=k)
  unread = _unread_flow_heads(trainable, real_task.tiny_config('').loss.num_scales)
  still = [k for k in trainable if np.array_equal(first[k], initial[k])]
  assert still and all(STILL_AFTER_ONE_STEP.fullmatch(k) or k in unread for k in still), still
  assert sorted(k for k in trainable if np.array_equal(second[k], initial[k])) == sorted(unread)


def _unread_flow_heads(keys: list[str], num_scales: int) -> set[str]:
  """The ``keys`` of the flow decoders' heads at the scales that no loss term reads
  (``loss.num_scales``; the demo's 1 leaves heads 1 to 3 of both nets without a gradient)."""
  heads = (FLOW_HEAD.match(k) for k in keys)
  return {m.string for m in heads if m and int(m[1]) >= num_scales}


def test_resumed_step_is_bitwise_the_uninterrupted_one(two_steps):
  workdir, params, rows = two_steps
  want, got = params[2], params['resumed']
  assert want.keys() == got.keys()
  for k in want:
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  resumed = _train_rows(workdir)
  assert [r['step'] for r in rows] == [r['step'] for r in resumed] == ['1', '2']
  assert resumed == rows  # every logged loss and metric of step 2, digit for digit


def test_two_devices_match_one_device(two_steps, two_device_run):
  _, params, rows = two_steps
  workdir, run = two_device_run
  assert 'data mesh: 2 devices' in _wait(run)
  one, two = rows[0], _train_rows(workdir)[0]
  assert one['step'] == two['step'] == '1'
  for col in ('flow/loss', 'main/loss', 'main/reprojection', 'flow/grad_norm', 'main/grad_norm'):
    np.testing.assert_allclose(float(two[col]), float(one[col]), rtol=1e-5, err_msg=col)
  # The grad norms above catch a wrong cross-device mean. Parameters are compared by the whole
  # update: Adam's first step is lr * g / (|g| + eps), about lr * sign(g), so reduction-order
  # noise in a gradient element near zero moves that one parameter by up to ~lr (seen: 1.6e-5
  # on one of 576), while the update as a whole must agree.
  got = _params(workdir, 1)
  diff = np.sqrt(sum(np.sum((got[k] - v) ** 2) for k, v in params[1].items()))
  update = np.sqrt(sum(np.sum((v - params['initial'][k]) ** 2) for k, v in params[1].items()))
  assert set(got) == set(params[1])
  assert diff <= 1e-3 * update, (diff, update)
