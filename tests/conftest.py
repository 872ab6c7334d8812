"""What every end-to-end Python suite under tests/ shares: where the release binaries are, the real
server started as a process on a free loopback port (its log kept in a file, for the checks that
read it), a throwaway PostgreSQL that can be stopped and started again, free ports and waits.

pytest loads this file for every test under tests/; helper modules (tests/reliability/harness.py,
tests/scale/topology.py) and scripts outside pytest import it as `conftest` with tests/ on the
path. Its fixtures: `postgres` (a started throwaway PostgreSQL, or a skip where there is none).
"""

import json
import os
import re
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"
SERVER = Path(os.environ.get("TOUCHWALKER_SERVER", TARGET / "touchwalker-server"))
BOT = SERVER.parent / "touchwalker-client"


def free_port() -> int:
    """A loopback TCP port nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(condition, timeout: float, what: str, every: float = 0.05):
    """Polls `condition` (at least once) until it returns something truthy, and returns that; fails
    naming `what` after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(every)


class Server:
    """`touchwalker-server serve` on a free loopback port; `env` adds TOUCHWALKER_* settings."""

    # Every server started, for `still_running` (`stop_leftover_servers` stops what a test left).
    started: list["Server"] = []

    @classmethod
    def still_running(cls) -> list["Server"]:
        Server.started = [s for s in Server.started if s.process.poll() is None]
        return list(Server.started)

    def program(self) -> Path:
        """The binary to start (a subclass may start a wrapper)."""
        return SERVER

    def __init__(self, tmp: Path, *args: str, env: dict | None = None, wait: bool = True):
        program = self.program()
        if not program.exists():
            raise RuntimeError(f"{program} missing: cargo build --release -p touchwalker-server")
        self.log_path = Path(tmp) / f"server-{time.monotonic_ns()}.log"
        self.log = open(self.log_path, "w")
        self.address = None
        self.process = subprocess.Popen(
            [str(program), "serve", "--listen", "127.0.0.1:0", "--threads", "1", *args],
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


class Postgres:
    """A throwaway PostgreSQL: a cluster made by initdb in a temporary directory, served on a free
    loopback port by `start` (again after `stop`); `remove` stops it and deletes the directory."""

    def __init__(self):
        bins = sorted(Path("/usr/lib/postgresql").glob("*/bin"),
                      key=lambda p: [int(x) for x in re.findall(r"\d+", p.parent.name)])
        if not bins or not (bins[-1] / "initdb").exists():
            raise FileNotFoundError("no PostgreSQL server under /usr/lib/postgresql (scripts/setup.sh installs it)")
        self.bin = bins[-1]
        self.dir = Path(tempfile.mkdtemp(prefix="touchwalker-pg-"))
        self.port = free_port()
        self.as_pg = []
        if os.getuid() == 0:
            # initdb refuses root: the server runs as `postgres` (created if the package did not).
            if subprocess.run(["id", "postgres"], capture_output=True).returncode != 0:
                subprocess.run(["useradd", "--system", "--home-dir", "/var/lib/postgresql", "--shell", "/bin/bash",
                                "postgres"], check=True)
            shutil.chown(self.dir, "postgres")
            self.as_pg = ["runuser", "-u", "postgres", "--"]
        subprocess.run([*self.as_pg, str(self.bin / "initdb"), "-D", str(self.dir / "data"), "-U", "touchwalker",
                        "--auth=trust", "-E", "UTF8", "--no-sync"], check=True, capture_output=True)
        self.url = f"postgres://touchwalker@127.0.0.1:{self.port}/postgres"

    def start(self) -> "Postgres":
        options = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.dir} -c max_connections=100 -c fsync=off"
        subprocess.run([*self.as_pg, str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-l",
                        str(self.dir / "server.log"), "-w", "-t", "30", "-o", options, "start"],
                       check=True, capture_output=True)
        return self

    def stop(self, mode: str = "fast"):
        """Stops the server (`mode` "immediate": as if it crashed); the data stays for `start`."""
        subprocess.run([*self.as_pg, str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-m", mode, "-w",
                        "stop"], capture_output=True)

    def sql(self, query: str) -> list[list[str]]:
        """Rows of `query` as lists of strings (psql, unaligned)."""
        out = subprocess.run([str(self.bin / "psql"), self.url, "-X", "-A", "-t", "-F", "\t", "-v", "ON_ERROR_STOP=1",
                              "-c", query], check=True, capture_output=True, text=True).stdout
        return [line.split("\t") for line in out.splitlines() if line]

    def query(self, query: str) -> str:
        """The single value of a one-row, one-column `query`."""
        return "\n".join("\t".join(row) for row in self.sql(query))

    def remove(self):
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def postgres():
    """A started throwaway PostgreSQL, removed after the test; a skip where none can start."""
    try:
        pg = Postgres().start()
    except (FileNotFoundError, subprocess.CalledProcessError) as e:
        pytest.skip(f"no PostgreSQL to start: {e}")
    yield pg
    pg.remove()
