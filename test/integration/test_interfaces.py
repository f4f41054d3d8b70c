"""str_msgs is the public contract: each type crosses a process boundary over DDS, and
bags written with rosbags decode with the independent mcap + mcap-ros2-support reader."""

import pathlib
import sys

import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from conftest import Proc, spin_until

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / 'tools'))
import publish_samples  # noqa: E402

pytestmark = pytest.mark.integration


def _check(received, expected: dict, where: str):
    for field, value in expected.items():
        got = getattr(received, field)
        if isinstance(value, dict):
            _check(got, value, f'{where}.{field}')
        elif isinstance(value, float):
            assert got == value, f'{where}.{field}: {got} != {value}'
        elif isinstance(value, list):
            assert list(got) == value, f'{where}.{field}: {list(got)} != {value}'
        else:
            assert got == value, f'{where}.{field}: {got!r} != {value!r}'


def test_each_message_type_crosses_processes(ros_node, tmp_path):
    from str_msgs import msg as M

    got = {}
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    for name in publish_samples.SAMPLES:
        ros_node.create_subscription(getattr(M, name), f'sample/{name}',
                                     lambda m, n=name: got.setdefault(n, m), qos)
    script = pathlib.Path(publish_samples.__file__)
    pub = Proc([sys.executable, script, '30'], tmp_path / 'pub.log')
    try:
        ok = spin_until(ros_node, lambda: len(got) == len(publish_samples.SAMPLES), 30, [pub])
        assert ok, f'received only {sorted(got)}; publisher said: {pub.output()}'
    finally:
        pub.stop()
    for name, expected in publish_samples.SAMPLES.items():
        m = got[name]
        _check(m, expected, name)
        assert m.header.frame_id == publish_samples.FRAME
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (12, 340000000)
    assert M.FaultEvent.DETECTED == 1 and M.FaultEvent.CLEARED == 2
    assert (M.FaultInjection.NONE, M.FaultInjection.WEIGHT, M.FaultInjection.ELASTIC_BAND,
            M.FaultInjection.CABLE_TIE, M.FaultInjection.MOTOR_SHUTDOWN) == (0, 1, 2, 3, 4)


def test_bag_of_each_type_decodes_with_mcap_reader(tmp_path):
    """rosbags writes; mcap + mcap-ros2-support reads, with the str_msgs definitions."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import serialize_message
    from str_driver import bagio

    bag = tmp_path / 'all_types'
    with bagio.BagWriter(bag) as w:
        for i, name in enumerate(publish_samples.SAMPLES):
            msgtype = f'str_msgs/msg/{name}'
            w.add_topic(f'sample/{name}', msgtype)
            # CDR produced by the real rclpy type support, as the recorder stores it
            w.write(f'sample/{name}', 1_000_000_000 + i, serialize_message(
                publish_samples.build(name)))
    files = list(bag.glob('*.mcap'))
    assert len(files) == 1 and (bag / 'metadata.yaml').exists()
    definitions = bagio.str_msgs_definitions()
    seen = {}
    with open(files[0], 'rb') as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            name = schema.name.split('/')[-1]
            # the schema in the bag is the str_msgs definition (plus its dependencies)
            own = definitions[schema.name].strip().splitlines()
            schema_text = schema.data.decode()
            for line in own:
                line = line.split('#')[0].strip()
                if line:
                    assert ' '.join(line.split()) in ' '.join(schema_text.split()), line
            seen[name] = decoded
    assert sorted(seen) == sorted(publish_samples.SAMPLES)
    for name, expected in publish_samples.SAMPLES.items():
        _check(seen[name], expected, name)
        assert seen[name].header.frame_id == publish_samples.FRAME
