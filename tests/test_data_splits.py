"""Split files: the shipped SCARED counts, white-space parsing, malformed lines named."""

import pytest

from endofast3r_jax.data import splits
from endofast3r_jax.data.errors import DataError

ENDOVIS = splits.SHIPPED_SPLITS / 'endovis'


@pytest.mark.parametrize('name, count', [
    ('train_files.txt', 15351), ('val_files.txt', 1705), ('test_files.txt', 551),
    ('test_files_sequence1.txt', 410), ('test_files_sequence2.txt', 833),
    ('3d_reconstruction.txt', 6)])
def test_shipped_split_counts(name, count):
  assert len(splits.read_split(ENDOVIS / name)) == count


def test_space_separated_lines_parse_like_tabs():
  first = splits.read_split(ENDOVIS / 'val_files.txt')[0]  # "dataset2/keyframe3      2       l"
  assert (first.folder, first.frame, first.side) == ('dataset2/keyframe3', 2, 'l')
  line = splits.read_split(ENDOVIS / 'test_files.txt')[205]  # spaces then a tab
  assert (line.folder, line.frame, line.line_no) == ('dataset7/keyframe4', 1446, 206)


def test_pose_sequences_are_consecutive_frames():
  seq1 = splits.read_split(ENDOVIS / 'test_files_sequence1.txt')
  assert {l.folder for l in seq1} == {'dataset5/keyframe4'}
  assert [l.frame for l in seq1] == list(range(1, 411))


@pytest.mark.parametrize('bad, message', [
    ('dataset1/keyframe1 12', 'expected 3 fields'),
    ('dataset1/keyframe1 twelve l', 'not an integer'),
    ('dataset1/keyframe1 12 x', 'side'),
    ('dataset1/keyframe1 12 l extra', 'expected 3 fields')])
def test_malformed_line_names_file_and_line(tmp_path, bad, message):
  path = tmp_path / 'split.txt'
  path.write_text(f'dataset1/keyframe1\t10\tl\n\n{bad}\n')
  with pytest.raises(DataError, match=message) as info:
    splits.read_split(path)
  assert f'{path}:3' in str(info.value)


def test_missing_and_empty_split_files_are_named(tmp_path):
  with pytest.raises(DataError, match='missing.txt'):
    splits.read_split(tmp_path / 'missing.txt')
  (tmp_path / 'empty.txt').write_text('\n')
  with pytest.raises(DataError, match='empty.txt: split file has no samples'):
    splits.read_split(tmp_path / 'empty.txt')


def test_write_then_read_round_trip(tmp_path):
  rows = [('dataset1/keyframe1', 2, 'l'), ('dataset2/keyframe1', 9, 'r')]
  splits.write_split(tmp_path / 's.txt', rows)
  assert [(l.folder, l.frame, l.side) for l in splits.read_split(tmp_path / 's.txt')] == rows
