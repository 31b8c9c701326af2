"""Fixtures shared by the test packages: a connected pair of real zenoh sessions on
loopback, and a polling wait."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from adapters.zenoh_config import loopback_pair, open_session


@pytest.fixture()
def zenoh_pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(listening session, session connected to it) on a free 127.0.0.1 port; closed after."""
    lis, con = loopback_pair()
    a = open_session(lis)
    b = open_session(con)
    yield a, b
    b.close()
    a.close()


def _wait_until(pred: Callable[[], bool], timeout: float = 10.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.fixture()
def wait_until() -> Callable[..., bool]:
    """wait_until(pred, timeout=10.0): poll pred every 10 ms until it holds or the timeout
    (s) passes; returns its last value."""
    return _wait_until
