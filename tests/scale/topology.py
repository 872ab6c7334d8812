"""The scaled-out topology on loopback, without containers: several `touchwalker-server serve`
instances sharing a throwaway PostgreSQL (tests/conftest.py's) for recordings and session state,
and nginx (Debian's package) in front of them with the locations Compose uses
(docker/nginx/touchwalker-locations.conf). Used by tests/scale and by scripts/bench-proxy.py.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from conftest import BOT, ROOT, SERVER, TARGET, Postgres, free_port, wait_for  # noqa: E402,F401

LOCATIONS = ROOT / "docker" / "nginx" / "touchwalker-locations.conf"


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
