"""Nesting depth of YAML / JSON documents, bounded before a recursive parser sees them
(pure, standard library only).

The Python YAML composer and the json decoder recurse once per nesting level, so a
document nested a few hundred levels deep ends in RecursionError.  Every file the project
writes (thresholds, mode bank index, bag metadata) nests fewer than 10 levels; MAX_NESTING is
far above that and far below the interpreter's recursion limit.

- ``json_depth(text)``: the deepest ``[`` / ``{`` nesting outside strings (one linear scan;
  a malformed text gets a depth too, the parser then reports what is wrong with it).
- ``DepthLimitedYamlMixin``: for a ``yaml.SafeLoader`` subclass; counts the composer's
  depth and raises ``NestingError`` at MAX_NESTING + 1, before going deeper (node depth
  covers block and flow collections alike).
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
