"""What every bag job shares: the error type, the message types of the graph, the message
record and the small text helpers.

Invariants:

- Every failure a user can cause (missing bag, corrupt data, unknown type) is a
  :class:`BagError` whose message is one line naming the bag.
- The str_msgs definitions come from the installed package (``share/str_msgs/msg``, found
  through AMENT_PREFIX_PATH) or, in a source checkout, from ``src/str_msgs``; the
  typestore (ROS 2 Jazzy plus every str_msgs type) is built once per process.
- Topics are compared without the leading '/' (:func:`norm_topic`); bags store them
  fully qualified.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
import stat

# str_msgs types a bag of the graph needs; the first folder holding all of them is used.
STR_MSG_NAMES = ('TrunkState', 'StateEstimate', 'NormError', 'FaultEvent', 'FaultInjection',
                 'ProfileStatistics')


class BagError(ValueError):
    """A bag that cannot be read or written as asked; the message says which and why."""


def norm_topic(topic: str) -> str:
    """A topic as the bag I/O compares it: without the leading '/'."""
    return topic.lstrip('/')


def one_line(text) -> str:
    """``text`` on one line: each stretch of whitespace (newlines included) becomes one space."""
    return ' '.join(str(text).split())


def require_regular_file(file: pathlib.Path) -> None:
    """BagError unless ``file`` is, after resolving symlinks, a regular file: a device
    (``/dev/zero``), a FIFO or a socket would be read forever or block, so it is refused
    before anything is read from it."""
    try:
        mode = os.stat(file).st_mode               # follows symlinks
    except OSError as exc:
        raise BagError(f'{file}: cannot be read ({exc.strerror or exc})') from None
    if not stat.S_ISREG(mode):
        kind = ('a directory' if stat.S_ISDIR(mode) else 'a FIFO' if stat.S_ISFIFO(mode)
                else 'a character device' if stat.S_ISCHR(mode)
                else 'a block device' if stat.S_ISBLK(mode)
                else 'a socket' if stat.S_ISSOCK(mode) else 'not a regular file')
        raise BagError(f'{file}: not a regular file ({kind}); a bag file must be one')


def _msg_dirs() -> list[pathlib.Path]:
    dirs = []
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(pathlib.Path(prefix) / 'share' / 'str_msgs' / 'msg')
    # source checkout: src/str_driver/str_driver/bagio/common.py -> src/str_msgs/msg
    dirs.append(pathlib.Path(__file__).resolve().parents[3] / 'str_msgs' / 'msg')
    return dirs


def str_msgs_definitions() -> dict[str, str]:
    """Return {'str_msgs/msg/Name': msg text} of every .msg in the first folder that has at
    least the STR_MSG_NAMES (a type added to str_msgs is known to the bags at once)."""
    for d in _msg_dirs():
        if all((d / f'{n}.msg').is_file() for n in STR_MSG_NAMES):
            return {f'str_msgs/msg/{f.stem}': f.read_text() for f in sorted(d.glob('*.msg'))}
    raise BagError('str_msgs message definitions not found: build the workspace '
                   '(make build) and source scripts/env.sh, or run from a source checkout')


@functools.lru_cache(maxsize=1)
def typestore():
    """rosbags typestore of ROS 2 Jazzy plus the str_msgs types."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in str_msgs_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def stamp_ns(header) -> int:
    """A std_msgs/Header's stamp in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclasses.dataclass
class BagMessage:
    """One stored message: its topic (no leading '/'), type, log time and CDR payload."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes

    def decode(self, where: str = '', index: int | None = None):
        """The rosbags message; a payload that does not deserialize -> one-line BagError
        naming the bag (``where``), the topic and the message index."""
        try:
            return typestore().deserialize_cdr(self.data, self.msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags raises several types on bad CDR
            at = f' message #{index}' if index is not None else ' a message'
            raise BagError(f'{where or "bag"}: topic {self.topic}:{at} ({self.msgtype}) '
                           f'cannot be deserialized ({type(exc).__name__}: '
                           f'{one_line(exc)[:200]})') from None
