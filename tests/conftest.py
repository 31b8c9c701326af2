"""Fixtures shared by the test packages: a connected pair of real zenoh sessions on
loopback. (Its directory on sys.path also makes tests/polling.py importable.)"""

from __future__ import annotations

from collections.abc import Iterator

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
