"""No page elsewhere can steer the server, and no client can take what others need (issue 29):
the admin and study HTTP surface checks Host and refuses cross-origin writes whatever their
content type; behind a trusted proxy only its X-Forwarded-For makes a request local; per-address
session caps, and detached sessions that never keep a full server full; connections waiting for
their hello that cannot take every slot; HTTP connections that idle or trickle their head are
closed; `recordings list` shows client-supplied names without driving the terminal; a session
whose bye never came ends at its drop, not after its resume grace.
"""

import http.client
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
from harness import Client, Server, stop_leftover_servers  # noqa: E402,F401

ADMIN = "admin-token-4c9e27"


def request(server, method, path, headers=None, body=None):
    """(status, body) of one request, sent exactly with these headers (Host included)."""
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    try:
        connection.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for name, value in (headers or {}).items():
            connection.putheader(name, value)
        data = body.encode() if isinstance(body, str) else body
        if data is not None:
            connection.putheader("Content-Length", str(len(data)))
        connection.endheaders(data)
        response = connection.getresponse()
        return response.status, response.read().decode(errors="replace")
    finally:
        connection.close()


def study_server(tmp_path, **env):
    return Server(tmp_path, env={"TOUCHWALKER_STUDY": "studies/example.toml",
                                 "TOUCHWALKER_RECORD": str(tmp_path / "study.db"), **env})


def test_a_page_elsewhere_cannot_read_or_drive_the_admin_surface(tmp_path):
    server = study_server(tmp_path)
    here = f"127.0.0.1:{server.port}"
    own = {"Host": here}
    before = json.loads(request(server, "GET", "/study/api/state", own)[1])["participants"]
    # DNS rebinding: evil.example resolves to this machine; its page's GETs name it in Host.
    for path in ("/metrics", "/study/api/state", "/study/api/participants"):
        status, body = request(server, "GET", path, {"Host": f"evil.example:{server.port}"})
        assert status == 403 and "allowed_hosts" in body, (path, status, body)
    # Simple requests (text/plain, no preflight) from another page: refused, the server keeps on.
    evil = {**own, "Origin": "http://evil.example", "Content-Type": "text/plain"}
    status, body = request(server, "POST", "/admin/drain", evil, "x")
    assert status == 403 and "evil.example" in body, (status, body)
    status, body = request(server, "POST", "/study/api/participants", evil, "")
    assert status == 403, (status, body)
    status, body = request(server, "POST", "/study/api/participants/P01/notes", evil, '{"notes":"pwned"}')
    assert status == 403, (status, body)
    # A browser that sends no Origin still says where the page was (Sec-Fetch-Site).
    status, body = request(server, "POST", "/study/api/end", {**own, "Sec-Fetch-Site": "cross-site"}, "")
    assert status == 403 and "cross-site" in body, (status, body)
    assert server.process.poll() is None and server.health()["status"] == "ok", "nothing was drained or ended"
    state = json.loads(request(server, "GET", "/study/api/state", own)[1])
    assert state["participants"] == before and not state["study"]["ended"], state
    # The dashboard in a browser on this machine, by address or by localhost, and curl, all work.
    for host in (here, f"localhost:{server.port}"):
        page = {"Host": host, "Origin": f"http://{host}", "Sec-Fetch-Site": "same-origin"}
        status, body = request(server, "GET", "/study/api/state", page)
        assert status == 200, (host, status, body)
        status, body = request(server, "POST", "/study/api/participants",
                               {**page, "Content-Type": "application/json"}, "{}")
        assert status == 201, (host, status, body)
    assert request(server, "GET", "/metrics", own)[0] == 200, "curl, no Origin"
    assert server.get("/healthz")[0] == 200
    server.stop()


def test_the_admin_token_does_not_let_another_page_in(tmp_path):
    server = study_server(tmp_path, TOUCHWALKER_ADMIN_TOKEN=ADMIN)
    bearer = {"Host": f"lab-pc:{server.port}", "Authorization": f"Bearer {ADMIN}"}
    # With the token, any host name reaches it (the lab's own name)...
    assert request(server, "GET", "/study/api/state", bearer)[0] == 200
    # ...but not from a page elsewhere, even one that holds the token.
    status, body = request(server, "POST", "/admin/drain",
                           {**bearer, "Origin": "http://evil.example", "Content-Type": "text/plain"}, "")
    assert status == 403, (status, body)
    assert server.process.poll() is None and server.health()["status"] == "ok"
    server.stop()


def test_behind_a_trusted_proxy_a_request_that_names_no_local_client_is_not_local(tmp_path):
    server = study_server(tmp_path, TOUCHWALKER_TRUSTED_PROXIES="127.0.0.1")
    own = {"Host": f"127.0.0.1:{server.port}"}
    for extra in ({}, {"X-Forwarded-For": ""}, {"X-Real-IP": "127.0.0.1"}, {"X-Real-IP": "203.0.113.9"},
                  {"Forwarded": "for=127.0.0.1"}, {"Forwarded": "for=203.0.113.9"},
                  {"X-Forwarded-For": "203.0.113.9", "X-Real-IP": "127.0.0.1"}):
        for path in ("/metrics", "/study/api/state"):
            status, body = request(server, "GET", path, {**own, **extra})
            assert status == 403 and "admin_token" in body, (extra, path, status, body)
    # The proxy naming this machine's own client is the one way in without a token.
    assert request(server, "GET", "/metrics", {**own, "X-Forwarded-For": "127.0.0.1"})[0] == 200
    server.stop()


def capped_server(tmp_path):
    return Server(tmp_path, "--no-record", env={
        "TOUCHWALKER_MAX_SESSIONS": "8", "TOUCHWALKER_MAX_SESSIONS_PER_ADDRESS": "4",
        "TOUCHWALKER_ADDRESS_LIMITS_ON_LOOPBACK": "true", "TOUCHWALKER_RESUME_GRACE_SECS": "60"})


def test_one_address_cannot_fill_the_server(tmp_path):
    server = capped_server(tmp_path)
    attacker = [Client(server.url(), source="127.0.0.2") for _ in range(4)]
    assert all(c.hello()["type"] == "hello" for c in attacker)
    fifth = Client(server.url(), source="127.0.0.2").hello()
    assert fifth["type"] == "event" and fifth["code"] == "server_full", fifth
    assert "max_sessions_per_address" in fifth["message"] and "127.0.0.2" in fifth["message"], fifth
    assert Client(server.url(), source="127.0.0.3").hello()["type"] == "hello", "other addresses get in"
    server.stop()


def test_a_full_server_is_freed_from_detached_sessions_at_once(tmp_path):
    server = capped_server(tmp_path)
    clients = [Client(server.url(), source=f"127.0.0.{2 + i}") for i in range(8)]
    hellos = [c.hello() for c in clients]
    assert all(h["type"] == "hello" for h in hellos), hellos
    full = Client(server.url(), source="127.0.0.20").hello()
    assert full["type"] == "event" and full["code"] == "server_full", "eight connected sessions: full"
    # Four clients drop their connections: their sessions wait out their 60 s grace, detached...
    for c in clients[:4]:
        c.abort()
        time.sleep(0.05)
    harness.wait_for(lambda: 'state="detached"} 4' in server.get("/metrics")[1], 10, "four detached sessions")
    # ...and new clients get in at once, each evicting the one detached longest.
    started = time.monotonic()
    newcomers = [Client(server.url(), source=f"127.0.0.{30 + i}") for i in range(4)]
    for i, newcomer in enumerate(newcomers):
        reply = newcomer.hello()
        assert reply["type"] == "hello", (i, reply)
    assert time.monotonic() - started < 5
    gone = Client(server.url(), source="127.0.0.2").hello(resume_token=hellos[0]["resume_token"])
    assert gone["type"] == "event" and gone["code"] == "unknown_resume_token", gone
    # Connected sessions are never evicted: now full again.
    again = Client(server.url(), source="127.0.0.21").hello()
    assert again["type"] == "event" and again["code"] == "server_full", again
    assert server.log_text().count("detached session evicted") == 4
    server.stop()


def test_connections_waiting_for_their_hello_cannot_take_every_slot(tmp_path):
    # 16 sessions: 32 connection slots, at most 16 of them waiting for a hello.
    server = Server(tmp_path, "--no-record", env={
        "TOUCHWALKER_MAX_SESSIONS": "16", "TOUCHWALKER_MAX_PENDING_PER_ADDRESS": "4",
        "TOUCHWALKER_ADDRESS_LIMITS_ON_LOOPBACK": "true", "TOUCHWALKER_HELLO_TIMEOUT_SECS": "60"})
    silent = []
    for i in range(9):  # 9 addresses x 4 silent upgrades: 36, more than the 32 slots
        for _ in range(4):
            try:
                silent.append(Client(server.url(), source=f"127.0.1.{i + 1}"))
            except ConnectionError:
                pass
    assert len(silent) >= 32, len(silent)
    # A real client says hello within milliseconds: it gets its session at once, twice.
    for source in ("127.0.2.1", "127.0.2.2"):
        client = Client(server.url(), source=source)
        assert client.hello()["type"] == "hello", source
    # The silent ones that waited longest were told why they were closed.
    silent[0].sock.settimeout(5)
    told = silent[0].next_json()
    assert told["type"] == "event" and told["code"] == "server_full" and "waited longest" in told["message"], told
    server.stop()


def read_response(sock) -> bytes:
    """One HTTP response with a Content-Length body."""
    data = b""
    while b"\r\n\r\n" not in data:
        data += sock.recv(4096)
    head, body = data.split(b"\r\n\r\n", 1)
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")))
    while len(body) < length:
        body += sock.recv(4096)
    return head


def closed_within(sock, seconds, trickle: bytes = b"") -> float | None:
    """Seconds until the server closes `sock` (sending `trickle` a byte every 0.25 s), or None."""
    started = time.monotonic()
    sock.settimeout(0.25)
    sent = 0
    while time.monotonic() - started < seconds:
        try:
            if sock.recv(1) == b"":
                return time.monotonic() - started
        except socket.timeout:
            pass
        except ConnectionResetError:
            return time.monotonic() - started
        if trickle:
            try:
                sock.sendall(trickle[sent % len(trickle):][:1])
            except (BrokenPipeError, ConnectionResetError):
                return time.monotonic() - started
            sent += 1
    return None


def test_http_connections_that_idle_or_trickle_their_next_head_are_closed(tmp_path):
    server = Server(tmp_path, "--no-record", env={"TOUCHWALKER_REQUEST_TIMEOUT_SECS": "1",
                                                   "TOUCHWALKER_KEEP_ALIVE_SECS": "2"})
    get = f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n".encode()
    # Idle after one request on a keep-alive connection.
    idle = socket.create_connection(("127.0.0.1", server.port))
    idle.sendall(get)
    assert b" 200 " in read_response(idle)
    after = closed_within(idle, 8)
    assert after is not None and 1.5 < after < 4, f"an idle keep-alive connection stayed open ({after})"
    # The second head trickled a byte at a time (each byte well within any per-read timeout).
    slow = socket.create_connection(("127.0.0.1", server.port))
    slow.sendall(get)
    read_response(slow)
    after = closed_within(slow, 8, trickle=get)
    assert after is not None and after < 3, f"a trickled head kept the connection open ({after})"
    # A WebSocket session outlives both: its own heartbeat and idle timeout hold.
    client = Client(server.url())
    assert client.hello()["type"] == "hello"
    time.sleep(2.5)
    client.send_json({"type": "input", "seq": 1, "client_time_ms": 1.0, "left": [0.1, 0.2], "right": None})
    deadline = time.monotonic() + 10
    while (message := client.next_json()).get("input_seq") != 1:
        assert message["type"] != "close" and time.monotonic() < deadline, message
    server.stop()


def recordings_list(db: Path, *args: str) -> str:
    result = subprocess.run([str(harness.SERVER), "recordings", "list", "--db", str(db), *args], cwd=harness.ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_recorded_names_cannot_drive_the_terminal_and_a_dropped_session_ends_at_its_drop(tmp_path):
    db = tmp_path / "rec.db"
    server = Server(tmp_path, env={"TOUCHWALKER_RECORD": str(db), "TOUCHWALKER_RESUME_GRACE_SECS": "4"})
    forged = "\x1b[2J\x1b[31mP01"
    client = Client(server.url())
    hello = client.hello(participant=forged, session_label="a\nforged row", client="bot\r\x1b]0;owned\x07")
    assert hello["type"] == "hello", hello
    for seq in range(1, 16):
        client.send_json({"type": "input", "seq": seq, "client_time_ms": seq * 33.0, "left": [0.1, 0.2], "right": None})
        time.sleep(0.033)
    client.abort()  # no bye: the session waits out its 4 s grace, then ends
    harness.wait_for(lambda: "resume grace expired" in server.log_text(), 15, "the grace to expire")
    server.stop()
    table = recordings_list(db)
    assert "\x1b" not in table and "\r" not in table and "\x07" not in table, repr(table)
    assert "\\u{1b}" in table and table.count("\n") == 3, table  # header, one row, the count
    (row,) = json.loads(recordings_list(db, "--json"))
    assert row["participant"] == forged, "the recording keeps what the client sent"
    assert row["end_reason"] == "resume grace expired"
    assert row["duration_secs"] < 3.0, f"the grace counted in its duration: {row['duration_secs']}"
