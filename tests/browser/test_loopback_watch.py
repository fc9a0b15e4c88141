"""The harness's own check that Chromium stays on loopback can see a socket that does not."""

from __future__ import annotations

import os
import socket

from tests.browser.chromium import chromium_pids, outside_sockets


def test_a_socket_with_a_non_loopback_peer_is_seen() -> None:
    # a connected UDP socket sends nothing, so nothing leaves the machine; TEST-NET-1 address
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as outside, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as inside:
        outside.connect(("192.0.2.1", 53))
        inside.connect(("127.0.0.1", 9))
        seen = outside_sockets([os.getpid()])
    assert seen == {"udp 192.0.2.1:53"}


def test_chromium_processes_are_found_by_their_executable(browser: object) -> None:
    assert chromium_pids(), "the running browser's processes were not found"
