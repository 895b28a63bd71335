"""A wide-area link on one machine: userspace TCP and UDP proxies with delay, jitter, a bandwidth
cap and (UDP) loss, for rehearsing and testing a robot in another building (docs/remote.md).

Kernels without the `netem` queueing discipline (and unprivileged users) cannot shape traffic,
so these proxies do it in one asyncio loop on their own thread:

    with DelayProxy(("127.0.0.1", 7447), LinkShape(delay_ms=40, jitter_ms=10)) as wan:
        ...connect to f"tls/127.0.0.1:{wan.port}" instead of the follower's port...
        wan.cut()        # the cable is cut: nothing passes, connections stay open (silence)
        wan.restore()

Each direction of each connection (TCP) or each datagram (UDP) waits `delay_ms` plus a uniform
jitter in [-jitter_ms, +jitter_ms] (netem's convention; never below 0). Order is kept: a chunk or datagram never overtakes the one before it, so under steady traffic
the delay tends to `delay_ms + jitter_ms` (a late one holds up those behind it, as a queue in a
router does). `reorder=True` lets UDP datagrams overtake each other instead; reordering by more
than a few packets makes QUIC declare them lost and shrink its window (netem-style jitter of
+-10 ms on a 200-packet/s flow collapsed QUIC at 150 ms RTT here), which real paths rarely do. `rate_mbit_s` serialises each direction at that rate (a queue
builds when the sender is faster). `loss` drops that fraction of UDP datagrams (QUIC retransmits);
TCP has no loss here: on a real path its retransmissions show up as delay.

`cut()` stops every byte: TCP data is held (a real cut loses packets that TCP re-sends, so the
stream only stalls) and delivered on `restore()` if the connection is still open; UDP datagrams
are dropped. An endpoint then notices only by silence (zenoh's lease), as on a real cut.
`reset()` closes every TCP connection at once instead (a router that restarts).
"""

from __future__ import annotations

import asyncio
import random
import threading
from dataclasses import dataclass


@dataclass(frozen=True)
class LinkShape:
    delay_ms: float = 0.0            # one way, each direction (RTT = 2x)
    jitter_ms: float = 0.0           # uniform +- this, per chunk / datagram
    rate_mbit_s: float | None = None  # per direction; None: unlimited
    loss: float = 0.0                # fraction of UDP datagrams dropped (0..1)
    reorder: bool = False            # UDP: let jitter reorder datagrams (TCP never reorders)

    @property
    def rtt_ms(self) -> float:
        return 2.0 * self.delay_ms


class _Direction:
    """One direction's clock: when the next chunk of `n` bytes may leave (delay, jitter, rate)."""

    def __init__(self, proxy: "_Proxy"):
        self.proxy = proxy
        self.busy_until = 0.0     # the serialiser is free from here (loop time, s)
        self.last_due = 0.0       # TCP: never deliver before the previous chunk

    def due(self, now: float, n: int, ordered: bool) -> float:
        shape = self.proxy.shape
        start = now
        if shape.rate_mbit_s:
            start = max(now, self.busy_until) + n * 8 / (shape.rate_mbit_s * 1e6)
            self.busy_until = start
        jitter = random.uniform(-shape.jitter_ms, shape.jitter_ms) if shape.jitter_ms else 0.0
        due = start + max(0.0, shape.delay_ms + jitter) / 1e3
        if ordered:
            due = max(due, self.last_due)
            self.last_due = due
        return due


class _Proxy:
    """The thread and loop both proxies share; subclasses add their sockets in `_serve`."""

    def __init__(self, upstream: tuple[str, int], shape: LinkShape, host: str, port: int):
        self.upstream = upstream
        self.shape = shape
        self._host, self._port = host, port
        self.port = 0
        self.loop = asyncio.new_event_loop()
        self._open: asyncio.Event | None = None   # set while the link is up (made on the loop)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Future | None = None
        self.passed_bytes = 0
        self.dropped = 0                 # UDP datagrams dropped (loss or cut)
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0):
            raise TimeoutError(f"{type(self).__name__} did not start within 10 s")
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._main())
        finally:
            self.loop.close()

    async def _main(self) -> None:
        self._open = asyncio.Event()
        self._open.set()
        self._stop = self.loop.create_future()
        try:
            await self._serve()
        except BaseException as exc:   # the caller's constructor re-raises it
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        await self._stop
        await self._shutdown()
        rest = [t for t in asyncio.all_tasks(self.loop) if t is not asyncio.current_task()]
        for t in rest:
            t.cancel()
        await asyncio.gather(*rest, return_exceptions=True)

    async def _serve(self) -> None:
        raise NotImplementedError

    async def _shutdown(self) -> None:
        pass

    def _call(self, fn, *args) -> None:
        if not self.loop.is_closed():
            try:
                self.loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:   # the loop closed meanwhile
                pass

    def set_shape(self, shape: LinkShape) -> None:
        """Change delay, jitter, rate or loss from now on."""
        self.shape = shape

    def cut(self) -> None:
        """Nothing passes until `restore()` (TCP held, UDP dropped)."""
        self._call(self._open.clear)

    def restore(self) -> None:
        self._call(self._open.set)

    def close(self) -> None:
        if self._stop is not None and not self.loop.is_closed():
            self._call(lambda: self._stop.done() or self._stop.set_result(None))
        self._thread.join(5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DelayProxy(_Proxy):
    """TCP: listens on (host, port; 0 = a free one, see `.port`) and forwards every connection
    to `upstream` through the link shape."""

    def __init__(self, upstream: tuple[str, int], shape: LinkShape = LinkShape(),
                 host: str = "127.0.0.1", port: int = 0):
        self._writers: set[asyncio.StreamWriter] = set()
        self.connections = 0
        super().__init__(upstream, shape, host, port)

    async def _serve(self) -> None:
        self._server = await asyncio.start_server(self._accept, self._host, self._port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _accept(self, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection(*self.upstream)
        except OSError:
            down_w.close()
            return
        self.connections += 1
        self._writers |= {down_w, up_w}
        pumps = [asyncio.ensure_future(self._pump(down_r, up_w)),
                 asyncio.ensure_future(self._pump(up_r, down_w))]
        try:
            await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:   # shutting down: close both ends below, end quietly
            pass
        for w in (down_w, up_w):
            w.close()
            self._writers.discard(w)
        for p in pumps:
            p.cancel()

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        clock = _Direction(self)
        queue: asyncio.Queue = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due, data = await queue.get()
                if data is None:
                    return
                wait = due - self.loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                await self._open.wait()
                writer.write(data)
                self.passed_bytes += len(data)
                await writer.drain()

        sender = asyncio.ensure_future(deliver())
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                queue.put_nowait((clock.due(self.loop.time(), len(data), True), data))
            queue.put_nowait((0.0, None))
            await sender
        except (ConnectionError, OSError):
            pass
        finally:
            sender.cancel()

    def reset(self) -> None:
        """Close every open connection now (both ends see the link go)."""
        def close_all():
            for w in list(self._writers):
                w.close()
        self._call(close_all)

    async def _shutdown(self) -> None:
        self._server.close()
        for w in list(self._writers):
            w.close()


class UdpDelayProxy(_Proxy):
    """UDP (QUIC): datagrams from each client address go to `upstream` from a socket of their
    own, so replies find their way back; each datagram is delayed, maybe dropped (`loss`)."""

    def __init__(self, upstream: tuple[str, int], shape: LinkShape = LinkShape(),
                 host: str = "127.0.0.1", port: int = 0):
        self._clients: dict[tuple, asyncio.DatagramTransport] = {}
        self._pending: dict[tuple, list[bytes]] = {}   # datagrams waiting for their socket
        self._closing = False
        super().__init__(upstream, shape, host, port)

    async def _serve(self) -> None:
        proxy = self
        up_clock, down_clock = _Direction(self), _Direction(self)

        class Down(asyncio.DatagramProtocol):
            def connection_made(self, transport):
                self.transport = transport

            def datagram_received(self, data, addr):
                proxy._forward(data, lambda d: proxy._to_upstream(addr, d), up_clock)

        self._down, _ = await self.loop.create_datagram_endpoint(Down, local_addr=(self._host, self._port))
        self.port = self._down.get_extra_info("sockname")[1]
        self._down_clock = down_clock

    def _forward(self, data: bytes, send, clock: _Direction) -> None:
        if not self._open.is_set() or (self.shape.loss and random.random() < self.shape.loss):
            self.dropped += 1
            return
        due = clock.due(self.loop.time(), len(data), not self.shape.reorder)
        self.loop.call_at(due, self._send_if_open, send, data)

    def _send_if_open(self, send, data: bytes) -> None:
        if not self._open.is_set() or self._closing:
            self.dropped += 1
            return
        self.passed_bytes += len(data)
        try:
            send(data)
        except (OSError, AttributeError):   # the socket closed while the datagram waited
            self.dropped += 1

    def _to_upstream(self, addr, data: bytes) -> None:
        up = self._clients.get(addr)
        if up is not None:
            up.sendto(data)
            return
        waiting = self._pending.setdefault(addr, [])
        waiting.append(data)
        if len(waiting) > 1:       # its socket is being made
            return
        proxy, down = self, self._down

        class Up(asyncio.DatagramProtocol):
            def datagram_received(self, reply, _src):
                proxy._forward(reply, lambda d: down.sendto(d, addr), proxy._down_clock)

        def made(task) -> None:
            held = self._pending.pop(addr, [])
            if task.cancelled() or task.exception() is not None:
                self.dropped += len(held)
                return
            transport = task.result()[0]
            self._clients[addr] = transport
            for d in held:
                transport.sendto(d)

        self.loop.create_task(self.loop.create_datagram_endpoint(
            Up, remote_addr=self.upstream)).add_done_callback(made)

    async def _shutdown(self) -> None:
        self._closing = True      # datagrams still waiting in timers are dropped
        self._down.close()
        for t in self._clients.values():
            t.close()
