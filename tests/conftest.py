"""Fixtures shared by the whole suite.

- ``group``: one fresh 128-bit safe-prime group per session (INSECURE, fast; the same
  one :func:`_crypto_fixtures.group128` returns).
- ``leader_keys`` / ``follower_keys`` / ``keys``: key pairs of that group, per module.
- ``link_secret``: a fresh link secret per test.
- ``lab``: a real lab server (``encbilat serve`` with the real trial and node backends,
  its own SQLite file) per module; a test module may override it with its own settings.

Helpers that tests import (not fixtures) live in ``encbilat.labproc`` (the lab server in a
subprocess, ``wait_until``), ``encbilat.link.ports`` (``free_port``), ``browser_helpers``
(the console's Playwright tests), ``node_helpers`` (node processes) and
``test_server_fakes`` (the fake trial backend).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from _crypto_fixtures import group128
from test_server_fakes import LabServer

from encbilat.crypto.group import Group
from encbilat.crypto.keys import KeyPair
from encbilat.link import new_link_secret

REAL_BACKEND = "server.trials:EncbilatTrialBackend"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    """The real lab server (real trial backend, real node processes) for one module."""
    server = LabServer(tmp_path_factory.mktemp("lab"), backend=REAL_BACKEND).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def group() -> Group:
    """One fresh 128-bit (insecure) group per test session."""
    return group128()


@pytest.fixture(scope="module")
def leader_keys(group: Group) -> KeyPair:
    """The leader's key pair (epoch 0) in ``group``."""
    return KeyPair.generate(group, epoch=0)


@pytest.fixture(scope="module")
def follower_keys(group: Group) -> KeyPair:
    """The follower's key pair (epoch 0) in ``group``."""
    return KeyPair.generate(group, epoch=0)


@pytest.fixture(scope="module")
def keys(leader_keys: KeyPair, follower_keys: KeyPair) -> dict[str, KeyPair]:
    """``{"leader": leader_keys, "follower": follower_keys}``."""
    return {"leader": leader_keys, "follower": follower_keys}


@pytest.fixture
def link_secret() -> bytes:
    """A fresh link secret."""
    return new_link_secret()
