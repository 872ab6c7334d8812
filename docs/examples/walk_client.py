#!/usr/bin/env python3
"""A TouchWalker client written from docs/protocol.md alone, with nothing but the standard
library: a minimal WebSocket client (RFC 6455), the JSON encoding, a lockstep session, and a
scripted two-finger walk. Prints one JSON line per message exchanged when --trace is given, and a
summary line at the end.

    python3 docs/examples/walk_client.py ws://127.0.0.1:8620/ws --steps 90 [--token T] [--trace]
"""

import argparse
import base64
import hashlib
import json
import os
import socket
import struct
import sys
from urllib.parse import urlparse

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


class WebSocket:
    """Just enough of RFC 6455 for a client: handshake, masked frames out, frames in."""

    def __init__(self, url, subprotocol):
        u = urlparse(url)
        self.sock = socket.create_connection((u.hostname, u.port or 80), timeout=60)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            f"GET {u.path or '/'} HTTP/1.1\r\nHost: {u.netloc}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {subprotocol}\r\n\r\n"
        )
        self.sock.sendall(request.encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError("closed during the handshake")
            head += chunk
        lines = head.decode().split("\r\n")
        if " 101 " not in lines[0]:
            raise ConnectionError(f"upgrade refused: {lines[0]}")
        headers = {k.lower(): v.strip() for k, v in (l.split(":", 1) for l in lines[1:] if ":" in l)}
        accept = base64.b64encode(hashlib.sha1((key + GUID).encode()).digest()).decode()
        if headers.get("sec-websocket-accept") != accept:
            raise ConnectionError("bad Sec-WebSocket-Accept")
        if headers.get("sec-websocket-protocol") != subprotocol:
            raise ConnectionError("the server did not accept the subprotocol")

    def _exact(self, n):
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            if not chunk:
                raise ConnectionError("connection ended")
            data += chunk
        return data

    def send(self, opcode, payload):
        header = bytes([0x80 | opcode])
        n = len(payload)
        if n < 126:
            header += bytes([0x80 | n])
        elif n < 65536:
            header += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            header += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(header + mask + masked)

    def send_text(self, text):
        self.send(0x1, text.encode())

    def recv(self):
        """The next data message as ("text", str) or ("close", (code, reason)); answers pings."""
        message, kind = b"", None
        while True:
            b0, b1 = self._exact(2)
            opcode, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack(">H", self._exact(2))
            elif n == 127:
                (n,) = struct.unpack(">Q", self._exact(8))
            payload = self._exact(n)
            if opcode == 0x9:  # ping: answer with a pong carrying the same payload
                self.send(0xA, payload)
            elif opcode == 0x8:
                code = struct.unpack(">H", payload[:2])[0] if len(payload) >= 2 else None
                self.send(0x8, payload[:2])
                return "close", (code, payload[2:].decode(errors="replace"))
            elif opcode in (0x1, 0x2, 0x0):
                kind = kind or opcode
                message += payload
                if b0 & 0x80:
                    return ("text" if kind == 0x1 else "binary"), message.decode() if kind == 0x1 else message


def finger_walk(frame, speed=1.2, stance=17, swing=13, half_width=0.1, fps=30.0):
    """Stance feet land ahead and slide back under the avatar; the other foot half a cycle later."""
    cycle, step = stance + swing, speed / fps
    land_z = step * stance / 2.0
    feet = []
    for side in (0, 1):
        phase = (frame + side * (cycle // 2)) % cycle
        if phase < stance:
            x = half_width if side == 0 else -half_width
            feet.append([x, land_z - step * phase])
        else:
            feet.append(None)
    return feet


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--steps", type=int, default=90)
    ap.add_argument("--token")
    ap.add_argument("--trace", action="store_true")
    args = ap.parse_args()

    ws = WebSocket(args.url, "touchwalker.json")

    def send(message):
        text = json.dumps(message, separators=(",", ":"))
        if args.trace:
            print("C: " + text)
        ws.send_text(text)

    def recv():
        kind, data = ws.recv()
        if kind == "close":
            if args.trace:
                print(f"close: {data[0]} {data[1]}")
            raise SystemExit(f"closed: {data}")
        if args.trace:
            print("S: " + data)
        return json.loads(data)

    hello = {"type": "hello", "protocol": 1, "client": "walk_client.py", "participant": "P07",
             "session_label": "demo", "mode": "lockstep"}
    if args.token:
        hello["token"] = args.token
    send(hello)
    reply = recv()
    if reply["type"] != "hello":
        raise SystemExit(f"refused: {reply}")
    start = reply["pose"]
    seq = (reply["last_input_seq"] + 1) if reply["last_input_seq"] is not None else 0
    poses = []
    for i in range(args.steps):
        left, right = finger_walk(start["tick"] + i)
        send({"type": "input", "seq": seq, "client_time_ms": i * 1000.0 / 30.0,
              "left": left, "right": right, "turn_rad": 0.0})
        seq += 1
        message = recv()
        if message["type"] != "pose":
            raise SystemExit(f"expected a pose: {message}")
        poses.append(message)
    send({"type": "bye", "reason": "walk finished"})
    kind, data = ws.recv()
    heading = start["avatar"]["heading_rad"]
    o0, o1 = start["avatar"]["origin_m"], poses[-1]["avatar"]["origin_m"]
    import math
    forward = (o1[0] - o0[0]) * math.sin(heading) + (o1[1] - o0[1]) * math.cos(heading)
    changes = [sum(1 for a, b in zip(poses, poses[1:]) if a["contacts"][s] != b["contacts"][s]) for s in (0, 1)]
    print(json.dumps({"session_id": reply["session_id"], "steps": len(poses), "last_tick": poses[-1]["tick"],
                      "forward_m": forward, "contact_changes": changes, "close": data[0] if kind == "close" else None}))


if __name__ == "__main__":
    sys.exit(main())
