"""Access (issue 20): participant tokens that reach only their own sessions, the admin token in
front of /metrics, the per-address limit on failed token attempts, no token ever in the log, and
TLS served directly (wss://, https://) from a self-signed certificate made here.
"""

import os
import re
import ssl
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
from harness import Client, Server, stop_leftover_servers  # noqa: E402,F401

STUDY = "study-token-7f3a9c"
P01, P02 = "p01-token-2b8e41", "p02-token-93c0d7"
ADMIN = "admin-token-5e1f08"
TOKENS = {
    "TOUCHWALKER_STUDY_TOKEN": STUDY,
    "TOUCHWALKER_PARTICIPANT_TOKENS": f"P01:{P01},P02:{P02}",
    "TOUCHWALKER_ADMIN_TOKEN": ADMIN,
    "TOUCHWALKER_MAX_FAILED_TOKENS_PER_MINUTE": "5",
}


@pytest.fixture
def server(tmp_path):
    # Debug logging: the most an operator would turn on; no token may show even there.
    server = Server(tmp_path, "--no-record", "--log-level", "debug", env=TOKENS)
    yield server
    server.stop()


def refused(reply, code):
    return reply["type"] == "event" and reply["code"] == code and reply["close"]["type"] == "close"


def test_participant_tokens_reach_only_their_own_sessions(server):
    own = Client(server.url()).hello(token=P01, participant="P01")
    assert own["type"] == "hello", own
    other = Client(server.url()).hello(token=P01, participant="P02")
    assert refused(other, "bad_token") and "`P01`" in other["message"] and "`P02`" in other["message"], other
    # P02's token with P01's resume token: no such session, as far as P02 can tell.
    stolen = Client(server.url()).hello(token=P02, resume_token=own["resume_token"])
    assert refused(stolen, "unknown_resume_token"), stolen
    # P01 resumes (the last resume token, the one just refused is still valid).
    again = Client(server.url()).hello(token=P01, resume_token=own["resume_token"])
    assert again["type"] == "hello" and again["resumed"] and again["session_id"] == own["session_id"], again
    # The study token reaches any session; no token, none.
    lab = Client(server.url()).hello(token=STUDY, resume_token=again["resume_token"])
    assert lab["type"] == "hello" and lab["resumed"], lab
    assert refused(Client(server.url()).hello(participant="P01"), "bad_token")
    # A participant token without a label opens a session as its participant.
    assert Client(server.url()).hello(token=P02)["type"] == "hello"
    harness.wait_for(lambda: re.search(r'participant="?P02', server.log_text()), 5, "the log to say P02's opened")


def test_the_admin_surface_wants_the_admin_token(server):
    status, body = server.get("/metrics")
    assert status == 401 and "Bearer" in body, (status, body)
    assert server.get("/metrics", {"Authorization": f"Bearer {STUDY}"})[0] == 401, "the study token is not admin"
    status, body = server.get("/metrics", {"Authorization": f"Bearer {ADMIN}"})
    assert status == 200 and "touchwalker_tick_duration_seconds" in body
    assert server.get("/healthz")[0] == 200, "health stays open for probes"


def test_failed_token_attempts_are_limited_per_address(server):
    # Another loopback address is another client to the server.
    for i in range(5):
        reply = Client(server.url(), source="127.0.0.2").hello(token=f"guess-{i:08d}")
        assert refused(reply, "bad_token") and "wrong" in reply["message"], reply
    blocked = Client(server.url(), source="127.0.0.2").hello(token=STUDY)
    assert refused(blocked, "bad_token") and "too many failed token attempts" in blocked["message"], blocked
    assert Client(server.url(), source="127.0.0.3").hello(token=STUDY)["type"] == "hello", "others go on"
    # Guessing resume tokens counts too, and so does guessing the admin token.
    for i in range(5):
        reply = Client(server.url(), source="127.0.0.4").hello(token=STUDY, resume_token=f"{i:032x}")
        assert refused(reply, "unknown_resume_token"), reply
    assert "too many" in Client(server.url(), source="127.0.0.4").hello(token=STUDY)["message"]


def test_no_token_is_ever_logged(server):
    test_participant_tokens_reach_only_their_own_sessions(server)
    test_the_admin_surface_wants_the_admin_token(server)
    client = Client(server.url())
    hello = client.hello(token=STUDY, participant="P09")
    resume_token = hello["resume_token"]
    client.abort()
    time.sleep(0.3)
    again = Client(server.url()).hello(token=STUDY, resume_token=resume_token)
    assert again["resumed"]
    Client(server.url()).hello(token="wrong-token-xyz")
    server.stop()
    log = server.log_text()
    assert "session resumed" in log and "refused" in log, "the log is the one the tests produced"
    for secret in (STUDY, P01, P02, ADMIN, resume_token, again["resume_token"], "wrong-token-xyz"):
        assert secret not in log, f"a token is in the log: {secret[:4]}..."


@pytest.fixture
def certificate(tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True)
    return cert, key


def test_tls_serves_wss_and_https_from_the_configured_certificate(tmp_path, certificate):
    cert, key = certificate
    server = Server(tmp_path, "--no-record", env={"TOUCHWALKER_TLS_CERT": str(cert), "TOUCHWALKER_TLS_KEY": str(key),
                                                   "TOUCHWALKER_STUDY_TOKEN": STUDY})
    try:
        context = ssl.create_default_context(cafile=str(cert))
        client = Client(server.url("wss"), context=context)
        hello = client.hello(token=STUDY, participant="tls")
        assert hello["type"] == "hello", hello
        client.send_json({"type": "input", "seq": 1, "client_time_ms": 1.0, "left": [0.1, 0.2], "right": None})
        poses = [m for m in (client.next_json() for _ in range(30)) if m["type"] == "pose"]
        assert any(p.get("input_seq") == 1 for p in poses)
        status, body = server.get("/healthz", context=context, scheme="https")
        assert status == 200 and '"ok"' in body
        # A client that does not trust the certificate, or speaks plain HTTP, gets nothing.
        with pytest.raises(ssl.SSLError):
            Client(server.url("wss"), context=ssl.create_default_context())
        with pytest.raises((ConnectionError, OSError)):
            Client(server.url("ws"), timeout=5)
        # And a participant's bot walks over it (rustls in the client too would need a CA flag: the
        # Python client stands in for the tablet's browser).
    finally:
        server.stop()
    assert "tls=true" in server.log_text()


def test_a_bad_certificate_is_a_clear_error_before_listening(tmp_path, certificate):
    cert, key = certificate
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("-----BEGIN CERTIFICATE-----\nnot base64 at all\n-----END CERTIFICATE-----\n")
    for env, named in [({"TOUCHWALKER_TLS_CERT": str(cert)}, "tls_key"),
                       ({"TOUCHWALKER_TLS_CERT": str(garbage), "TOUCHWALKER_TLS_KEY": str(key)}, "garbage.pem"),
                       ({"TOUCHWALKER_TLS_CERT": str(cert), "TOUCHWALKER_TLS_KEY": str(tmp_path / "none.pem")},
                        "none.pem")]:
        result = subprocess.run([str(harness.SERVER), "serve", "--listen", "127.0.0.1:0", "--no-record"],
                                cwd=harness.ROOT, capture_output=True, text=True, timeout=60,
                                env={**os.environ, "NO_COLOR": "1", **env})
        assert result.returncode != 0 and "listening" not in result.stderr, result.stderr
        assert named in result.stderr, f"the error does not name {named}: {result.stderr}"
