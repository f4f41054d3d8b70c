"""The live view's schemas and the shipped Foxglove layout, without ROS.

- every `ros2msg` schema the live view advertises is byte for byte the schema record of the
  same type in the project's bags (the committed dataset and a bag the bag writer makes), so
  one Foxglove layout reads a bag and the live view alike;
- a schema is complete on its own: an independent decoder (mcap-ros2-support, the one MCAP
  tools use) built from the schema text alone decodes CDR made by rosbags;
- the layout file is a well-formed Foxglove layout whose every message path names a topic
  the live view serves and a field (and array index) that exists in that topic's type.
"""

from __future__ import annotations

import json
import pathlib
import re

import pytest
from mcap.reader import make_reader

from str_fault_monitor.nodes import live_topics

ROOT = pathlib.Path(__file__).resolve().parents[2]
LAYOUT = ROOT / 'src' / 'str_fault_monitor' / 'config' / 'foxglove_layout.json'
TYPES = dict(live_topics.LIVE_TOPICS)


def _bag_schemas(mcap_file: pathlib.Path) -> dict[str, tuple[str, str]]:
    with open(mcap_file, 'rb') as f:
        summary = make_reader(f).get_summary()
    return {s.name: (s.encoding, s.data.decode()) for s in summary.schemas.values()}


def test_schemas_equal_the_committed_bags():
    schemas = _bag_schemas(ROOT / 'bags' / 'tie_trial1' / 'tie_trial1.mcap')
    assert 'str_msgs/msg/TrunkState' in schemas and 'str_msgs/msg/FaultInjection' in schemas
    for name, (encoding, text) in schemas.items():
        assert encoding == live_topics.SCHEMA_ENCODING
        assert live_topics.ros2msg_schema(name) == text, name


def test_schemas_equal_what_the_bag_writer_writes(tmp_path):
    from str_driver import bagio

    with bagio.BagWriter(tmp_path / 'b') as w:
        for topic, (msgtype, _) in bagio.GRAPH_TOPICS.items():
            w.add_topic(topic, msgtype)
    schemas = _bag_schemas(next((tmp_path / 'b').glob('*.mcap')))
    assert set(schemas) == {t for t, _ in bagio.GRAPH_TOPICS.values()}
    for name, (_, text) in schemas.items():
        assert live_topics.ros2msg_schema(name) == text, name


@pytest.mark.parametrize('msgtype', sorted(set(TYPES.values())))
def test_schema_alone_decodes_cdr(msgtype):
    from mcap_ros2._dynamic import generate_dynamic

    store = live_topics.typestore()
    cls = store.types[msgtype]
    msg = _example(store, msgtype, cls)
    data = bytes(store.serialize_cdr(msg, msgtype))
    decoded = generate_dynamic(msgtype, live_topics.ros2msg_schema(msgtype))[msgtype](data)
    _assert_same(store, msgtype, msg, decoded)
    if msgtype == 'str_msgs/msg/ProfileStatistics':
        assert decoded.step == 42 and list(decoded.profile) == ['default', 'cusum']


def _assert_same(store, msgtype, a, b, where=''):
    for fname, (node, arg) in store.fielddefs[msgtype][1]:
        va, vb = getattr(a, fname), getattr(b, fname)
        if node == 2:
            _assert_same(store, arg, va, vb, f'{where}.{fname}')
        elif node in (3, 4) and arg[0][0] == 2:
            assert len(va) == len(vb), f'{msgtype}{where}.{fname}'
            for x, y in zip(va, vb):
                _assert_same(store, arg[0][1], x, y, f'{where}.{fname}[]')
        elif node in (3, 4):
            assert list(va) == list(vb), f'{msgtype}{where}.{fname}'
        else:
            assert va == vb, f'{msgtype}{where}.{fname}'


def _example(store, msgtype, cls):
    """A message of the type with a few non-default values (the rest zero / empty)."""
    import numpy as np

    def build(name):
        c = store.types[name]
        kwargs = {}
        for fname, (node, arg) in store.fielddefs[name][1]:
            if node == 1:  # base
                kwargs[fname] = '' if arg[0] == 'string' else (
                    False if arg[0] == 'bool' else 0 if 'int' in arg[0] or arg[0] == 'octet'
                    else 0.0)
            elif node == 2:  # nested
                kwargs[fname] = build(arg)
            elif node == 3:  # fixed array
                inner, count = arg
                dtype = {'bool': bool, 'float64': np.float64, 'uint8': np.uint8}.get(
                    inner[1][0] if inner[0] == 1 else '', None)
                kwargs[fname] = (np.zeros(count, dtype=dtype) if dtype is not None
                                 else [build(inner[1]) for _ in range(count)])
            else:  # sequence
                inner = arg[0]
                kwargs[fname] = ([] if inner[0] != 1 or inner[1][0] == 'string'
                                 else np.zeros(0, dtype={'bool': bool}.get(inner[1][0],
                                                                           np.float64)))
        return c(**kwargs)

    msg = build(msgtype)
    if hasattr(msg, 'header'):
        msg.header.stamp.sec = 7
    if msgtype == 'str_msgs/msg/ProfileStatistics':
        msg.step = 42
        msg.profile = ['default', 'cusum']
        msg.kind = ['estimate norm_error', 'loop(one_step) cusum']
        msg.statistic = np.array([0.5, 2.5])
        msg.threshold = np.array([1.0, 2.0])
        msg.active = np.array([True, True])
        msg.fault = np.array([False, True])
    return msg


def test_unknown_type_is_refused_with_its_name():
    with pytest.raises(ValueError, match='nope_msgs/msg/Nope'):
        live_topics.ros2msg_schema('nope_msgs/msg/Nope')


# ------------------------------------------------------------------------ the layout

def _panel_ids(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert node['direction'] in ('row', 'column')
    assert 0 < node.get('splitPercentage', 50) < 100
    return _panel_ids(node['first']) + _panel_ids(node['second'])


def _message_paths(config) -> list[str]:
    out = []
    for key in ('topicPath', 'topicToRender'):
        if key in config:
            out.append(config[key])
    if 'xAxisPath' in config:
        out.append(config['xAxisPath']['value'])
    for p in config.get('paths', []):
        out.append(p['value'])
    return out


def _check_path(path: str) -> None:
    """Topic served by the live view (default namespace), field chain present in its type."""
    served = {('/' + t.lstrip('/')): ty for t, ty in live_topics.LIVE_TOPICS}
    topic = max((t for t in served if path == t or path.startswith(t + '.')), key=len,
                default=None)
    assert topic is not None, f'{path}: topic not served by the live view'
    store = live_topics.typestore()
    typ = served[topic]
    rest = path[len(topic):].lstrip('.')
    for token in filter(None, rest.split('.')):
        m = re.fullmatch(r'(\w+)(?:\[(\d+)\])?', token)
        assert m, f'{path}: cannot parse {token!r}'
        fields = dict(store.fielddefs[typ][1])
        assert m[1] in fields, f'{path}: {typ} has no field {m[1]!r}'
        node, arg = fields[m[1]]
        if m[2] is not None:
            assert node in (3, 4), f'{path}: {m[1]} is not an array'
            if node == 3:
                assert int(m[2]) < arg[1], f'{path}: index {m[2]} >= {arg[1]}'
            node, arg = arg[0]
        if node == 2:
            typ = arg


def test_layout_is_a_foxglove_layout_of_the_served_topics():
    doc = json.loads(LAYOUT.read_text())
    assert set(doc) >= {'configById', 'layout', 'globalVariables', 'userNodes'}
    ids = _panel_ids(doc['layout'])
    assert sorted(ids) == sorted(doc['configById']), 'layout tree and configById differ'
    kinds = {i.split('!')[0] for i in ids}
    assert {'Plot', 'RawMessages', 'DiagnosticSummary'} <= kinds
    paths = [p for c in doc['configById'].values() for p in _message_paths(c)]
    for p in paths:
        _check_path(p)
    # what the layout must show: tip, estimate, norm error and threshold, statistic, faults
    for needed in ('/str/state.tip.x', '/str/estimate.estimate[2]',
                   '/str/norm_error.norm_error[0]', '/str/norm_error.threshold[0]',
                   '/str/statistics.statistic[0]', '/str/fault', '/diagnostics'):
        assert needed in paths, needed
    # each profile's statistic on its own axis (a norm-error ratio against 1.0 and a GLR
    # against ~19 are unreadable on one), each profile's own state line, a tip x-y plot
    for cfg in doc['configById'].values():
        stats = {p['value'] for p in cfg.get('paths', [])
                 if p['value'].startswith('/str/statistics.statistic[')}
        assert len(stats) <= 1, stats
    for i in range(3):
        assert f'/str/statistics.statistic[{i}]' in paths
        assert f'/str/statistics.fault[{i}]' in paths
    assert any(c.get('xAxisVal') == 'custom' and c['xAxisPath']['value'] == '/str/state.tip.x'
               and any(p['value'] == '/str/state.tip.y' for p in c['paths'])
               for c in doc['configById'].values())


def test_layout_path_check_can_fail():
    for bad in ('/str/nope.x', '/str/state.tip.w', '/str/norm_error.norm_error[3]',
                '/str/fault.kind[0]'):
        with pytest.raises(AssertionError):
            _check_path(bad)
