"""What the reliability tests share: the real server started as a process (its log kept in a
file, for the checks that read it), a small WebSocket client over plain TCP or TLS (the framing
of docs/examples/walk_client.py), the bot, and a throwaway PostgreSQL that can be stopped and
started again. Standard library only, but for `stop_leftover_servers`, a pytest fixture the
test modules import.
"""

import base64
import hashlib
import json
import os
import re
import socket
import ssl
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from urllib.parse import urlparse

import pytest

ROOT = Path(__file__).resolve().parents[2]
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"
SERVER = Path(os.environ.get("TOUCHWALKER_SERVER", TARGET / "touchwalker-server"))
BOT = SERVER.parent / "touchwalker-client"

sys.path.insert(0, str(ROOT / "docs" / "examples"))
from walk_client import GUID, WebSocket, finger_walk  # noqa: E402,F401


class Server:
    """`touchwalker-server serve` on a free loopback port; `env` adds TOUCHWALKER_* settings."""

    # Every server started, for `still_running` (`stop_leftover_servers` stops what a test left).
    started: list["Server"] = []

    @classmethod
    def still_running(cls) -> list["Server"]:
        cls.started = [s for s in cls.started if s.process.poll() is None]
        return list(cls.started)

    def __init__(self, tmp: Path, *args: str, env: dict | None = None, wait: bool = True):
        if not SERVER.exists():
            raise RuntimeError(f"{SERVER} missing: cargo build --release -p touchwalker-server")
        self.log_path = Path(tmp) / f"server-{time.monotonic_ns()}.log"
        self.log = open(self.log_path, "w")
        self.address = None
        self.process = subprocess.Popen(
            [str(SERVER), "serve", "--listen", "127.0.0.1:0", "--threads", "1", *args],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "NO_COLOR": "1", **(env or {})})
        Server.started.append(self)
        self.listening = threading.Event()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        if wait and not self.listening.wait(60):
            self.stop()
            raise RuntimeError(f"the server did not start listening:\n{self.log_text()}")

    def _read(self):
        for line in self.process.stderr:
            self.log.write(line)
            self.log.flush()
            match = re.search(r"address=(\S+)", line)
            if match and self.address is None:
                self.address = match.group(1)
                self.listening.set()
        self.log.flush()

    def log_text(self) -> str:
        self.log.flush()
        return self.log_path.read_text()

    @property
    def port(self) -> int:
        return int(self.address.rsplit(":", 1)[1])

    def url(self, scheme="ws") -> str:
        return f"{scheme}://{self.address}/ws"

    def get(self, path: str, headers: dict | None = None, context=None, scheme="http"):
        """(status, body) of a GET."""
        request = urllib.request.Request(f"{scheme}://{self.address}{path}", headers=headers or {})
        try:
            with urllib.request.urlopen(request, timeout=10, context=context) as response:
                return response.status, response.read().decode()
        except urllib.error.HTTPError as e:
            return e.code, e.read().decode()

    def health(self) -> dict:
        return json.loads(self.get("/healthz")[1])

    def metric(self, name: str) -> float:
        text = self.get("/metrics")[1]
        match = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
        return float(match.group(1)) if match else 0.0

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.process.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return 0

    def stop(self, timeout=20) -> int:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.reader.join(5)
        return self.process.returncode


@pytest.fixture(autouse=True)
def stop_leftover_servers():
    """After each test, a server it started and left running (a failed assertion skips its `stop`)
    is stopped, so it does not load the machine for the tests after it. Autouse in every test
    module that imports it (a conftest.py here would shadow the trainer tests' `conftest`)."""
    yield
    for server in Server.still_running():
        server.stop()


def wait_for(condition, timeout: float, what: str, every=0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Postgres:
    """A throwaway PostgreSQL (initdb in a temporary directory) that can be stopped and started."""

    def __init__(self):
        bins = sorted(Path("/usr/lib/postgresql").glob("*/bin"))
        if not bins or not (bins[-1] / "initdb").exists():
            raise FileNotFoundError("no PostgreSQL under /usr/lib/postgresql (apt-get install postgresql)")
        self.bin = bins[-1]
        self.dir = Path(tempfile.mkdtemp(prefix="touchwalker-pg-"))
        self.port = free_port()
        self.as_pg = []
        if os.getuid() == 0:
            if subprocess.run(["id", "postgres"], capture_output=True).returncode != 0:
                subprocess.run(["useradd", "--system", "--home-dir", "/var/lib/postgresql", "postgres"], check=True)
            subprocess.run(["chown", "postgres", str(self.dir)], check=True)
            self.as_pg = ["runuser", "-u", "postgres", "--"]
        subprocess.run([*self.as_pg, str(self.bin / "initdb"), "-D", str(self.dir / "data"), "-U", "touchwalker",
                        "--auth=trust", "-E", "UTF8", "--no-sync"], check=True, capture_output=True)
        self.url = f"postgres://touchwalker@127.0.0.1:{self.port}/postgres"
        self.start()

    def start(self):
        subprocess.run([*self.as_pg, str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-l",
                        str(self.dir / "server.log"), "-w", "-t", "30", "-o",
                        f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.dir}", "start"],
                       check=True, capture_output=True)

    def stop(self):
        subprocess.run([*self.as_pg, str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-m", "immediate",
                        "-w", "stop"], capture_output=True)

    def query(self, sql: str) -> str:
        return subprocess.run(["psql", self.url, "-At", "-c", sql], check=True, capture_output=True,
                              text=True).stdout.strip()

    def remove(self):
        self.stop()
        subprocess.run(["rm", "-rf", str(self.dir)])
