"""Nesting depth of YAML / JSON documents, bounded before a recursive parser sees them
(pure; check_yaml_nesting reads PyYAML's parser events).

The Python YAML composer and the json decoder recurse once per nesting level, so a
document nested a few hundred levels deep ends in RecursionError.  Every file the project
writes (thresholds, mode bank index, bag metadata) nests fewer than 10 levels; MAX_NESTING is
far above that and far below the interpreter's recursion limit.

- ``json_depth(text)``: the deepest ``[`` / ``{`` nesting outside strings (one linear scan;
  a malformed text gets a depth too, the parser then reports what is wrong with it).
- ``DepthLimitedYamlMixin``: for a ``yaml.SafeLoader`` subclass; counts the composer's
  depth and raises ``NestingError`` at MAX_NESTING + 1, before going deeper (node depth
  covers block and flow collections alike).
- ``check_yaml_nesting(text)``: the same bound on a whole YAML text from its parser events
  (libyaml's parser when PyYAML has it: a loop, no recursion, and no Python composer),
  for a file another library parses afterwards (a bag's metadata.yaml, read by rosbags).
"""

from __future__ import annotations

import re

MAX_NESTING = 32

_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"?', re.S)
_BRACKETS = re.compile(r"[\[\]{}]")


class NestingError(ValueError):
    """A document nests deeper than MAX_NESTING (the message says how deep and where)."""


def json_depth(text: str) -> int:
    """Deepest bracket nesting of a JSON text, strings skipped."""
    depth = deepest = 0
    for m in _BRACKETS.finditer(_JSON_STRING.sub('""', text)):
        if m.group() in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
        else:
            depth = max(depth - 1, 0)
    return deepest


def check_json_nesting(text: str, limit: int = MAX_NESTING) -> None:
    """NestingError when the JSON text nests deeper than limit."""
    d = json_depth(text)
    if d > limit:
        raise NestingError(f"nested {d} levels deep (limit {limit})")


class DepthLimitedYamlMixin:
    """Mix into a yaml Loader class (before the loader): compose_node refuses a node deeper
    than MAX_NESTING with NestingError naming the line."""

    max_nesting = MAX_NESTING
    _nesting = 0

    def compose_node(self, parent, index):
        self._nesting += 1
        try:
            if self._nesting > self.max_nesting:
                mark = self.peek_event().start_mark
                raise NestingError(f"nested more than {self.max_nesting} levels deep at line "
                                   f"{mark.line + 1} (limit {self.max_nesting})")
            return super().compose_node(parent, index)
        finally:
            self._nesting -= 1


def check_yaml_nesting(text: str, limit: int = MAX_NESTING) -> None:
    """NestingError naming the line when the YAML text nests deeper than limit (block
    and flow collections alike).  A text that does not parse is not judged here: the
    parser that reads it afterwards words that error."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    depth = 0
    try:
        for ev in yaml.parse(text, Loader=loader):
            if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > limit:
                    raise NestingError(f"nested more than {limit} levels deep at line "
                                       f"{ev.start_mark.line + 1} (limit {limit})")
            elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
    except yaml.YAMLError:
        return
