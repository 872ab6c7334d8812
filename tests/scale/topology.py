"""The scaled-out topology on loopback, without containers: a throwaway PostgreSQL (Debian's
package, a temporary cluster on a free port), several `touchwalker-server serve` instances sharing
it for recordings and session state, and nginx (Debian's package) in front of them with the
locations Compose uses (docker/nginx/touchwalker-locations.conf). Used by tests/scale and by
scripts/bench-proxy.py.
"""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"
SERVER = Path(os.environ.get("TOUCHWALKER_SERVER", TARGET / "touchwalker-server"))
BOT = SERVER.parent / "touchwalker-client"
LOCATIONS = ROOT / "docker" / "nginx" / "touchwalker-locations.conf"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(condition, timeout_s, what, interval_s=0.05):
    """Polls `condition` until it returns something truthy; fails naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout_s} s")
        time.sleep(interval_s)


class Postgres:
    """initdb in a temporary directory, started on a free loopback port (as scripts/with-postgres.sh)."""

    def __init__(self):
        bins = sorted(Path("/usr/lib/postgresql").glob("*/bin"), key=lambda p: [int(x) for x in re.findall(r"\d+", p.parent.name)])
        if not bins or not (bins[-1] / "initdb").exists():
            raise RuntimeError("no PostgreSQL server under /usr/lib/postgresql (scripts/setup.sh installs it)")
        self.bin = bins[-1]
        self.dir = Path(tempfile.mkdtemp(prefix="touchwalker-scale-pg."))
        self.port = free_port()
        self.as_pg = []
        if os.getuid() == 0:
            # initdb refuses root: the server runs as `postgres` (created if the package did not).
            if subprocess.run(["id", "postgres"], capture_output=True).returncode != 0:
                subprocess.run(["useradd", "--system", "--home-dir", "/var/lib/postgresql", "--shell", "/bin/bash",
                                "postgres"], check=True)
            shutil.chown(self.dir, "postgres")
            self.as_pg = ["runuser", "-u", "postgres", "--"]
        self.url = f"postgres://touchwalker@127.0.0.1:{self.port}/postgres"

    def start(self):
        data = self.dir / "data"
        subprocess.run(self.as_pg + [str(self.bin / "initdb"), "-D", str(data), "-U", "touchwalker", "--auth=trust",
                                     "-E", "UTF8", "--no-sync"], check=True, capture_output=True)
        options = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.dir} -c max_connections=100 -c fsync=off"
        subprocess.run(self.as_pg + [str(self.bin / "pg_ctl"), "-D", str(data), "-l", str(self.dir / "server.log"),
                                     "-w", "-t", "30", "-o", options, "start"], check=True, capture_output=True)
        return self

    def sql(self, query):
        """Rows of `query` as lists of strings (psql, unaligned)."""
        out = subprocess.run([str(self.bin / "psql"), self.url, "-X", "-A", "-t", "-F", "\t", "-v", "ON_ERROR_STOP=1",
                              "-c", query], check=True, capture_output=True, text=True).stdout
        return [line.split("\t") for line in out.splitlines() if line]

    def stop(self):
        subprocess.run(self.as_pg + [str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-m", "fast", "-w",
                                     "stop"], capture_output=True)
        shutil.rmtree(self.dir, ignore_errors=True)


class Instance:
    """One `touchwalker-server serve` on a free loopback port, recording to and sharing session
    state through `store_url` (or neither, with `store_url=None`)."""

    def __init__(self, name, store_url, log_dir, extra_env=None, port=None):
        self.name = name
        self.port = port or free_port()
        self.log = open(Path(log_dir) / f"{name}.log", "a")
        env = {**os.environ, "NO_COLOR": "1", "TOUCHWALKER_INSTANCE": name, "TOUCHWALKER_THREADS": "1",
               "TOUCHWALKER_LOG_LEVEL": "info", **(extra_env or {})}
        record = ["--no-record"]
        if store_url:
            env["TOUCHWALKER_CLUSTER"] = store_url
            record = ["--record", store_url]
        self.process = subprocess.Popen([str(SERVER), "serve", "--listen", f"127.0.0.1:{self.port}"] + record,
                                        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        self.listening = threading.Event()
        threading.Thread(target=self._drain_log, daemon=True).start()

    def _drain_log(self):
        for line in self.process.stderr:
            self.log.write(line)
            self.log.flush()
            if "listening" in line:
                self.listening.set()

    def wait_listening(self, timeout_s=60):
        wait_for(lambda: self.listening.is_set() or self.process.poll() is not None, timeout_s, f"{self.name} listening")
        if not self.listening.is_set():
            raise RuntimeError(f"{self.name} exited before listening (see {self.log.name})")

    def http(self, path, method="GET"):
        request = urllib.request.Request(f"http://127.0.0.1:{self.port}{path}", method=method)
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status, response.read().decode()

    def kill(self):
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)

    def stop(self):
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()


class Nginx:
    """nginx on a free loopback port in front of `ports`, routing as Compose does."""

    def __init__(self, ports, log_dir):
        binary = shutil.which("nginx") or "/usr/sbin/nginx"
        if not Path(binary).exists():
            raise RuntimeError("no nginx (scripts/setup.sh installs Debian's nginx-light)")
        self.port = free_port()
        self.dir = Path(log_dir) / "nginx"
        self.dir.mkdir(parents=True, exist_ok=True)
        servers = "\n".join(f"        server 127.0.0.1:{p} max_fails=0;" for p in ports)
        config = f"""
worker_processes 1;
daemon off;
pid {self.dir}/nginx.pid;
error_log {self.dir}/error.log warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    client_body_temp_path {self.dir}/body;
    proxy_temp_path {self.dir}/proxy;
    fastcgi_temp_path {self.dir}/fastcgi;
    uwsgi_temp_path {self.dir}/uwsgi;
    scgi_temp_path {self.dir}/scgi;
    map $http_upgrade $connection_upgrade {{
        default upgrade;
        '' close;
    }}
    upstream touchwalker {{
{servers}
    }}
    server {{
        listen 127.0.0.1:{self.port};
        include {LOCATIONS};
    }}
}}
"""
        (self.dir / "nginx.conf").write_text(config)
        self.process = subprocess.Popen([binary, "-p", str(self.dir), "-c", str(self.dir / "nginx.conf")],
                                        stdout=subprocess.DEVNULL, stderr=open(self.dir / "stderr.log", "w"))
        wait_for(lambda: self._answers() or self.process.poll() is not None, 20, "nginx listening")
        if self.process.poll() is not None:
            raise RuntimeError(f"nginx exited: {(self.dir / 'stderr.log').read_text()}")
        self.url = f"ws://127.0.0.1:{self.port}/ws"

    def _answers(self):
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                return True
        except OSError:
            return False

    def stop(self):
        self.process.terminate()
        self.process.wait(10)


def bot(url, out, sessions, seconds, extra=()):
    """Starts `touchwalker-client bot` (its JSON report goes to `out`)."""
    command = [str(BOT), "bot", "--url", url, "--sessions", str(sessions), "--seconds", str(seconds),
               "--json", str(out), *extra]
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def bot_report(process, out, timeout_s):
    _, stderr = process.communicate(timeout=timeout_s)
    if process.returncode != 0:
        raise RuntimeError(f"the bot failed ({process.returncode}): {stderr[-2000:]}")
    return json.loads(Path(out).read_text())


def nginx_version():
    binary = shutil.which("nginx") or "/usr/sbin/nginx"
    out = subprocess.run([binary, "-v"], capture_output=True, text=True).stderr.strip()
    return out.rsplit("/", 1)[-1]
