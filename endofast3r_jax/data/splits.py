"""Split files: one sample per line, ``<folder> <frame_index> <side>``, e.g. ``dataset3/keyframe4 390 l``.

The SCARED files separate fields with tabs except on a few lines that use runs of spaces
(docs/data.md), so a line is split on any white space. Blank lines are ignored; any other
line that is not exactly three fields with an integer frame index raises a ``DataError`` naming
the file and the 1-based line number. Three files have no trailing newline, which
``str.splitlines`` handles.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Sequence

from endofast3r_jax.data.errors import DataError

SHIPPED_SPLITS = pathlib.Path(__file__).resolve().parent / 'splits'
SIDES = ('l', 'r')


@dataclasses.dataclass(frozen=True)
class SplitLine:
  """One sample of a split file, with where it came from (for error messages)."""
  folder: str
  frame: int
  side: str
  file: str = ''
  line_no: int = 0

  @property
  def where(self) -> str:
    """``'<file>:<line>'`` (or the line's content when it has no file), for error messages."""
    if self.file:
      return f'{self.file}:{self.line_no}'
    return f'{self.folder} {self.frame} {self.side}'


def parse_line(text: str, file: str = '', line_no: int = 0) -> SplitLine:
  """Parses one non-blank split line; raises ``DataError`` naming ``file:line_no`` when malformed."""
  fields = text.split()
  where = f'{file}:{line_no}' if file else repr(text)
  if len(fields) != 3:
    raise DataError(f'{where}: expected 3 fields "<folder> <frame> <side>", got {len(fields)}: '
                    f'{text.strip()!r}')
  folder, frame, side = fields
  try:
    index = int(frame)
  except ValueError:
    raise DataError(f'{where}: frame index {frame!r} is not an integer: {text.strip()!r}') from None
  if side not in SIDES:
    raise DataError(f'{where}: side {side!r} is not one of {SIDES}: {text.strip()!r}')
  return SplitLine(folder, index, side, file, line_no)


def read_split(path: str | os.PathLike[str]) -> list[SplitLine]:
  """All samples of a split file, in file order."""
  path = pathlib.Path(path)
  try:
    text = path.read_text()
  except OSError as e:
    raise DataError(f'{path}: cannot read split file: {e}') from e
  lines = [parse_line(t, str(path), i + 1) for i, t in enumerate(text.splitlines()) if t.strip()]
  if not lines:
    raise DataError(f'{path}: split file has no samples')
  return lines


def write_split(path: str | os.PathLike[str], lines: Sequence[tuple[str, int, str]]) -> None:
  """Writes ``(folder, frame, side)`` tuples as tab-separated lines, the SCARED format."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(''.join(f'{f}\t{n}\t{s}\n' for f, n, s in lines))


def split_dir(data_cfg) -> pathlib.Path:
  """Where ``data_cfg``'s split files live.

  ``data_cfg.split_dir`` when set; else ``<root>/splits`` for the synthetic set (the generator
  writes its splits there); else the files shipped in ``endofast3r_jax/data/splits/<split>``.
  """
  if data_cfg.split_dir:
    return pathlib.Path(data_cfg.split_dir)
  if data_cfg.dataset == 'synthetic':
    return pathlib.Path(data_cfg.root) / 'splits'
  return SHIPPED_SPLITS / data_cfg.split


def resolve(data_cfg, split_file: str | os.PathLike[str]) -> pathlib.Path:
  """``split_file`` as given when it is an existing path, else relative to ``split_dir``."""
  path = pathlib.Path(split_file)
  if path.is_file():
    return path
  return split_dir(data_cfg) / path
