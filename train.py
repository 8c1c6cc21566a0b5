r"""Train Endo-FASt3r.

    python train.py --config configs/scared.py --workdir runs/NAME [--resume] [--summary]
    python train.py --config configs/demo.py --workdir runs/demo --config.optim.epochs=2

Every field of the config (see configs/default.py, which documents each one) can be
overridden as ``--config.<field>=<value>``. The same command trains on one CPU, one GPU, all
local accelerators (data-parallel over a ``data`` mesh) or many hosts
(``--config.devices.distributed=True``; see docs/training.md).

The workdir receives ``checkpoints/`` (orbax), ``metrics.csv``, ``tensorboard/`` and
``images/``. A run restarted on the same workdir resumes from its latest checkpoint.

Before anything is built or written, the data root, the splits' first and last samples and
every checkpoint path are checked; a problem is one message and exit status 1 (``--debug``:
with the traceback). ``--verbose`` shows orbax's and JAX's logs.
"""

from __future__ import annotations

import json

from absl import app
from absl import flags
from ml_collections import config_flags

from endofast3r_jax import cli
from endofast3r_jax import compile_cache
from endofast3r_jax import preflight

_CONFIG = config_flags.DEFINE_config_file(
    'config', None, 'Python config file (e.g. configs/scared.py); override fields with '
    '--config.<field>=<value>.', lock_config=True)
_WORKDIR = flags.DEFINE_string(
    'workdir', None, 'Run directory: checkpoints, metrics.csv, TensorBoard events, images.')
_RESUME = flags.DEFINE_bool(
    'resume', None, '--resume: require a checkpoint in the workdir and continue from it. '
    '--noresume: refuse a workdir that already holds one. Unset (default): resume when there '
    'is one, else start fresh.')
_SUMMARY = flags.DEFINE_bool(
    'summary', False, 'Print the parameter summary (total / trainable / adapter per network) '
    'and exit; its last line is the same as JSON.')


def _summary(config) -> None:
  # pylint: disable=g-import-not-at-top
  import jax
  from endofast3r_jax.models import endofast3r
  from endofast3r_jax.training import summary
  # pylint: enable=g-import-not-at-top
  model = endofast3r.build_model(config)
  abstract = jax.eval_shape(lambda rng: endofast3r.init_variables(model, rng, config),
                            jax.random.PRNGKey(config.seed))
  table, stats = summary.parameter_summary(abstract['params'], config.trainable.to_dict())
  print(table)
  print(json.dumps(stats))


def main(argv) -> None:
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  if config is None:
    raise app.UsageError('--config is required, e.g. --config configs/demo.py')
  workdir = _WORKDIR.value or config.workdir
  if not (workdir or _SUMMARY.value):
    raise app.UsageError('--workdir (or --config.workdir) is required')
  if not _SUMMARY.value:
    preflight.require(preflight.train_problems(config))
  compile_cache.enable(config.compile_cache_dir)
  # pylint: disable=g-import-not-at-top
  from endofast3r_jax.training import loop
  # pylint: enable=g-import-not-at-top
  loop.initialize_distributed(config.devices)  # before any JAX computation
  if _SUMMARY.value:
    _summary(config)
    return
  summary = loop.train_and_evaluate(config, workdir, resume=_RESUME.value)
  print(summary.format())


if __name__ == '__main__':
  cli.run(main)
