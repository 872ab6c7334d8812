"""A TCP proxy that delays what it forwards, each way, by a latency plus seeded jitter, keeping
the byte order (a later chunk never overtakes an earlier one), as a Wi-Fi link between a tablet
and the lab machine does. In-process, so tests need no root and no tc/netem.

    proxy = DelayProxy(("127.0.0.1", 8620), one_way_ms=60, jitter_ms=20, seed=1)
    port = proxy.start()        # listens on 127.0.0.1:<port> in a background thread
    ...
    proxy.stop()
"""

import asyncio
import random
import threading
import time


class DelayProxy:
    def __init__(self, target, one_way_ms: float, jitter_ms: float = 0.0, seed: int = 0):
        self.target = target
        self.one_way_s = one_way_ms / 1e3
        self.jitter_s = jitter_ms / 1e3
        self.random = random.Random(seed)
        self.loop = None
        self.server = None
        self.thread = None
        self.port = None

    def delay_s(self) -> float:
        return max(0.0, self.one_way_s + self.random.uniform(-self.jitter_s, self.jitter_s))

    async def pipe(self, reader, writer):
        queue: asyncio.Queue = asyncio.Queue()

        async def deliver():
            while True:
                due, data = await queue.get()
                if data is None:
                    break
                wait = due - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                await writer.drain()
            writer.close()

        sender = asyncio.create_task(deliver())
        last_due = 0.0
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                # In order: never due before the previous chunk.
                last_due = max(last_due, time.monotonic() + self.delay_s())
                queue.put_nowait((last_due, data))
        except (ConnectionError, OSError):
            pass
        queue.put_nowait((0.0, None))
        try:
            await sender
        except (ConnectionError, OSError):
            pass
        finally:
            sender.cancel()

    async def handle(self, client_reader, client_writer):
        try:
            server_reader, server_writer = await asyncio.open_connection(*self.target)
        except OSError:
            client_writer.close()
            return
        for sock in (client_writer, server_writer):
            raw = sock.get_extra_info("socket")
            if raw is not None:
                import socket
                raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        await asyncio.gather(self.pipe(client_reader, server_writer), self.pipe(server_reader, client_writer))

    def start(self) -> int:
        ready = threading.Event()

        def run():
            self.loop = asyncio.new_event_loop()
            self.server = self.loop.run_until_complete(asyncio.start_server(self.handle, "127.0.0.1", 0))
            self.port = self.server.sockets[0].getsockname()[1]
            ready.set()
            self.loop.run_forever()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()
        ready.wait(10)
        return self.port

    async def _close(self) -> None:
        self.server.close()
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    def stop(self) -> None:
        if self.loop is not None:
            asyncio.run_coroutine_threadsafe(self._close(), self.loop).result(5)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5)
            self.loop.close()
