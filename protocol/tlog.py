"""Telemetry logs (``.tlog``): each record is an 8-byte big-endian unsigned microsecond timestamp
followed by one raw MAVLink packet, the format MAVProxy and QGroundControl write and
``mavlogdump.py`` / MAVExplorer read.

:class:`TlogWriter` writes one record per call in a single ``write`` so that an interrupt
leaves only whole records behind.  :class:`TlogReader` reads our own and foreign tlogs,
including damaged ones: it never raises on corruption and never loops without progress, it
counts what it skipped in ``stats`` and resynchronises by scanning for the next timestamp +
magic byte whose packet passes its CRC.  A file with no valid packet in its first 64 kB is not
a tlog and raises :class:`NotATlogError` at once.  docs/protocol.md describes the format and
the resync rules.
"""

from __future__ import annotations

import mmap
import os
import re
import struct
from dataclasses import dataclass
from typing import Iterator

from protocol.mavlink import MAVError, frame_length, make_mav

TIMESTAMP = struct.Struct(">Q")
TIMESTAMP_LEN = TIMESTAMP.size
SNIFF_BYTES = 65536
"""A file with no valid record starting in its first this-many bytes is not a tlog."""

PLAUSIBLE_BACK_US = 10_000_000
PLAUSIBLE_FORWARD_US = 3_600_000_000
"""After a resync, a record is accepted on its own if its timestamp lies within
[previous - 10 s, previous + 1 h]; otherwise the record after it must also be valid."""

_MAGIC = re.compile(rb"[\xfd\xfe]")
_DATAFLASH_HEAD = b"\xa3\x95"
_NMEA_SENTENCE = re.compile(rb"(?:^|\n)\$(?:GP|GN|GL|GA|GB|BD)[A-Z]{3},[^\r\n]*\*[0-9A-F]{2}\r?\n")


class TlogError(Exception):
    """Base of the tlog errors."""


class NotATlogError(TlogError):
    """The file holds no tlog record where one must be (wrong file type)."""


@dataclass
class TlogStats:
    """What one pass of a :class:`TlogReader` found (reset at the start of each iteration)."""

    messages: int = 0  # records yielded
    bad_packets: int = 0  # framed records whose packet failed CRC or decoding (skipped whole)
    unknown_packets: int = 0  # framed records whose message id the dialect does not know (skipped)
    resyncs: int = 0  # times the reader lost the record chain and scanned for the next record
    skipped_bytes: int = 0  # bytes not in a yielded record (bad, unknown, garbage, tail)
    truncated_tail_bytes: int = 0  # bytes after the last good record that form no record

    @property
    def corrupted(self) -> bool:
        return bool(self.bad_packets or self.resyncs or self.truncated_tail_bytes)


class TlogWriter:
    """Append records to a new ``.tlog`` file (truncates an existing one).

    Use as a context manager, or call :meth:`close` in a ``finally``; closing twice is harmless.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._f = open(self.path, "wb")
        self.records = 0
        self.bytes_written = 0

    @property
    def closed(self) -> bool:
        return self._f.closed

    def write(self, time_usec: int, packet: bytes) -> None:
        """One record: ``time_usec`` (unsigned 64-bit microseconds) then the packet bytes."""
        if self._f.closed:
            raise ValueError(f"{self.path}: write to a closed TlogWriter")
        if isinstance(time_usec, bool) or not isinstance(time_usec, int) or not 0 <= time_usec < 2**64:
            raise ValueError(f"time_usec: expected an integer in [0, 2**64), got {time_usec!r}")
        if len(packet) < 8 or packet[0] not in (0xFD, 0xFE):
            raise ValueError(
                f"packet: expected a MAVLink packet (first byte 0xFD or 0xFE, at least 8 bytes), "
                f"got {bytes(packet[:4]).hex()}... of {len(packet)} bytes"
            )
        record = TIMESTAMP.pack(time_usec) + bytes(packet)
        self._f.write(record)  # one call: an interrupt can only fall before or after it
        self.records += 1
        self.bytes_written += len(record)

    def flush(self) -> None:
        if not self._f.closed:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._f.flush()
            finally:
                self._f.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_OK, _BAD, _UNKNOWN, _NOFRAME, _SHORT = range(5)


class TlogReader:
    """Iterate ``(time_usec, msg)`` over a tlog, robust to damage (see the module docstring).

    The file is memory-mapped; ``stats`` describes the last (or current) pass.  Unknown message
    ids are counted, not yielded.  Raises :class:`NotATlogError` from the constructor if the file
    is not empty and no valid record starts in its first :data:`SNIFF_BYTES` bytes.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self.size = os.path.getsize(self.path)
        self._mav = make_mav(0, 0)
        self.stats = TlogStats()
        self._data: bytes | mmap.mmap = b""
        self._file = None
        if self.size:
            self._file = open(self.path, "rb")
            self._data = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        self._first = self._sniff()

    # -- lifecycle

    def close(self) -> None:
        if isinstance(self._data, mmap.mmap) and not self._data.closed:
            self._data.close()
        if self._file is not None and not self._file.closed:
            self._file.close()

    def __enter__(self) -> "TlogReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: nothing useful to do
            pass

    # -- reading

    def __iter__(self) -> Iterator[tuple[int, object]]:
        return self._records()

    def _try(self, pos: int):
        """Classify the record that would start at ``pos``: (status, packet length, msg)."""
        data = self._data
        n = self.size
        magic_at = pos + TIMESTAMP_LEN
        if magic_at + 3 > n:
            return _SHORT, 0, None
        flen = frame_length(data, magic_at)
        if flen is None:
            return _NOFRAME, 0, None
        if magic_at + flen > n:
            return _SHORT, flen, None
        try:
            msg = self._mav.decode(bytearray(data[magic_at : magic_at + flen]))
        except (MAVError, struct.error, ValueError, IndexError):
            return _BAD, flen, None
        if msg.get_type().startswith("UNKNOWN_"):
            return _UNKNOWN, flen, msg
        return _OK, flen, msg

    def _timestamp(self, pos: int) -> int:
        return TIMESTAMP.unpack_from(self._data, pos)[0]

    def _confirmed(self, next_pos: int, ref_ts: int | None, depth: int = 3) -> bool:
        """The record chain continues at ``next_pos``: the file ends exactly there, or a
        CRC-valid record starts there, or an unknown-id record with a plausible timestamp (its
        CRC cannot be checked), or up to ``depth - 1`` framed bad records lead to one of those."""
        if next_pos == self.size:
            return True
        status, flen, _ = self._try(next_pos)
        if status == _OK:
            return True
        if status == _UNKNOWN:
            return self._plausible(self._timestamp(next_pos), ref_ts)
        if status == _BAD and depth > 1:
            return self._confirmed(next_pos + TIMESTAMP_LEN + flen, ref_ts, depth - 1)
        return False

    def _plausible(self, ts: int, prev_ts: int | None) -> bool:
        return prev_ts is not None and prev_ts - PLAUSIBLE_BACK_US <= ts <= prev_ts + PLAUSIBLE_FORWARD_US

    def _candidates(self, start: int, stop: int):
        """Record starts p >= start (p < stop) whose byte p + 8 is a magic byte."""
        data = self._data
        i = start + TIMESTAMP_LEN
        end = min(stop + TIMESTAMP_LEN, self.size)
        while i < end:
            m = _MAGIC.search(data, i, end)
            if m is None:
                return
            yield m.start() - TIMESTAMP_LEN
            i = m.start() + 1

    def _resync(self, start: int, stop: int, prev_ts: int | None) -> int | None:
        """First record start >= ``start`` whose packet is valid and whose timestamp is
        plausible or whose successor is valid too."""
        for p in self._candidates(start, stop):
            status, flen, _ = self._try(p)
            if status != _OK:
                continue
            ts = self._timestamp(p)
            if self._plausible(ts, prev_ts) or self._confirmed(p + TIMESTAMP_LEN + flen, ts):
                return p
        return None

    def _sniff(self) -> int | None:
        if not self.size:
            return None
        if self._try(0)[0] == _OK:  # a CRC-valid packet right at the start is a tlog
            return 0
        first = self._resync(0, min(self.size, SNIFF_BYTES), None)
        if first is None:
            head = bytes(self._data[:2])
            hint = " (it looks like an ArduPilot DataFlash .bin log)" if head == _DATAFLASH_HEAD else ""
            if not hint and _NMEA_SENTENCE.search(bytes(self._data[:SNIFF_BYTES])):
                hint = (" (it looks like NMEA text from a GPS receiver: replay reads MAVLink tlogs, DataFlash "
                        "and ULog; `quadsitl nmea --port pty --replay FILE` puts a capture on a serial line, "
                        "for `quadsitl estimate --gps-serial /dev/pts/N`)")
            raise NotATlogError(
                f"{self.path}: no valid MAVLink tlog record in the first "
                f"{min(self.size, SNIFF_BYTES)} bytes{hint}"
            )
        return first

    def _records(self):
        stats = self.stats = TlogStats()
        n = self.size
        if not n:
            return
        pos = self._first
        if pos:
            stats.resyncs += 1
            stats.skipped_bytes += pos
        prev_ts: int | None = None
        while pos < n:
            status, flen, msg = self._try(pos)
            nxt = pos + TIMESTAMP_LEN + flen
            if status == _OK:
                ts = self._timestamp(pos)
                stats.messages += 1
                yield ts, msg
                prev_ts = ts
                pos = nxt
                continue
            in_chain = status == _BAD or (status == _UNKNOWN and self._plausible(self._timestamp(pos), prev_ts))
            if in_chain and self._confirmed(nxt, prev_ts):
                # a well-framed record whose packet we cannot use: skip it whole, stay in sync
                if status == _BAD:
                    stats.bad_packets += 1
                else:
                    stats.unknown_packets += 1
                stats.skipped_bytes += nxt - pos
                pos = nxt
                continue
            if status == _BAD:
                stats.bad_packets += 1
            stats.resyncs += 1
            found = self._resync(pos + 1, n, prev_ts)
            if found is None:
                stats.truncated_tail_bytes += n - pos
                stats.skipped_bytes += n - pos
                return
            stats.skipped_bytes += found - pos
            pos = found
