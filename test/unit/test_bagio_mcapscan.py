"""str_driver.bagio.mcapscan: the fast path of read_run (the metadata.yaml shortcut,
the MCAP walk and its message blocks) gives what the generic reader gives, and
declines what it does not recognise."""

from __future__ import annotations

import pathlib

import numpy as np
from str_driver import bagio
from str_driver.bagio import mcapscan

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / 'bags'
ALL_BAGS = sorted(p for p in BAGS.iterdir() if (p / 'metadata.yaml').exists())


def test_plain_metadata_reader_equals_yaml(tmp_path):
    """The metadata.yaml shortcut of the fast reader gives the YAML's file list on every
    committed bag, and declines (None: the YAML is parsed) anything else."""
    import yaml
    from str_driver.bagio.mcapscan import plain_metadata_files
    for b in ALL_BAGS:
        text = (b / 'metadata.yaml').read_text()
        info = yaml.safe_load(text)['rosbag2_bagfile_information']
        assert plain_metadata_files(text) == info['relative_file_paths']
    text = (ALL_BAGS[0] / 'metadata.yaml').read_text()
    name = yaml.safe_load(text)['rosbag2_bagfile_information']['relative_file_paths'][0]
    for bad in (text.replace("compression_format: ''", 'compression_format: zstd'),
                text.replace('storage_identifier: mcap', 'storage_identifier: sqlite3'),
                text.replace(f'  - {name}\n', f"  - '{name}'\n"),
                text.replace(f'  - {name}\n', f'  - {name}\n  - other dir/x.mcap\n'),
                text.replace('  relative_file_paths:', '  relative_file_paths: []\n  x:'),
                '# comment\n' + text, text + "  storage_identifier: mcap\n"):
        assert bad != text
        assert plain_metadata_files(bad) is None


def test_read_run_message_blocks_split_by_channel_and_size(tmp_path):
    """The fast walker's blocks (consecutive records of one channel and one size) end at a
    record of another channel with the same size, at a payload of another size (a
    longer frame_id) and at the fault injections: read_run equals the generic reader."""
    from str_driver.bagio import (T_TRUNK_STATE, TOPIC_FAULT_INJECTION, TOPIC_STATE,
                                  BagWriter, make_fault_injection, make_trunk_state)
    bag = tmp_path / 'mixed'
    rng = np.random.default_rng(3)
    with BagWriter(bag) as w:
        w.add_topic(TOPIC_STATE, T_TRUNK_STATE)
        w.add_topic('/other/str/state', T_TRUNK_STATE)
        w.add_topic(TOPIC_FAULT_INJECTION, 'str_msgs/msg/FaultInjection')
        k = 0
        for n_block in (40, 1, 17, 15, 3, 60, 16):
            for _ in range(n_block):
                t = 1_000_000 + k * 120_000_000
                frame = 'base' if k % 50 != 7 else 'a_longer_frame'
                w.write(TOPIC_STATE, t, make_trunk_state(t, k, *rng.normal(size=2),
                                                         rng.normal(size=3), frame))
                k += 1
            w.write('/other/str/state', t + 1, make_trunk_state(t + 1, 9000 + k, 0.0, 0.0,
                                                                np.zeros(3), 'base'))
            if n_block == 3:
                w.write(TOPIC_FAULT_INJECTION, t + 2, make_fault_injection(t + 2, k, 2, 'b'))
    items = mcapscan.walk_mcap(next(bag.glob('*.mcap')))
    assert sum(isinstance(m, mcapscan.MessageBlock) for m in items) >= 3   # the fast path ran
    run = bagio.read_run(bag)
    s, inj = bagio.read_states(bag), bagio.read_fault_injections(bag)
    assert np.array_equal(run.states.step, s.step) and np.array_equal(run.states.X, s.X)
    assert np.array_equal(run.states.stamp, s.stamp) and run.injections == inj
    assert run.states.n == 152 and len(inj) == 1
    other = bagio.read_run(bag, topic='/other/str/state')
    assert other.states.n == 7 and np.all(other.states.step >= 9000)
