"""A bag's own metadata.yaml as bad input: nested hundreds of levels deep (the YAML
parsers recurse once per level) or asking for rosbag2's file / message compression
(which no bound here covers).  Both refused in one line naming the metadata.yaml (and the
line of the nesting) by every reader and by the CLIs, exit 2; the plain and the MCAP
chunk-compressed bags read as before."""

from __future__ import annotations

import pathlib
import shutil

import numpy as np
import pytest
from str_dl_estimator import train_cli
from str_driver import bagio

ROOT = pathlib.Path(__file__).resolve().parents[2]
VAL = ROOT / 'bags' / 'healthy_val_01'
DEPTH = 500


def _copy(tmp_path, edit) -> pathlib.Path:
    bag = tmp_path / 'bag'
    shutil.copytree(VAL, bag)
    meta = bag / 'metadata.yaml'
    meta.write_text(edit(meta.read_text()))
    return bag


def _nested_flow(text: str) -> str:             # appended to the top mapping
    return text + '  deep: ' + '[' * DEPTH + ']' * DEPTH + '\n'


def _nested_block(text: str) -> str:            # inside custom_data, one level per line
    deep = ''.join(f'\n{"  " * (k + 2)}k{k}:' for k in range(DEPTH)) + ' 0'
    return text.replace('  custom_data: null', '  custom_data:' + deep)


READERS = {
    'read_run': lambda b: bagio.read_run(b),
    'read_states': lambda b: bagio.read_states(b),
    'read_messages': lambda b: list(bagio.read_messages(b)),
    'recorded_qos': lambda b: bagio.recorded_qos(b),
}


@pytest.mark.parametrize('style', ['flow', 'block'])
@pytest.mark.parametrize('reader', list(READERS))
def test_deeply_nested_metadata_refused_naming_file_and_line(tmp_path, style, reader):
    bag = _copy(tmp_path, _nested_flow if style == 'flow' else _nested_block)
    with pytest.raises(bagio.BagError) as e:
        READERS[reader](bag)
    msg = str(e.value)
    text = (bag / 'metadata.yaml').read_text().splitlines()
    # where the 33rd level opens: the appended line, or the line of key k30 (root, the
    # information mapping and custom_data's own hold k0: the mapping of k30 is the 33rd)
    line = len(text) if style == 'flow' else text.index(f'{"  " * 32}k30:') + 1
    assert msg.startswith(f'{bag / "metadata.yaml"}: nested more than 32 levels deep at '
                          f'line {line} '), msg
    assert '\n' not in msg and 'recursion' not in msg


@pytest.mark.parametrize('mode,fmt', [('file', 'zstd'), ('message', 'zstd'),
                                      ('FILE', 'zstd'), ('', 'zstd')])
def test_rosbag2_compression_refused_in_one_line(tmp_path, mode, fmt):
    bag = _copy(tmp_path, lambda t: t.replace("compression_format: ''",
                                              f"compression_format: '{fmt}'")
                .replace("compression_mode: ''", f"compression_mode: '{mode}'"))
    for read in READERS.values():
        with pytest.raises(bagio.BagError) as e:
            read(bag)
        msg = str(e.value)
        assert msg.startswith(f'{bag / "metadata.yaml"}: rosbag2 compression '), msg
        assert 'not supported' in msg and '\n' not in msg


@pytest.mark.parametrize('mode', ['none', 'NONE'])
def test_compression_mode_none_is_no_compression(tmp_path, mode):
    """rosbag2 may spell 'no compression' as none; such a bag reads as the plain one."""
    bag = _copy(tmp_path, lambda t: t.replace("compression_mode: ''",
                                              f"compression_mode: {mode}"))
    a, b = bagio.read_run(bag).states, bagio.read_run(VAL).states
    assert np.array_equal(a.X, b.X) and np.array_equal(a.step, b.step)


def test_a_few_levels_more_than_rosbag2_writes_still_read(tmp_path):
    deep = '\n    extra: ' + '[' * 20 + ']' * 20
    bag = _copy(tmp_path, lambda t: t.replace('  custom_data: null',
                                              '  custom_data:' + deep))
    assert bagio.read_run(bag).states.n == 720


@pytest.mark.parametrize('edit', ['nested', 'compressed'])
def test_train_exits_2_in_one_line(tmp_path, capfd, edit):
    bag = _copy(tmp_path, _nested_flow if edit == 'nested' else
                (lambda t: t.replace("compression_mode: ''", "compression_mode: file")))
    assert train_cli.main([str(bag), '-o', str(tmp_path / 'w.npz')]) == 2
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and 'metadata.yaml' in err[0], err
