"""Fixtures: an in-process Zenoh router on a free loopback port and client sessions to it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from bunny.testing import InProcessRouter


@pytest.fixture
def router() -> Iterator[InProcessRouter]:
    """A fresh router per test; ``router.client()`` hands out sessions closed at teardown."""
    with InProcessRouter() as r:
        yield r
