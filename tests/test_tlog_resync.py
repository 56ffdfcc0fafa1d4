"""tlog resynchronisation after fewer stray bytes than a timestamp is long (protocol/tlog.py):
the scan for the next record restarts one byte on, so a record 1 to 7 bytes further than the
chain expected is found, not skipped with its neighbour."""

import pytest
from test_tlog import frames, read_all, write

from protocol.tlog import TIMESTAMP_LEN


def _with_strays(tmp_path, recs, where):
    """The tlog of ``recs`` with ``where[i]`` stray bytes inserted before record i; the strays
    include magic bytes (0xFD, 0xFE): they lie before any record start the scan may try."""
    full = write(tmp_path / "clean.tlog", recs).read_bytes()
    starts, pos = [], 0
    for _, p, _ in recs:
        starts.append(pos)
        pos += TIMESTAMP_LEN + len(p)
    out, last = bytearray(), 0
    for i in sorted(where):
        out += full[last:starts[i]] + bytes([0xFD, 0x00, 0xFE, 0x55, 0xAA, 0x01, 0xFD][: where[i]])
        last = starts[i]
    out += full[last:]
    path = tmp_path / "strays.tlog"
    path.write_bytes(bytes(out))
    return path


@pytest.mark.parametrize("k", range(1, TIMESTAMP_LEN))
def test_fewer_stray_bytes_than_a_timestamp_lose_no_record(tmp_path, k):
    # GIVEN a valid tlog with k = 1..7 stray bytes between records 11 and 12. THEN every record
    # is read, in order, with its timestamp; the reader lost the chain once (one resync) and
    # skipped exactly the k stray bytes (the next record starts k bytes on, inside the 8 bytes a
    # scan that restarted a whole timestamp further would jump over).
    recs = frames(20)
    items, stats = read_all(_with_strays(tmp_path, recs, {12: k}))
    assert items == [(t, ty) for t, _, ty in recs]
    assert (stats.messages, stats.resyncs, stats.skipped_bytes) == (len(recs), 1, k)
    assert stats.bad_packets == stats.truncated_tail_bytes == 0


def test_stray_bytes_of_every_short_length_in_one_file(tmp_path):
    # 1..7 stray bytes before records 3, 8, 13, ..., 33 of one file: seven resyncs, 28 bytes
    # skipped, all 40 records read
    recs = frames(20)
    where = {3 + 5 * j: j + 1 for j in range(7)}
    items, stats = read_all(_with_strays(tmp_path, recs, where))
    assert items == [(t, ty) for t, _, ty in recs]
    assert (stats.resyncs, stats.skipped_bytes) == (7, sum(where.values()))
