"""UDP transports in MAVProxy's endpoint syntax, and a lossy shim for loss tests.

* ``udpin:HOST:PORT`` (or ``udp:HOST:PORT``): bind HOST:PORT and listen; replies go to the
  last sender.
* ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port (bound on loopback when the
  target is loopback) and receive the replies there.

One :meth:`UdpLink.send` is one datagram; :meth:`UdpLink.recv` returns one datagram.  Sending
to a udpout target nobody listens on makes Linux answer with ICMP port unreachable, which
surfaces as ``ConnectionRefusedError`` on the next socket call: it is counted in
``stats.refused`` (and kept in ``last_error``), never raised.
"""

from __future__ import annotations

import errno
import ipaddress
import select
import socket
import time
from dataclasses import dataclass

import numpy as np

from protocol.mavlink import Decoder

KINDS = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout"}
MAX_DATAGRAM = 65535


class LinkError(Exception):
    """A link that cannot be opened or used (port in use, closed link, no peer to answer)."""


@dataclass(frozen=True)
class Endpoint:
    """``kind`` is ``"udpin"`` or ``"udpout"``; ``port`` 0 (udpin only) binds an ephemeral port."""

    kind: str
    host: str
    port: int

    def __post_init__(self):
        if self.kind not in ("udpin", "udpout"):
            raise ValueError(f"Endpoint.kind: expected 'udpin' or 'udpout', got {self.kind!r}")
        if not self.host:
            raise ValueError("Endpoint.host: expected a host name or address, got an empty string")
        lo = 1 if self.kind == "udpout" else 0
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not lo <= self.port <= 65535:
            raise ValueError(f"Endpoint.port: expected an integer in [{lo}, 65535] for {self.kind}, got {self.port!r}")

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(text: str) -> Endpoint:
    """``'udp:HOST:PORT'``, ``'udpin:HOST:PORT'`` or ``'udpout:HOST:PORT'`` -> :class:`Endpoint`."""
    if not isinstance(text, str):
        raise ValueError(f"endpoint: expected text like 'udpout:127.0.0.1:14550', got {text!r}")
    parts = text.strip().split(":")
    if len(parts) != 3:
        raise ValueError(
            f"endpoint: expected KIND:HOST:PORT with KIND one of udp, udpin, udpout "
            f"(e.g. 'udpout:127.0.0.1:14550'), got {text!r}"
        )
    kind, host, port_text = parts
    if kind.lower() not in KINDS:
        raise ValueError(f"endpoint {text!r}: expected kind udp, udpin or udpout, got {kind!r}")
    if not port_text.isdigit():
        raise ValueError(f"endpoint {text!r}: expected a decimal port number, got {port_text!r}")
    if not host:
        raise ValueError(f"endpoint {text!r}: expected a host name or address before the port")
    kind = KINDS[kind.lower()]
    port, lo = int(port_text), (1 if kind == "udpout" else 0)  # udpin 0: an ephemeral port
    if not lo <= port <= 65535:
        raise ValueError(f"endpoint {text!r}: expected a port in [{lo}, 65535]"
                         + (" (a link that sends needs a peer's port)" if lo else "") + f", got {port}")
    return Endpoint(kind, host, port)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class LinkStats:
    datagrams_sent: int = 0
    datagrams_received: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    refused: int = 0  # ICMP port unreachable reported as ConnectionRefusedError
    no_peer: int = 0  # udpin sends dropped because nobody has sent to us yet
    send_errors: int = 0  # other OSErrors on send (e.g. buffer full), counted and dropped


class UdpLink:
    """A UDP socket for one endpoint.  Context manager; :meth:`close` is idempotent.

    ``text`` is how the endpoint is named in error messages (defaults to ``str(endpoint)``).
    ``decoder`` turns datagrams into messages in :meth:`recv_messages` (a fresh
    :class:`~protocol.mavlink.Decoder` by default).
    """

    def __init__(self, endpoint: Endpoint | str, decoder: Decoder | None = None, bind_host: str | None = None):
        if isinstance(endpoint, str):
            endpoint = parse_endpoint(endpoint)
        self.endpoint = endpoint
        self.decoder = decoder if decoder is not None else Decoder()
        self.stats = LinkStats()
        self.last_error: OSError | None = None
        self.peer: tuple | None = None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if endpoint.kind == "udpin":
                local = (endpoint.host, endpoint.port)
            else:
                if bind_host is None:
                    bind_host = "127.0.0.1" if _is_loopback(endpoint.host) else "0.0.0.0"
                local = (bind_host, 0)
            try:
                sock.bind(local)
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    raise LinkError(f"{endpoint} is already in use by another process") from exc
                raise LinkError(f"{endpoint}: cannot bind {local[0]}:{local[1]}: {exc.strerror}") from exc
            if endpoint.kind == "udpout":
                try:
                    sock.connect((endpoint.host, endpoint.port))
                except OSError as exc:
                    raise LinkError(f"{endpoint}: cannot reach {endpoint.host}:{endpoint.port}: {exc}") from exc
                self.peer = (endpoint.host, endpoint.port)
        except BaseException:
            sock.close()
            raise
        sock.setblocking(False)
        self._sock = sock

    # -- lifecycle

    @property
    def closed(self) -> bool:
        return self._sock.fileno() < 0

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) this link is bound to (learn the port after binding port 0)."""
        return self._sock.getsockname()

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "UdpLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- I/O

    def send(self, data: bytes) -> bool:
        """Send one datagram; ``False`` if it was not sent (no peer yet, refused, buffer full)."""
        if self.closed:
            raise LinkError(f"{self.endpoint}: send on a closed link")
        try:
            if self.endpoint.kind == "udpout":
                n = self._sock.send(data)
            else:
                if self.peer is None:
                    self.stats.no_peer += 1
                    return False
                n = self._sock.sendto(data, self.peer)
        except ConnectionRefusedError as exc:
            self._refused(exc)
            return False
        except (BlockingIOError, OSError) as exc:
            self.stats.send_errors += 1
            self.last_error = exc
            return False
        self.stats.datagrams_sent += 1
        self.stats.bytes_sent += n
        return True

    def recv(self, timeout_s: float = 0.0) -> bytes | None:
        """One datagram, waiting at most ``timeout_s`` seconds (0: poll); ``None`` on timeout."""
        if self.closed:
            raise LinkError(f"{self.endpoint}: recv on a closed link")
        if timeout_s < 0:
            raise ValueError(f"timeout_s: expected >= 0, got {timeout_s}")
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                ready, _, _ = select.select([self._sock], [], [], remaining)
                if not ready:
                    return None
                continue
            except ConnectionRefusedError as exc:
                # the ICMP error of an earlier send; the socket stays usable
                self._refused(exc)
                continue
            self.stats.datagrams_received += 1
            self.stats.bytes_received += len(data)
            if self.endpoint.kind == "udpin":
                self.peer = addr
            return data

    def recv_messages(self, timeout_s: float = 0.0) -> list:
        """The MAVLink messages of one datagram (``[]`` on timeout or if it held none)."""
        data = self.recv(timeout_s)
        if data is None:
            return []
        return self.decoder.decode_datagram(data)

    def _refused(self, exc: OSError) -> None:
        self.stats.refused += 1
        self.last_error = exc


@dataclass
class LossStats:
    dropped_tx: int = 0
    dropped_rx: int = 0
    passed_tx: int = 0
    passed_rx: int = 0


class LossyLink:
    """Test shim: wraps a link and drops each datagram with probability ``drop_tx`` on send and
    ``drop_rx`` on receive, drawing from the injected generator ``rng`` (one draw per datagram
    per direction, so a seeded run drops the same datagrams every time)."""

    def __init__(self, link: UdpLink, rng: np.random.Generator, drop_tx: float = 0.0, drop_rx: float = 0.0):
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        for name, value in (("drop_tx", drop_tx), ("drop_rx", drop_rx)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {value}")
        self.link = link
        self.rng = rng
        self.drop_tx = float(drop_tx)
        self.drop_rx = float(drop_rx)
        self.loss = LossStats()
        self.decoder = link.decoder

    def __getattr__(self, name):  # endpoint, stats, peer, local_address, ... of the wrapped link
        if name == "link":
            raise AttributeError(name)
        return getattr(self.link, name)

    def send(self, data: bytes) -> bool:
        if self.rng.random() < self.drop_tx:
            self.loss.dropped_tx += 1
            return True  # lost on the wire: the sender cannot tell
        self.loss.passed_tx += 1
        return self.link.send(data)

    def recv(self, timeout_s: float = 0.0) -> bytes | None:
        deadline = time.monotonic() + timeout_s
        while True:
            data = self.link.recv(max(0.0, deadline - time.monotonic()))
            if data is None:
                return None
            if self.rng.random() < self.drop_rx:
                self.loss.dropped_rx += 1
                continue
            self.loss.passed_rx += 1
            return data

    def recv_messages(self, timeout_s: float = 0.0) -> list:
        data = self.recv(timeout_s)
        if data is None:
            return []
        return self.decoder.decode_datagram(data)

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> "LossyLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
