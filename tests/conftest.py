"""Fixtures shared by more than one test module."""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture
def notify_socket() -> Iterator[tuple[socket.socket, str]]:
    """A datagram socket standing in for systemd's, and the NOTIFY_SOCKET naming it."""
    directory = tempfile.mkdtemp(prefix="sdn-")  # short: unix socket paths max ~107 bytes
    path = str(Path(directory) / "notify")
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(path)
    receiver.setblocking(False)
    yield receiver, path
    receiver.close()
    os.unlink(path)
    os.rmdir(directory)
