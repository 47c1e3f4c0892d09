"""A simulated reader on a pseudo-terminal or a TCP port, with faults on command.

`ReaderSimulator("r2000" | "bri", field)` plays one reader over the field of tags:
`await start_pty()` returns a path the driver opens like a serial device, `await start_tcp()` a
``socket://127.0.0.1:PORT`` URL. Both may run at once; they share the field and the faults.

**The pty path is a stable symlink** (``<tmpdir>/tty<PROTOCOL>``) to the current ``/dev/pts/N``.
The simulator keeps a slave fd open itself, so the pty lives while no driver has it open (and
its master never reads EIO between driver sessions) and its raw mode persists. An *unplug* closes
master and slave: the driver's reads fail at once (EIO or pyserial's "readiness to read but
returned no data"); the symlink is removed, so reopening fails as with a pulled USB adapter;
after the downtime a fresh pty appears and the symlink is repointed to it, so the driver's
reconnect on the same path succeeds. On TCP an unplug drops the connections and stops listening
for the downtime, then listens on the same port again.

Faults (`inject(kind, count)`) apply to the next `count` commands, whichever session they come on:
``checksum``, ``garbage``, ``split`` (the reply trickles out a few bytes at a time), ``silence``
(no reply), ``error_frame``, ``antenna_fault``; see each responder for what they look like in its
protocol. ``unplug`` happens at once and lasts `unplug_downtime_s` (or the downtime given).

`handle_control(line)` is the line-based control channel (also served on TCP by
`start_control()`): ``put EPC [ANT] [RSSI] [MISS]``, ``remove EPC [ANT]``, ``clear``,
``fault KIND [COUNT]`` (``fault unplug [SECONDS]``), ``list``, ``status``, ``help``; each answer
is one line, ``ok …`` or ``err why``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import random
import shutil
import tempfile
import tty
from collections import Counter
from collections.abc import Callable
from typing import Any, Literal, Protocol

from drivers.readers.bri.simulator import BriResponder
from drivers.readers.field import TagField
from drivers.readers.r2000.simulator import R2000Responder

log = logging.getLogger(__name__)

FAULTS = ("checksum", "garbage", "split", "silence", "error_frame", "antenna_fault", "unplug")
_REPLY_FAULTS = ("error_frame", "antenna_fault", "checksum")  # at most one of these per reply
OUT_QUEUE_LIMIT = 256  # replies waiting to be written to one session; a stalled peer loses the rest


class Responder(Protocol):
    protocol: str

    def commands(self, data: bytes) -> list[Any]: ...
    def reply(self, cmd: Any, fault: str | None) -> bytes: ...
    def garbage(self) -> bytes: ...


class _Session:
    """One connection to the simulated reader: its protocol state and an ordered writer."""

    def __init__(self, sim: ReaderSimulator, send: Callable[[bytes], Any], name: str) -> None:
        self.sim = sim
        self.name = name
        self.responder = sim._new_responder()
        self._send = send  # async callable writing bytes
        self._out: asyncio.Queue[tuple[bytes, bool]] = asyncio.Queue(OUT_QUEUE_LIMIT)
        self._writer = asyncio.get_running_loop().create_task(self._write_loop(), name=f"sim writer {name}")

    def data_received(self, data: bytes) -> None:
        sim = self.sim
        for cmd in self.responder.commands(data):
            sim.stats["commands"] += 1
            if sim._take("silence"):
                continue
            fault = next((f for f in _REPLY_FAULTS if sim._take(f)), None)
            body = self.responder.reply(cmd, fault)
            if sim._take("garbage"):
                body = self.responder.garbage() + body
            split = sim._take("split")
            if self._out.full():
                sim.stats["replies_dropped"] += 1
                continue
            self._out.put_nowait((body, split))

    async def _write_loop(self) -> None:
        rng = self.sim._rng
        while True:
            body, split = await self._out.get()
            if self.sim.reply_delay_s:
                await asyncio.sleep(self.sim.reply_delay_s)
            if not split:
                await self._send(body)
                continue
            i = 0
            while i < len(body):
                n = rng.randrange(1, 4)
                await self._send(body[i : i + n])
                i += n
                await asyncio.sleep(self.sim.split_delay_s)

    async def close(self) -> None:
        self._writer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._writer


class _PtyPort:
    """The pty side: master fd on the event loop, a held slave fd, the stable symlink."""

    def __init__(self, sim: ReaderSimulator, link: str) -> None:
        self.sim = sim
        self.link = link
        self.master = -1
        self.slave = -1
        self.slave_path = ""
        self.session: _Session | None = None
        self._writable: asyncio.Future[None] | None = None

    def open(self) -> None:
        loop = asyncio.get_running_loop()
        self.master, self.slave = os.openpty()
        # Raw on the tty itself (its termios governs both directions): no echo, no CR/LF mapping,
        # which would corrupt binary frames before any driver has opened and configured it.
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.slave_path = os.ttyname(self.slave)
        tmp = f"{self.link}.new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.slave_path, tmp)
        os.replace(tmp, self.link)  # atomic: a driver never sees a half-made link
        self.session = _Session(self.sim, self._send, f"pty {self.slave_path}")
        loop.add_reader(self.master, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            # EIO here would mean no slave is open, which the held slave fd prevents; anything
            # else is unexpected: stop reading rather than spin on a broken fd.
            log.error("simulator pty %s: read failed (%s); port closed", self.slave_path, exc)
            asyncio.get_running_loop().remove_reader(self.master)
            return
        if data and self.session is not None:
            self.session.data_received(data)

    async def _send(self, data: bytes) -> None:
        view = memoryview(data)
        loop = asyncio.get_running_loop()
        while view and self.master >= 0:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                # The driver is not reading and the pty buffer is full: wait until it drains.
                fut = loop.create_future()
                fd = self.master
                loop.add_writer(fd, fut.set_result, None)
                try:
                    await fut
                finally:
                    loop.remove_writer(fd)
                continue
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EBADF):
                    return  # closed under us by an unplug
                raise
            view = view[n:]

    async def close(self, *, keep_link: bool = False) -> None:
        if self.session is not None:
            await self.session.close()
            self.session = None
        if self.master >= 0:
            asyncio.get_running_loop().remove_reader(self.master)
            os.close(self.master)
            os.close(self.slave)
            self.master = self.slave = -1
        if not keep_link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)


class _TcpPort:
    def __init__(self, sim: ReaderSimulator, host: str, port: int) -> None:
        self.sim = sim
        self.host = host
        self.port = port
        self.server: asyncio.Server | None = None
        self.sessions: dict[asyncio.StreamWriter, _Session] = {}
        self.handlers: set[asyncio.Task[Any]] = set()

    async def open(self) -> None:
        self.server = await asyncio.start_server(self._client, self.host, self.port)
        self.port = self.server.sockets[0].getsockname()[1]

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        async def send(data: bytes) -> None:
            writer.write(data)
            await writer.drain()

        session = _Session(self.sim, send, f"tcp {writer.get_extra_info('peername')}")
        self.sessions[writer] = session
        task = asyncio.current_task()
        assert task is not None
        self.handlers.add(task)
        try:
            while data := await reader.read(4096):
                session.data_received(data)
        except ConnectionError:
            pass  # the driver went away: the end of this session, nothing to report
        finally:
            self.sessions.pop(writer, None)
            self.handlers.discard(task)
            await session.close()
            writer.close()

    async def close(self) -> None:
        if self.server is not None:
            self.server.close()
            self.server = None
        for writer, session in list(self.sessions.items()):
            await session.close()
            writer.transport.abort()
        self.sessions.clear()
        await _finish(self.handlers)


async def _finish(tasks: set[asyncio.Task[Any]]) -> None:
    """Let connection handlers whose sockets were just closed run to their end, so that none is
    left pending (and cancelled noisily) when the loop shuts down."""
    if tasks:
        _, pending = await asyncio.wait(set(tasks), timeout=2.0)
        for task in pending:
            task.cancel()


class ReaderSimulator:
    protocols: tuple[str, ...] = ("r2000", "bri")  # what this class simulates (subclasses: others)
    faults: tuple[str, ...] = FAULTS

    def __init__(
        self,
        protocol: Literal["r2000", "bri"] | str,
        field: TagField | None = None,
        *,
        address: int = 1,
        antennas: tuple[int, ...] = (1, 2, 3, 4),
        seed: int | None = None,
        unplug_downtime_s: float = 0.5,
        split_delay_s: float = 0.001,
        reply_delay_s: float = 0.0,
    ) -> None:
        """`antennas` are the 1-based antenna ports with a cable; `reply_delay_s` is how long a
        reply takes to start (a real round takes milliseconds); `split_delay_s` is the pause
        between pieces of a split reply."""
        if protocol not in self.protocols:
            raise ValueError(f"unknown simulator protocol {protocol!r}; known: {', '.join(self.protocols)}")
        self.protocol = protocol
        self.field = field if field is not None else TagField(seed)
        self.address = address
        self.antennas = tuple(antennas)
        self.unplug_downtime_s = unplug_downtime_s
        self.split_delay_s = split_delay_s
        self.reply_delay_s = reply_delay_s
        self._rng = random.Random(seed)
        self._pending: Counter[str] = Counter()
        self.stats: Counter[str] = Counter()  # commands, faults, unplugs, replies_dropped
        self._pty: _PtyPort | None = None
        self._tmpdir: str | None = None
        self._tcp: _TcpPort | None = None
        self._control: asyncio.Server | None = None
        self._control_clients: dict[asyncio.Task[Any], asyncio.StreamWriter] = {}
        self._replug: asyncio.Task[None] | None = None
        self.unplugged = False

    def _new_responder(self) -> Responder:
        if self.protocol == "r2000":
            return R2000Responder(self.field, address=self.address, antennas=self.antennas, rng=self._rng)
        return BriResponder(self.field, antennas=self.antennas, rng=self._rng)

    # Ports ----------------------------------------------------------------------------------------

    async def start_pty(self, link: str | None = None) -> str:
        """Serve on a new pty; returns the stable path (a symlink, see the module docstring).
        `link` picks the symlink's path; by default it goes in a fresh temporary directory."""
        if self._pty is not None:
            raise RuntimeError("pty already started")
        if link is None:
            self._tmpdir = tempfile.mkdtemp(prefix="rfid-sim-")
            link = os.path.join(self._tmpdir, f"tty{self.protocol.upper()}")
        self._pty = _PtyPort(self, link)
        self._pty.open()
        return link

    @property
    def pty_slave_path(self) -> str | None:
        """The current /dev/pts/N behind the symlink (changes at every unplug)."""
        return self._pty.slave_path if self._pty is not None and self._pty.master >= 0 else None

    async def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Serve on TCP; returns ``socket://HOST:PORT`` (the port chosen by the OS for port 0)."""
        if self._tcp is not None:
            raise RuntimeError("tcp already started")
        self._tcp = _TcpPort(self, host, port)
        await self._tcp.open()
        return f"socket://{host}:{self._tcp.port}"

    async def start_control(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Serve the control channel on TCP (one command per line, one answer line each)."""

        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            task = asyncio.current_task()
            assert task is not None
            self._control_clients[task] = writer
            try:
                while line := await reader.readline():
                    writer.write(self.handle_control(line.decode("utf-8", "replace")).encode() + b"\n")
                    await writer.drain()
            except ConnectionError:
                pass  # the controlling client left
            finally:
                self._control_clients.pop(task, None)
                writer.close()

        self._control = await asyncio.start_server(client, host, port)
        return host, self._control.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._replug is not None:
            self._replug.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._replug
            self._replug = None
        if self._pty is not None:
            await self._pty.close()
            self._pty = None
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
        if self._tcp is not None:
            await self._tcp.close()
            self._tcp = None
        if self._control is not None:
            self._control.close()
            self._control = None
            tasks = set(self._control_clients)
            for writer in self._control_clients.values():
                writer.transport.abort()
            await _finish(tasks)

    async def __aenter__(self) -> ReaderSimulator:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # Faults ---------------------------------------------------------------------------------------

    def inject(self, fault: str, count: int = 1, *, downtime_s: float | None = None) -> None:
        """Queue `count` of `fault` for the next commands; "unplug" acts now (count ignored)."""
        if fault not in self.faults:
            raise ValueError(f"unknown fault {fault!r}; known: {', '.join(self.faults)}")
        if count < 1:
            raise ValueError("count must be >= 1")
        self.stats[f"injected_{fault}"] += count if fault != "unplug" else 1
        if fault == "unplug":
            self.unplug(self.unplug_downtime_s if downtime_s is None else downtime_s)
        else:
            self._pending[fault] += count

    def pending_faults(self) -> dict[str, int]:
        return {k: v for k, v in self._pending.items() if v}

    def _take(self, fault: str) -> bool:
        if self._pending[fault] > 0:
            self._pending[fault] -= 1
            self.stats[f"applied_{fault}"] += 1
            return True
        return False

    def unplug(self, downtime_s: float) -> None:
        """Make every port vanish now and come back after `downtime_s` (see the module doc)."""
        if self.unplugged:
            return
        self.unplugged = True
        self.stats["unplugs"] += 1
        self._replug = asyncio.get_running_loop().create_task(
            self._unplugged_for(downtime_s), name="sim unplug"
        )

    async def _unplugged_for(self, downtime_s: float) -> None:
        if self._pty is not None:
            await self._pty.close()
        if self._tcp is not None:
            await self._tcp.close()
        await asyncio.sleep(downtime_s)
        if self._pty is not None:
            self._pty.open()
        if self._tcp is not None:
            await self._tcp.open()
        self.unplugged = False

    # Control channel -------------------------------------------------------------------------------

    def handle_control(self, line: str) -> str:
        """One control command → one answer line (see the module docstring)."""
        words = line.split()
        if not words:
            return "err empty command"
        cmd, args = words[0].lower(), words[1:]
        try:
            if cmd == "put" and 1 <= len(args) <= 4:
                ant = int(args[1]) if len(args) > 1 else 1
                rssi = float(args[2]) if len(args) > 2 else -50.0
                miss = float(args[3]) if len(args) > 3 else 0.0
                tag = self.field.put(args[0], ant, rssi, miss)
                return f"ok {tag.epc} {tag.antenna}"
            if cmd == "remove" and 1 <= len(args) <= 2:
                n = self.field.remove(args[0], int(args[1]) if len(args) > 1 else None)
                return f"ok {n}" if n else f"err {args[0].upper()} is not in the field"
            if cmd == "clear" and not args:
                self.field.clear()
                return "ok"
            if cmd == "fault" and 1 <= len(args) <= 2:
                if args[0] == "unplug":
                    self.inject("unplug", downtime_s=float(args[1]) if len(args) > 1 else None)
                else:
                    self.inject(args[0], int(args[1]) if len(args) > 1 else 1)
                return "ok"
            if cmd == "list" and not args:
                tags = self.field.tags()
                return (
                    "ok "
                    + " ".join(f"{t.epc}:{t.antenna}:{t.rssi_dbm:g}:{t.miss_probability:g}" for t in tags)
                    if tags
                    else "ok"
                )
            if cmd == "status" and not args:
                parts = [f"{k}={v}" for k, v in sorted(self.stats.items())]
                parts += [f"pending_{k}={v}" for k, v in sorted(self.pending_faults().items())]
                return "ok " + " ".join([f"unplugged={int(self.unplugged)}", *parts])
            if cmd == "help":
                return (
                    "ok put EPC [ANT] [RSSI] [MISS] | remove EPC [ANT] | clear | fault KIND [COUNT] "
                    f"| fault unplug [SECONDS] | list | status; faults: {' '.join(self.faults)}"
                )
        except ValueError as exc:
            return f"err {exc}"
        return f"err bad command {line.strip()!r} (try help)"
