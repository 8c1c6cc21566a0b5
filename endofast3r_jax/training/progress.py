"""The terminal side of a run: a tqdm bar (step/s, loss, ETA) and the end-of-run summary."""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
import sys

import tqdm


class ProgressBar:
  """A tqdm bar over the run's steps that starts at the resumed step; no-op when disabled."""

  def __init__(self, total: int, initial: int, *, enabled: bool = True):
    self.bar = tqdm.tqdm(total=total, initial=initial, unit='step', dynamic_ncols=True,
                         smoothing=0.1, disable=not enabled, file=sys.stderr,
                         desc='train')

  def update(self, n: int = 1, postfix: Mapping[str, float] | None = None) -> None:
    self.bar.update(n)
    if postfix:
      self.bar.set_postfix({k: f'{v:.4g}' for k, v in postfix.items()}, refresh=False)

  def close(self) -> None:
    self.bar.close()


@dataclasses.dataclass
class RunSummary:
  """What a finished run reports (also returned by ``train_and_evaluate``)."""
  workdir: str
  first_step: int
  last_step: int
  seconds: float
  total_skips: int
  last_train: dict[str, float]
  evals: list[tuple[int, dict[str, float]]]
  best_metric: str
  best_step: int | None
  best_value: float | None
  checkpoint_dir: str

  def format(self) -> str:
    steps = self.last_step - self.first_step
    rate = steps / self.seconds if self.seconds > 0 else float('nan')
    lines = [
        '=' * 60,
        f'run finished: steps {self.first_step} -> {self.last_step} '
        f'in {self.seconds / 60:.1f} min ({rate:.2f} step/s)',
        f'skipped (non-finite) updates: {self.total_skips}',
    ]
    losses = {k: v for k, v in self.last_train.items() if k.endswith('/loss')}
    if losses:
      lines.append('last train losses: ' + ', '.join(f'{k}={v:.4f}' for k, v in losses.items()))
    for step, metrics in self.evals:
      if self.best_metric in metrics:
        lines.append(f'  val @ step {step}: {self.best_metric}={metrics[self.best_metric]:.4f}')
    if len(self.evals) >= 2 and all(self.best_metric in m for _, m in (self.evals[0],
                                                                         self.evals[-1])):
      first, last = self.evals[0][1][self.best_metric], self.evals[-1][1][self.best_metric]
      lines.append(f'{self.best_metric}: first {first:.4f} -> last {last:.4f} '
                   f'({100 * (last - first) / first:+.1f}%)')
    if self.best_step is not None:
      lines.append(f'best {self.best_metric}={self.best_value:.4f} at step {self.best_step}')
    lines += [f'checkpoints: {self.checkpoint_dir}', f'metrics: {self.workdir}/metrics.csv',
              '=' * 60]
    return '\n'.join(lines)
