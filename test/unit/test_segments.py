"""The segment rule (str_driver.segments): a break at every step that is not the
previous + 1, in its streaming face (breaks / break_kind) and its vectorised faces
(segments, segment_starts), which must agree on any order of arrival."""

import numpy as np
import pytest

from str_driver.segments import break_kind, breaks, segment_starts, segments


def test_segments_split_like_the_estimator_node():
    assert segments([]) == []
    assert segments([0, 1, 2]) == [(0, 3)]
    # gap 2 -> 5, backwards 6 -> 3, duplicate 4 -> 4
    assert segments([0, 1, 2, 5, 6, 3, 4, 4, 5]) == [(0, 3), (3, 5), (5, 7), (7, 9)]


def test_break_kinds():
    assert break_kind(None, 7) == 'first'
    assert break_kind(6, 7) == ''
    assert break_kind(6, 9) == 'gap'
    assert break_kind(6, 6) == 'new_run'
    assert break_kind(6, 2) == 'new_run'
    assert breaks(None, 0) and breaks(3, 3) and breaks(3, 5) and not breaks(3, 4)


@pytest.mark.parametrize('seed', range(20))
def test_streaming_and_vectorised_faces_agree(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 200))
    steps = np.cumsum(rng.choice([1, 1, 1, 1, 0, 2, -3, 5], size=n)) + 1000
    rng.shuffle(steps[: n // 4])               # some out-of-order arrivals too
    starts, prev = [], None
    for k, s in enumerate(steps.tolist()):
        if breaks(prev, s):
            starts.append(k)
        prev = s
    segs = segments(steps)
    assert [a for a, _ in segs] == starts
    assert segs[-1][1] == n and all(b == c for (_, b), (c, _) in zip(segs, segs[1:]))
    first = segment_starts(steps)
    for a, b in segs:
        assert (first[a:b] == a).all()
