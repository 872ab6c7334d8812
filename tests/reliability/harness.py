"""What the reliability tests (and tests/lsl, tests/study) add to tests/conftest.py: a small
WebSocket client over plain TCP or TLS (the framing of docs/examples/walk_client.py), the bot,
and `stop_leftover_servers`, a fixture autouse in each test module that imports it. The server,
PostgreSQL, free ports and waits are conftest's, re-exported here.
"""

import base64
import hashlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import conftest  # noqa: E402
from conftest import BOT, ROOT, SERVER, TARGET, Postgres, free_port, wait_for  # noqa: E402,F401

sys.path.insert(0, str(ROOT / "docs" / "examples"))
from walk_client import GUID, WebSocket, finger_walk  # noqa: E402,F401


class Server(conftest.Server):
    """conftest's server, started from this module's `SERVER` (a test may point it at a wrapper)."""

    def program(self) -> Path:
        return SERVER


@pytest.fixture(autouse=True)
def stop_leftover_servers():
    """After each test, a server it started and left running (a failed assertion skips its `stop`)
    is stopped, so it does not load the machine for the tests after it. Autouse in every test
    module that imports it (not in conftest: a module-scoped server would be stopped after its
    module's first test)."""
    yield
    for server in Server.still_running():
        server.stop()


class Client(WebSocket):
    """A JSON WebSocket client (ws:// or wss:// with `context`), bound to `source` if given."""

    def __init__(self, url, subprotocol="touchwalker.json", context=None, source=None, timeout=30, rcvbuf=None):
        u = urlparse(url)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        if source:
            sock.bind((source, 0))
        sock.settimeout(timeout)
        sock.connect((u.hostname, u.port))
        if u.scheme == "wss":
            sock = context.wrap_socket(sock, server_hostname=u.hostname)
        self.sock = sock
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((
            f"GET {u.path} HTTP/1.1\r\nHost: {u.netloc}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocol}\r\n\r\n"
        ).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError("closed during the handshake")
            head += chunk
        status = head.decode(errors="replace").split("\r\n")[0]
        if " 101 " not in status:
            raise ConnectionError(f"upgrade refused: {status}")
        accept = base64.b64encode(hashlib.sha1((key + GUID).encode()).digest()).decode()
        if f"sec-websocket-accept: {accept}".lower() not in head.decode().lower():
            raise ConnectionError("bad Sec-WebSocket-Accept")

    def send_json(self, message):
        self.send_text(json.dumps(message, separators=(",", ":")))

    def next_json(self):
        """The next message as a dict, or {"type": "close", "code": ..., "reason": ...}."""
        kind, data = self.recv()
        if kind == "close":
            return {"type": "close", "code": data[0], "reason": data[1]}
        return json.loads(data)

    def hello(self, mode="realtime", **fields):
        self.send_json({"type": "hello", "protocol": 1, "client": "reliability-tests", "mode": mode, **fields})
        reply = self.next_json()
        if reply["type"] == "event":
            reply = {**reply, "close": self.next_json()}
        return reply

    def abort(self):
        """Drops the TCP connection without a close frame (a tablet losing its network)."""
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        except OSError:
            pass
        self.sock.close()


def run_bot(url: str, sessions: int, seconds: float, out: Path, *extra: str, token: str | None = None) -> dict:
    """Runs the bot and returns its JSON report."""
    report = Path(out) / f"bot-{time.monotonic_ns()}.json"
    command = [str(BOT), "bot", "--url", url, "--gait", "walk", "--sessions", str(sessions),
               "--seconds", str(seconds), "--json", str(report), *extra]
    if token:
        command += ["--token", token]
    subprocess.run(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=seconds + 120)
    return json.loads(report.read_text())


def start_bot(url: str, sessions: int, seconds: float, out: Path, *extra: str):
    """Starts the bot; returns (process, report path)."""
    report = Path(out) / f"bot-{time.monotonic_ns()}.json"
    command = [str(BOT), "bot", "--url", url, "--gait", "walk", "--sessions", str(sessions),
               "--seconds", str(seconds), "--json", str(report), *extra]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), report
