"""The driver node's pure helpers (str_driver.driver_node), without starting a node."""

import pytest

from str_driver.driver_node import parse_detail


def test_injectfault_detail_is_parsed():
    assert parse_detail('') == {}
    assert parse_detail('magnitude=0.05 location=3') == {'magnitude': 0.05, 'location': 3}
    assert parse_detail('location=2,magnitude=1') == {'location': 2, 'magnitude': 1.0}


@pytest.mark.parametrize('text, word', [
    ('magnitude=0.05 magnitude=1e308', 'twice'),     # the later one used to win silently
    ('location=1 location=2', 'twice'),
    ('size=3', 'unknown detail key'),
    ('magnitude', 'not key=value'),
    ('magnitude=abc', 'could not convert'),
])
def test_bad_detail_is_refused(text, word):
    with pytest.raises(ValueError, match=word):
        parse_detail(text)
