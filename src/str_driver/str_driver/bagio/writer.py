"""Writing rosbag2 bags (MCAP storage) of the STR graph with rosbags, without ROS.

Owns :class:`BagWriter`, the QoS a bag records for each topic of the graph
(:data:`GRAPH_TOPICS`), the builders of the messages the driver publishes and
:func:`write_run`, which writes one run (a recording) from arrays.

Invariants:

- A writer never overwrites: an existing path is refused with a BagError.
- Bags are rosbag2 version :data:`BAG_VERSION` with MCAP storage, topics stored fully
  qualified ('/str/state'), as rosbag2 records them; their metadata (metadata.yaml and
  the copy in the MCAP file) says ``ros_distro:`` :data:`ROS_DISTRO`, the distro whose
  message definitions they carry (rosbags would write its own name there).
- Message stamps and log times are what the caller gives, in nanoseconds since the epoch;
  :func:`write_run` adds a stated start (``start_ns``) to a run's stamps.
- :meth:`BagWriter.flush` closes the pending MCAP chunk and pushes it to disk, so a
  recorder killed later loses only what came after the flush (the readers take every
  complete record of such a bag, :mod:`.recovery` rewrites it into a complete one).
"""

from __future__ import annotations

import os
import pathlib

from ..topics import (T_FAULT_INJECTION, T_TRUNK_STATE, TOPIC_ESTIMATE, TOPIC_FAULT,
                      TOPIC_FAULT_INJECTION, TOPIC_NORM_ERROR, TOPIC_STATE, TOPIC_STATISTICS,
                      TOPIC_TYPES)
from .common import BagError, norm_topic, typestore

# The rosbag2 format version written (Jazzy's rosbag2 writes 9).
BAG_VERSION = 9
# The ROS distro of the message definitions the bags carry (common.typestore: Jazzy).
ROS_DISTRO = 'jazzy'
_ROSBAGS_DISTRO = 'ros_distro: rosbags'


def qos_profile(reliable: bool = True, transient_local: bool = False, depth: int = 10):
    """A rosbags Qos tuple for the offered_qos_profiles of a connection."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth,
               QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)


# Qos kwargs of each str topic, as the nodes offer them (rosutil.QOS_STREAM / QOS_EVENTS).
_GRAPH_QOS = {
    TOPIC_STATE: dict(reliable=True, depth=1000),
    TOPIC_ESTIMATE: dict(reliable=True, depth=1000),
    TOPIC_NORM_ERROR: dict(reliable=True, depth=1000),
    TOPIC_FAULT: dict(reliable=True, transient_local=True, depth=100),
    TOPIC_FAULT_INJECTION: dict(reliable=True, transient_local=True, depth=10),
    TOPIC_STATISTICS: dict(reliable=True, depth=1000),
}
# Topic -> (type, Qos kwargs) of the str topics of the graph (/diagnostics is not one: a
# bag adds it explicitly, with its own QoS).
GRAPH_TOPICS = {topic: (TOPIC_TYPES[topic], kw) for topic, kw in _GRAPH_QOS.items()}


class BagWriter:
    """Write a rosbag2 MCAP bag: ``with BagWriter(path) as w: w.write(topic, t_ns, msg)``.

    ``msg`` may be a rosbags message object (serialized here) or CDR bytes as received
    from a raw subscription. ``flush()`` closes the pending MCAP chunk and pushes it to
    disk, so a recorder that is killed later loses only what came after the flush.
    """

    def __init__(self, path: str | os.PathLike):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = pathlib.Path(path)
        if self.path.exists():
            raise BagError(f'{self.path}: exists already; refusing to overwrite a bag')
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns: dict[str, object] = {}
        self._types: dict[str, str] = {}
        self.counts: dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, qos=None) -> None:
        """Declare a topic (stored fully qualified, '/str/state', as rosbag2 records it)."""
        topic = norm_topic(topic)
        if topic in self._conns:
            return
        store = typestore()
        if msgtype not in store.fielddefs:
            raise BagError(f'{self.path}: unknown message type {msgtype!r} for topic {topic}')
        if qos is None:
            kw = GRAPH_TOPICS.get(topic, (None, {}))[1]
            qos = qos_profile(**kw)
        self._conns[topic] = self._writer.add_connection(
            '/' + topic.lstrip('/'), msgtype, typestore=store, offered_qos_profiles=[qos])
        self._types[topic] = msgtype
        self.counts[topic] = 0

    def write(self, topic: str, t_ns: int, msg) -> None:
        topic = norm_topic(topic)
        if topic not in self._conns:
            default = GRAPH_TOPICS.get(topic)
            if default is None:
                raise BagError(f'{self.path}: topic {topic} was not added')
            self.add_topic(topic, default[0])
        if isinstance(msg, (bytes, bytearray, memoryview)):
            data = bytes(msg)
        else:
            data = typestore().serialize_cdr(msg, self._types[topic])
        self._writer.write(self._conns[topic], int(t_ns), data)
        self.counts[topic] += 1

    def flush(self) -> None:
        storage = self._writer.storage
        if storage is not None and storage.chunk.bio.tell():
            storage.close_chunk()
        if storage is not None:
            storage.bio.flush()
            os.fsync(storage.bio.fileno())

    def close(self) -> None:
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        storage = writer.storage
        if storage is not None:
            # the MCAP file's copy of the metadata is handed to the storage as YAML text
            close_storage = storage.close

            def close_with_distro(version, metadata: str):
                close_storage(version, _with_distro(metadata))
            storage.close = close_with_distro
        writer.close()
        meta = self.path / 'metadata.yaml'           # replaced whole, as rosbags writes it
        tmp = meta.with_suffix('.yaml.tmp')
        tmp.write_text(_with_distro(meta.read_text()))
        tmp.replace(meta)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _with_distro(metadata: str) -> str:
    """rosbags' metadata YAML text with ``ros_distro`` set to :data:`ROS_DISTRO`."""
    return '\n'.join(f'{line[:len(line) - len(line.lstrip())]}ros_distro: {ROS_DISTRO}'
                     if line.strip() == _ROSBAGS_DISTRO else line
                     for line in metadata.split('\n'))


# ---------------------------------------------------------------------------- messages

def _ts():
    return typestore().types


def make_header(t_ns: int, frame_id: str = ''):
    T = _ts()
    stamp = T['builtin_interfaces/msg/Time'](sec=int(t_ns // 1_000_000_000),
                                              nanosec=int(t_ns % 1_000_000_000))
    return T['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)


def make_trunk_state(t_ns: int, step: int, u1: float, u2: float, tip, frame_id='base'):
    T = _ts()
    point = T['geometry_msgs/msg/Point'](x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))
    return T[T_TRUNK_STATE](header=make_header(t_ns, frame_id), step=int(step),
                            u1=float(u1), u2=float(u2), tip=point)


def make_fault_injection(t_ns: int, step: int, fault: int, detail: str = ''):
    T = _ts()
    return T[T_FAULT_INJECTION](header=make_header(t_ns), step=int(step),
                                fault=int(fault), detail=detail)


def write_run(path, step, stamp, u, tip, fault, details: dict[int, str] | None = None,
              frame_id: str = 'base', start_ns: int = 0) -> None:
    """Write a run (arrays, e.g. a simulator SimRun) as str/state + str/fault_injection.

    step (n,), stamp (n,) seconds from the run's start, u (n, 2), tip (n, 3) metres, fault
    (n,) active kind; start_ns: the run's start, nanoseconds since the epoch (added to
    every stamp and log time, exactly).  A FaultInjection is written at the first sample
    and at every change of `fault`, as the driver node publishes them.
    """
    details = details or {}
    with BagWriter(path) as w:
        w.add_topic(TOPIC_STATE, T_TRUNK_STATE)
        w.add_topic(TOPIC_FAULT_INJECTION, T_FAULT_INJECTION)
        prev = None
        for k in range(len(step)):
            t_ns = int(start_ns) + int(round(float(stamp[k]) * 1e9))
            if prev is None or int(fault[k]) != prev:
                prev = int(fault[k])
                w.write(TOPIC_FAULT_INJECTION, t_ns,
                        make_fault_injection(t_ns, int(step[k]), prev, details.get(prev, '')))
            w.write(TOPIC_STATE, t_ns,
                    make_trunk_state(t_ns, int(step[k]), u[k, 0], u[k, 1], tip[k], frame_id))
