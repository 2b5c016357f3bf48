"""A delaying TCP relay: the link between two hosts, slowed down in user space.

The kernel's `netem` qdisc is not available everywhere (not on our test machine), so the link
between two hosts of a fleet is slowed by this relay instead: it accepts on one address, connects
to another, and holds every chunk it reads for `delay_ms` before writing it on, in both
directions (order kept, chunks pipelined, so throughput is not capped by the delay). It counts
the bytes each way and can cut the link (drop every connection and refuse new ones) to play a
partition between hosts. Used by the multi-host test and benchmark (docs/architecture.md §12).

    python -m services.fleet.relay --listen 10.0.2.1:17447 --to 10.0.1.2:7447 --delay-ms 20
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import socket
import threading
import time
from dataclasses import dataclass, field

CHUNK_BYTES = 65536
"""Largest read per chunk; Zenoh batches are at most 64 KiB, so one batch is one chunk or less."""
START_TIMEOUT_S = 10.0
"""How long `Relay.start` waits for the listening socket before giving up."""


def parse_address(text: str) -> tuple[str, int]:
    """`HOST:PORT` (a `tcp/` prefix, as in a Zenoh endpoint, is allowed) -> (host, port)."""
    host, sep, port = text.removeprefix("tcp/").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"relay address {text!r} must be HOST:PORT, e.g. 10.0.1.2:7447")
    return host, int(port)


@dataclass
class RelayStats:
    """Bytes carried each way and connections seen (thread-safe enough: ints updated by one loop)."""

    bytes_forward: int = 0
    """From the accepting side to the target (`listen` -> `to`)."""
    bytes_back: int = 0
    connections: int = 0
    refused_while_cut: int = 0
    cuts: list[tuple[float, float | None]] = field(default_factory=list)


class Relay:
    """Accept on `listen`, connect each client to `to`, delay every chunk by `delay_ms` each way.

    Runs its own asyncio loop in a background thread: `start()` returns once it listens
    (`port` then holds the bound port, useful with port 0), `cut()`/`restore()` play a link
    outage, `close()` stops it and drops every connection."""

    def __init__(self, listen: str, to: str, delay_ms: float = 0.0) -> None:
        if delay_ms < 0:
            raise ValueError(f"relay delay must be >= 0 ms, got {delay_ms}")
        self.listen_host, self.listen_port = parse_address(listen)
        self.to_host, self.to_port = parse_address(to)
        self.delay_s = delay_ms / 1000.0
        self.stats = RelayStats()
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.base_events.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._cut = False
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint to connect to instead of the target: `tcp/HOST:PORT`."""
        return f"tcp/{self.listen_host}:{self.port}"

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Relay:
        self._thread = threading.Thread(target=self._run, name=f"relay-{self.listen_port}", daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise TimeoutError(f"relay on {self.listen_host}:{self.listen_port} did not start in {START_TIMEOUT_S:.0f} s")
        if self._error is not None:
            raise OSError(f"relay cannot listen on {self.listen_host}:{self.listen_port}: {self._error}") from self._error
        return self

    def close(self) -> None:
        if self._loop is None or self._thread is None:
            return
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)
        self._thread = None

    def __enter__(self) -> Relay:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def cut(self) -> None:
        """The link goes down: every carried connection is dropped, new ones are refused until `restore`."""
        self._call(self._do_cut)

    def restore(self) -> None:
        self._call(self._do_restore)

    # ------------------------------------------------------------------ the loop
    def _call(self, fn) -> None:
        if self._loop is None:
            raise RuntimeError("relay is not running")
        done = threading.Event()
        self._loop.call_soon_threadsafe(lambda: (fn(), done.set()))
        done.wait(5)

    def _do_cut(self) -> None:
        self._cut = True
        self.stats.cuts.append((time.time(), None))
        for w in list(self._writers):
            w.transport.abort()

    def _do_restore(self) -> None:
        self._cut = False
        if self.stats.cuts and self.stats.cuts[-1][1] is None:
            self.stats.cuts[-1] = (self.stats.cuts[-1][0], time.time())

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._loop = loop
        try:
            self._server = loop.run_until_complete(asyncio.start_server(self._accept, self.listen_host, self.listen_port))
            self.port = self._server.sockets[0].getsockname()[1]
        except OSError as exc:
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            self._server.close()
            for w in list(self._writers):
                w.transport.abort()
            pending = asyncio.all_tasks(loop)
            for t in pending:
                t.cancel()
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.close()

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._cut:
            self.stats.refused_while_cut += 1
            writer.transport.abort()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(self.to_host, self.to_port)
        except OSError:
            writer.transport.abort()
            return
        self.stats.connections += 1
        for w in (writer, up_writer):
            sock = w.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # or Nagle adds its own delay
            self._writers.add(w)
        try:
            # either side closing or failing ends both directions (each pipe aborts its writer on the way out)
            await asyncio.gather(
                self._pipe(reader, up_writer, "bytes_forward"), self._pipe(up_reader, writer, "bytes_back"), return_exceptions=True,
            )
        except asyncio.CancelledError:
            pass  # the relay is closing; ending quietly spares asyncio's stream callback a cancelled task (it logs one)
        finally:
            for w in (writer, up_writer):
                self._writers.discard(w)
                w.transport.abort()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, counter: str) -> None:
        """Read chunks as they come; write each one `delay_s` after it was read (a delay line, not a pause)."""
        line: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def deliver() -> None:
            loop = asyncio.get_running_loop()
            while True:
                due, data = await line.get()
                if not data:
                    return
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                setattr(self.stats, counter, getattr(self.stats, counter) + len(data))
                writer.write(data)
                await writer.drain()

        sender = asyncio.ensure_future(deliver())
        loop = asyncio.get_running_loop()
        try:
            while True:
                try:
                    data = await reader.read(CHUNK_BYTES)
                except OSError:
                    data = b""
                line.put_nowait((loop.time() + self.delay_s, data))
                if not data:
                    break
            await sender
        except BaseException:
            sender.cancel()
            raise
        finally:
            writer.transport.abort()  # one side closed: the relayed connection is over both ways


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.fleet.relay", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", required=True, help="HOST:PORT to accept on (port 0 = any free one)")
    p.add_argument("--to", required=True, help="HOST:PORT to connect each client to")
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added to every chunk, each direction")
    args = p.parse_args(argv)
    try:
        relay = Relay(args.listen, args.to, args.delay_ms).start()
    except (ValueError, OSError, TimeoutError) as exc:
        print(f"relay: {exc}")
        return 2
    print(f"relay {relay.listen_host}:{relay.port} -> {relay.to_host}:{relay.to_port}, {args.delay_ms:g} ms each way", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    stop.wait()
    relay.close()
    s = relay.stats
    print(f"relay carried {s.bytes_forward} B forward, {s.bytes_back} B back over {s.connections} connections", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
