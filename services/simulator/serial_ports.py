"""The emulated MCU's serial port, as the host sees it: a pseudo-terminal or a TCP server.

:class:`PtyPort` is ``os.openpty`` in raw mode, the slave's path published as a symlink,
"unplug" (close) and "replug" (a new pty, the symlink moved), and a UART's view of the baud
rate: a host that configured another baud rate than the MCU's gets garbage both ways, as on a
real wire. :class:`TcpPort` is the same port as a TCP server, for a host on another machine or
in another container (pyserial's ``socket://HOST:PORT``). The MCU behind them is
:class:`wmr.mcu.McuEmulator`.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import socket
import termios
import tty
from collections.abc import Callable
from pathlib import Path

from wmr import protocol as p

log = logging.getLogger("wmr.mcu")

BAUD_CONSTANTS = {
    b: getattr(termios, f"B{b}")
    for b in (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000)
    if hasattr(termios, f"B{b}")
}


class PtyPort:
    """The MCU's end of a pseudo-terminal. The host opens :attr:`path` (or the ``link`` symlink).

    Non-blocking both ways: bytes that do not fit in the pty's buffer are dropped (counted in
    ``tx_dropped``), as a UART without flow control would lose them.
    """

    def __init__(self, link: str | None = None, baud: int = p.DEFAULT_BAUD) -> None:
        if baud not in BAUD_CONSTANTS:
            raise ValueError(f"baud {baud} is not one of {sorted(BAUD_CONSTANTS)}")
        self.link = Path(link) if link else None
        self.baud = baud
        self._speed = BAUD_CONSTANTS[baud]
        self.master = self.slave = -1
        self.path = ""
        self.tx_dropped = 0
        self.opened = 0  #: how many ptys this port has had (1 + replugs)
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def is_open(self) -> bool:
        return self.master >= 0

    def watch(self, loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> None:
        """Call ``callback`` on ``loop`` whenever the host has sent bytes (until :meth:`unwatch`)."""
        if self.master >= 0:
            loop.add_reader(self.master, callback)
            self._loop = loop

    def unwatch(self) -> None:
        if self._loop is not None and self.master >= 0:
            self._loop.remove_reader(self.master)
        self._loop = None

    def open(self) -> str:
        """A fresh pty ("plug in"); returns the slave's path and points the link at it."""
        self.close()
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo or line editing before the host configures the port
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        self.path = os.ttyname(slave)
        self.opened += 1
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.path)
            tmp.replace(self.link)  # atomic: the host sees the old pty or the new one
        return self.path

    def close(self) -> None:
        """ "Unplug": the host's reads fail (EIO) and the link goes away until :meth:`open`."""
        if self.link is not None and self.link.is_symlink() and os.readlink(self.link) == self.path:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        for fd in (self.master, self.slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = -1

    def baud_matches(self) -> bool:
        """Whether the host configured the MCU's baud rate (a real UART would see garbage otherwise)."""
        try:
            attrs = termios.tcgetattr(self.slave)
        except termios.error:
            return True
        return bool(attrs[5] == self._speed)

    def read(self) -> bytes:
        """Whatever the host sent (b"" if nothing), as the MCU's UART would receive it."""
        if self.master < 0:
            return b""
        chunks = []
        while True:
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno == errno.EIO:  # no host has it open
                    break
                raise
            if not data:
                break
            chunks.append(data)
        data = b"".join(chunks)
        return data if not data or self.baud_matches() else garble(data)

    def write(self, data: bytes) -> None:
        if self.master < 0 or not data:
            return
        if not self.baud_matches():
            data = garble(data)
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            n = 0
        self.tx_dropped += len(data) - n


def parse_address(address: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) as (host, port); ValueError if it is not one."""
    host, sep, port_text = address.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"expected HOST:PORT (e.g. 0.0.0.0:5555), got {address!r}")
    return host, int(port_text)


class TcpPort:
    """The MCU's serial port as a TCP server: the host opens ``socket://HOST:PORT`` (pyserial).

    The same interface as :class:`PtyPort`. One host at a time: a host that connects while
    another is connected takes the port over (the old connection is closed, as when a
    restarted bridge comes back before the old connection timed out). Without a host, the
    MCU's bytes go nowhere. "Unplug" (:meth:`close`) closes the connection and stops
    listening, so the host's reads fail and its reconnects are refused until :meth:`open`.
    A TCP stream has no baud rate: ``baud`` is accepted for symmetry and not checked.
    Non-blocking both ways; bytes that do not fit in the socket buffer are dropped (counted in
    ``tx_dropped``), as a UART without flow control would lose them.
    """

    def __init__(self, address: str, baud: int = p.DEFAULT_BAUD) -> None:
        self.host, self.port = parse_address(address)
        self.baud = baud
        self.listener: socket.socket | None = None
        self.conn: socket.socket | None = None
        self.path = ""
        self.tx_dropped = 0
        self.opened = 0  #: how many times the port was opened (1 + replugs)
        self.connections = 0  #: hosts accepted so far
        self._loop: asyncio.AbstractEventLoop | None = None
        self._callback: Callable[[], None] | None = None

    @property
    def is_open(self) -> bool:
        return self.listener is not None

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) it listens on (the real port when it was opened with port 0)."""
        if self.listener is None:
            return self.host, self.port
        return self.host, int(self.listener.getsockname()[1])

    def open(self) -> str:
        """Listen ("plug in"); returns ``socket://HOST:PORT``. OSError if the address is taken."""
        self.close()
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        listener = socket.create_server((self.host, self.port), family=family, backlog=4)
        listener.setblocking(False)
        self.listener = listener
        host, port = self.address
        self.port = port  # port 0: the replug after an unplug comes back on the same port
        self.path = f"socket://{f'[{host}]' if ':' in host else host}:{port}"
        self.opened += 1
        if self._loop is not None:
            self._loop.add_reader(listener.fileno(), self._accept)
        return self.path

    def close(self) -> None:
        """ "Unplug": drop the host and stop listening until :meth:`open`."""
        self._drop()
        listener, self.listener = self.listener, None
        if listener is not None:
            if self._loop is not None:
                self._loop.remove_reader(listener.fileno())
            listener.close()

    def watch(self, loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> None:
        """Accept hosts on ``loop``, and call ``callback`` whenever the host has sent bytes."""
        self.unwatch()
        self._loop, self._callback = loop, callback
        if self.listener is not None:
            loop.add_reader(self.listener.fileno(), self._accept)
        if self.conn is not None:
            loop.add_reader(self.conn.fileno(), callback)

    def unwatch(self) -> None:
        if self._loop is not None:
            for sock in (self.listener, self.conn):
                if sock is not None:
                    self._loop.remove_reader(sock.fileno())
        self._loop = self._callback = None

    def _accept(self) -> None:
        """Take the newest waiting host (also polled from :meth:`read` when not watched)."""
        if self.listener is None:
            return
        while True:
            try:
                conn, peer = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. the host reset the connection before the accept
                log.warning("emulated MCU: accepting a host failed: %s", exc)
                return
            if self.conn is not None:
                log.warning("emulated MCU: host %s takes the serial port over from the previous one", _peer(peer))
                self._drop()
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # frames are small and urgent
            self.conn = conn
            self.connections += 1
            log.info("emulated MCU: host %s connected", _peer(peer))
            if self._loop is not None and self._callback is not None:
                self._loop.add_reader(conn.fileno(), self._callback)

    def _drop(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            if self._loop is not None:
                self._loop.remove_reader(conn.fileno())
            conn.close()

    def baud_matches(self) -> bool:
        return True

    def read(self) -> bytes:
        """Whatever the host sent (b"" if nothing or no host)."""
        if self.listener is not None and (self.conn is None or self._loop is None):
            self._accept()
        if self.conn is None:
            return b""
        chunks = []
        while True:
            try:
                data = self.conn.recv(4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # reset by the host
                data = b""
            if not data:  # the host closed the port
                log.info("emulated MCU: host disconnected")
                self._drop()
                break
            chunks.append(data)
        return b"".join(chunks)

    def write(self, data: bytes) -> None:
        if self.conn is None or not data:
            return
        try:
            n = self.conn.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:  # the host went away; read() notices and drops it
            n = 0
        self.tx_dropped += len(data) - n


def _peer(addr: object) -> str:
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


def garble(data: bytes) -> bytes:
    """Bytes as a UART at the wrong baud rate samples them: unrelated values (a fixed scramble)."""
    return bytes(((b * 167) ^ 0x5A) & 0xFF for b in data)


class PtyRelay:
    """A serial device opened as its host would (raw, at ``baud``) and relayed to a :class:`TcpPort`.

    For the simavr MCU, whose harness serves the firmware's UART on a pty of its own: with
    ``--mcu-listen`` a bridge in another container reaches it over TCP. Bytes from the TCP host
    go to the device in :meth:`to_device`; the device's bytes go to the host as soon as the event
    loop sees them (:meth:`watch`), and in :meth:`to_host` otherwise.
    """

    def __init__(self, device: str, port: TcpPort, baud: int = p.DEFAULT_BAUD) -> None:
        self.device, self.port = device, port
        self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        attrs = termios.tcgetattr(self.fd)
        attrs[4] = attrs[5] = BAUD_CONSTANTS[baud]  # the harness checks the host's baud rate
        termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        self._loop: asyncio.AbstractEventLoop | None = None

    def to_device(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:  # the harness reads at the UART's pace; a full pty drops the rest
                log.warning("simavr MCU: %d bytes from the host dropped, its pty is full", len(view))
                return
            view = view[n:]

    def to_host(self) -> None:
        while True:
            try:
                data = os.read(self.fd, 4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EIO: the harness closed its side
                if exc.errno != errno.EIO:
                    raise
                return
            if not data:
                return
            self.port.write(data)

    def watch(self, loop: asyncio.AbstractEventLoop | None) -> None:
        if self._loop is not None:
            self._loop.remove_reader(self.fd)
        self._loop = loop
        if loop is not None:
            loop.add_reader(self.fd, self.to_host)

    def close(self) -> None:
        self.watch(None)
        with contextlib.suppress(OSError):
            os.close(self.fd)
