"""The vehicle's ground-station face: what a GCS (MAVProxy, QGroundControl, Mission Planner) sees
of the estimator node, ArduPilot style.

Pure: no sockets, no clock.  The node feeds every message received on the GCS link to
:meth:`VehicleFace.handle` and calls :meth:`VehicleFace.tick` every frame with the current time
(sim time in lock-step, wall time since start in real-time runs) and a :class:`VehicleSnapshot`;
both return the packets (``bytes``) to send.  docs/gcs.md describes what a GCS sees and the
policies (parameter set rules, stream groups, FTP NAK, signing).
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from quadsitl.frames import ned_to_geodetic, quat_to_euler
from quadsitl.samples import GpsFix

from protocol import units
from protocol.hil import encode_attitude, encode_global_position_int, encode_local_position_ned
from protocol.logsource import UERE_M
from protocol.mavlink import MAVLink, dialect, encode, make_mav

M = dialect  # enum constants: M.MAV_PARAM_TYPE_REAL32, M.MAV_CMD_..., ...

UINT16_UNKNOWN = 65535
PARAM_NAME_LEN = 16

# --------------------------------------------------------------------------- parameters

_INT_TYPE_RANGES = {
    M.MAV_PARAM_TYPE_UINT8: (0, 2**8 - 1),
    M.MAV_PARAM_TYPE_INT8: (-(2**7), 2**7 - 1),
    M.MAV_PARAM_TYPE_UINT16: (0, 2**16 - 1),
    M.MAV_PARAM_TYPE_INT16: (-(2**15), 2**15 - 1),
    M.MAV_PARAM_TYPE_UINT32: (0, 2**32 - 1),
    M.MAV_PARAM_TYPE_INT32: (-(2**31), 2**31 - 1),
}
PARAM_TYPES = frozenset(_INT_TYPE_RANGES) | {M.MAV_PARAM_TYPE_REAL32}
_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")


def _f32(x: float) -> float:
    """``x`` rounded to the nearest IEEE single (what PARAM_VALUE.param_value can carry)."""
    return float(np.float32(x))


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``name`` (1..16 of A-Z 0-9 _), default ``value``, MAV_PARAM_TYPE ``type``,
    accepted closed range [``min``, ``max``] and a one-line ``description`` (with unit)."""

    name: str
    value: float
    type: int = M.MAV_PARAM_TYPE_REAL32
    min: float = -math.inf
    max: float = math.inf
    description: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not 1 <= len(self.name) <= PARAM_NAME_LEN or not set(self.name) <= _NAME_CHARS:
            raise ValueError(f"ParamSpec.name: expected 1..16 characters of A-Z, 0-9, _, got {self.name!r}")
        if self.type not in PARAM_TYPES:
            raise ValueError(
                f"ParamSpec.type ({self.name}): expected a MAV_PARAM_TYPE in {sorted(PARAM_TYPES)}, got {self.type!r}"
            )
        for f in ("value", "min", "max"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise ValueError(f"ParamSpec.{f} ({self.name}): expected a number, got {v!r}")
        if not math.isfinite(self.value):
            raise ValueError(f"ParamSpec.value ({self.name}): expected a finite number, got {self.value!r}")
        if not self.min <= self.max:
            raise ValueError(f"ParamSpec.min/max ({self.name}): expected min <= max, got [{self.min}, {self.max}]")
        if not self.min <= self.value <= self.max:
            raise ValueError(
                f"ParamSpec.value ({self.name}): expected a default in [{self.min}, {self.max}], got {self.value}"
            )
        rng = _INT_TYPE_RANGES.get(self.type)
        if rng is not None:
            if float(self.value) != int(self.value):
                raise ValueError(f"ParamSpec.value ({self.name}): expected an integer for an integer type, got {self.value}")
            lo, hi = rng
            if not lo <= self.value <= hi:
                raise ValueError(f"ParamSpec.value ({self.name}): expected a value in the type's range [{lo}, {hi}], got {self.value}")

    @property
    def is_integer(self) -> bool:
        return self.type in _INT_TYPE_RANGES


class SetResult:
    """Outcome of :meth:`ParamTable.set` (strings, so they read well in counters and logs)."""

    ACCEPTED = "accepted"
    UNKNOWN = "unknown_name"
    OUT_OF_RANGE = "out_of_range"
    WRONG_TYPE = "wrong_type"  # a param_type that is neither REAL32 nor the parameter's own
    NOT_INTEGER = "not_integer"  # a fractional value for an integer parameter
    NOT_FINITE = "not_finite"
    REFUSED = "refused"  # in range, but the vehicle cannot take it now (``validate``)

    REJECTIONS = (UNKNOWN, OUT_OF_RANGE, WRONG_TYPE, NOT_INTEGER, NOT_FINITE, REFUSED)


class ParamTable:
    """Parameters in a fixed order (the order of ``specs`` is PARAM_VALUE's ``param_index``).

    ``on_change(name, value)`` is called after an accepted set that changed the value (the node
    applies it on its next frame).  ``validate(name, value)``, when given, is asked last about a
    value that passed every other check; False refuses it (``SetResult.REFUSED``: e.g. a primary
    filter that is not running), so the PARAM_VALUE answer already carries the value in force.
    Values are held as the wire can carry them: REAL32 rounded to single precision, integers as
    ``int``.
    """

    def __init__(self, specs: Iterable[ParamSpec], on_change: Callable[[str, float], None] | None = None,
                 validate: Callable[[str, float], bool] | None = None):
        self._specs: list[ParamSpec] = list(specs)
        if not self._specs:
            raise ValueError("ParamTable: expected at least one ParamSpec, got none")
        self._index: dict[str, int] = {}
        for i, s in enumerate(self._specs):
            if not isinstance(s, ParamSpec):
                raise ValueError(f"ParamTable: expected ParamSpec items, got {type(s).__name__} at {i}")
            if s.name in self._index:
                raise ValueError(f"ParamTable: duplicate parameter name {s.name!r} (at {self._index[s.name]} and {i})")
            self._index[s.name] = i
        self._values: list[float] = [self._stored(s, s.value) for s in self._specs]
        self.on_change = on_change
        self.validate = validate
        self.rejected: dict[str, int] = {r: 0 for r in SetResult.REJECTIONS}
        self.accepted = 0

    @staticmethod
    def _stored(spec: ParamSpec, value: float):
        return int(value) if spec.is_integer else _f32(value)

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def __getitem__(self, name: str):
        return self._values[self.index(name)]

    @property
    def names(self) -> list[str]:
        return [s.name for s in self._specs]

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}; known: {', '.join(self.names)}") from None

    def spec(self, name: str) -> ParamSpec:
        return self._specs[self.index(name)]

    def spec_at(self, index: int) -> ParamSpec:
        return self._specs[index]

    def value_at(self, index: int):
        return self._values[index]

    def values(self) -> dict[str, float]:
        return {s.name: v for s, v in zip(self._specs, self._values)}

    def check(self, name: str, value: float, param_type: int | None = None) -> str:
        """Whether :meth:`set` would accept (``SetResult.ACCEPTED``) or why not; changes nothing.

        ``param_type`` is PARAM_SET's: REAL32 (what ArduPilot-aware GCSs, MAVProxy included, send
        for every parameter: the value is the number cast to float) or the parameter's own type
        (also read as a float cast); anything else is ``WRONG_TYPE`` (e.g. a PX4-style byte-wise
        integer encoding, which we would misread)."""
        if name not in self._index:
            return SetResult.UNKNOWN
        spec = self._specs[self._index[name]]
        if param_type is not None and param_type not in (M.MAV_PARAM_TYPE_REAL32, spec.type):
            return SetResult.WRONG_TYPE
        value = float(value)
        if not math.isfinite(value):
            return SetResult.NOT_FINITE
        if spec.is_integer and value != round(value):
            return SetResult.NOT_INTEGER
        if not spec.min <= value <= spec.max:
            return SetResult.OUT_OF_RANGE
        if self.validate is not None:
            try:
                ok = self.validate(name, self._stored(spec, round(value) if spec.is_integer else value))
            except Exception:  # noqa: BLE001 - an owner's check that fails refuses; the set is still answered
                ok = False
            if not ok:
                return SetResult.REFUSED
        return SetResult.ACCEPTED

    def set(self, name: str, value: float, param_type: int | None = None) -> str:
        """Set ``name`` to ``value`` if :meth:`check` accepts it; rejections are counted in
        ``rejected`` and change nothing.  Returns the :class:`SetResult`."""
        result = self.check(name, value, param_type)
        if result != SetResult.ACCEPTED:
            self.rejected[result] += 1
            return result
        self.accepted += 1
        i = self._index[name]
        new = self._stored(self._specs[i], round(float(value)) if self._specs[i].is_integer else float(value))
        old = self._values[i]
        self._values[i] = new
        if new != old and self.on_change is not None:
            self.on_change(name, new)
        return result

    def restore(self, name: str, value: float) -> None:
        """Put back the value in force after a change its owner could not apply (no checks, no
        ``on_change``); the owner then announces it (:meth:`VehicleFace.param_value_packet`)."""
        i = self.index(name)
        self._values[i] = self._stored(self._specs[i], value)


# --------------------------------------------------------------------------- snapshot


@dataclass
class VehicleSnapshot:
    """What the face reports, filled by the node each frame (SI, frames in the names).

    ``origin`` is the local NED origin = home, (lat deg, lon deg, alt m MSL), ``None`` until the
    first valid fix (then GLOBAL_POSITION_INT and HOME_POSITION are not sent).  ``gps`` is the
    last fix received (GPS_RAW_INT), ``None`` before any."""

    time_boot_ms: int
    q_nb: np.ndarray
    omega_b: np.ndarray
    p_n: np.ndarray
    v_n: np.ndarray
    origin: tuple[float, float, float] | None = None
    gps: GpsFix | None = None
    armed: bool = True
    ahrs_healthy: bool = True
    throttle_pct: int = 0
    sensors_healthy: bool = True
    """False when the sensor data stopped (the estimate node: no frame for ``STALE_AFTER_S``):
    SYS_STATUS then reports every sensor unhealthy and GPS_RAW_INT no fix, as ArduPilot does for
    sensors that stopped sampling; the node also clears ``armed`` and ``ahrs_healthy``."""

    @property
    def heading_rad(self) -> float:
        return float(quat_to_euler(self.q_nb)[2])

    @property
    def groundspeed(self) -> float:
        return float(math.hypot(self.v_n[0], self.v_n[1]))

    @property
    def climb(self) -> float:
        return float(-self.v_n[2])

    def geodetic(self) -> tuple[float, float, float] | None:
        """(lat deg, lon deg, alt m MSL) of ``p_n`` from ``origin``; ``None`` without origin."""
        if self.origin is None:
            return None
        lat, lon, alt = ned_to_geodetic(np.asarray(self.p_n, dtype=float), self.origin)
        return float(lat), float(lon), float(alt)


# --------------------------------------------------------------------------- signing

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, the MAVLink 2 signing epoch
SIGNING_TICKS_PER_S = 100_000  # timestamp unit 10 us


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp (10 us units since 2015-01-01) of a Unix time; the node
    passes its wall clock once at start (the face reads no clock)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def key_from_text(text: str) -> bytes:
    """A 32-byte signing key from text: 64 hex digits are the key itself; anything else is a
    passphrase, hashed with SHA-256 as MAVProxy's ``signing setup PASSPHRASE`` does."""
    t = text.strip()
    if len(t) == 64 and all(c in "0123456789abcdefABCDEF" for c in t):
        return bytes.fromhex(t)
    if not t:
        raise ValueError("signing key: expected 32 raw bytes, 64 hex digits or a passphrase, got empty text")
    return hashlib.sha256(t.encode("ascii")).digest()


def load_signing_key(path) -> bytes:
    """``--signing-key FILE``: exactly 32 bytes are the raw key; otherwise the file is text
    for :func:`key_from_text`."""
    with open(path, "rb") as f:
        data = f.read()
    if len(data) == 32:
        return data
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: expected 32 raw bytes, 64 hex digits or an ASCII passphrase, got {len(data)} bytes") from None
    return key_from_text(text)


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing on the GCS link: 32-byte ``key``, our ``link_id`` and the timestamp
    our first packet carries (:func:`signing_timestamp` of the wall clock at start)."""

    key: bytes
    link_id: int = 0
    initial_timestamp: int = 0

    def __post_init__(self):
        if not isinstance(self.key, (bytes, bytearray)) or len(self.key) != 32:
            raise ValueError(f"SigningConfig.key: expected 32 bytes, got {len(self.key) if hasattr(self.key, '__len__') else self.key!r}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"SigningConfig.link_id: expected an integer in [0, 255], got {self.link_id}")
        if not 0 <= self.initial_timestamp < 2**48:
            raise ValueError(f"SigningConfig.initial_timestamp: expected [0, 2**48), got {self.initial_timestamp}")


UNSIGNED_ALLOWED = frozenset({"RADIO_STATUS"})
"""With signing on, every other message that arrives unsigned or badly signed is ignored (and
counted), as ArduPilot's signing does (its accept-unsigned callback lets RADIO_STATUS through, a
radio's own report); until session 12 only COMMAND_LONG, COMMAND_INT, PARAM_SET and
REQUEST_DATA_STREAM were checked, and an unsigned ground station could still read the
parameters, set the mode or talk FTP."""

# --------------------------------------------------------------------------- streams

STREAM_MESSAGES: dict[int, tuple[str, ...]] = {
    M.MAV_DATA_STREAM_RAW_SENSORS: (),  # RAW_IMU / SCALED_PRESSURE: the face has no raw sensors
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    M.MAV_DATA_STREAM_RC_CHANNELS: (),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    M.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    M.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    M.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    M.MAV_DATA_STREAM_EXTRA3: (),
}
"""ArduPilot's stream groups (GCS_Mavlink.cpp), restricted to the messages we can produce."""

STREAMED = ("ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYS_STATUS", "GPS_RAW_INT", "VFR_HUD")

DEFAULT_RATES_HZ = {
    "ATTITUDE": 10.0,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 2.0,
    "SYS_STATUS": 2.0,
    "GPS_RAW_INT": 2.0,
    "VFR_HUD": 2.0,
}
"""Rates when nobody asked (and what SET_MESSAGE_INTERVAL with interval 0 restores)."""

MAX_RATE_HZ = 500.0
"""The highest rate SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM set; what a link achieves is at
most one of each message per tick (the frame rate), which GET_MESSAGE_INTERVAL reports."""
ACHIEVED_SLACK = 1.05
"""GET_MESSAGE_INTERVAL reports the achieved interval (the mean of the last sends) instead of
the one set when it is this much longer: the ticks cannot carry the rate asked for."""
ACHIEVED_GAIN = 0.2  # weight of the newest send interval in the achieved-interval mean
HEARTBEAT_PERIOD_S = 1.0
STALE_AFTER_S = 1.0
"""Wall seconds without a sensor frame after which the estimate node tells the face the sensor
data stopped (``VehicleSnapshot.sensors_healthy``, ``armed`` and ``ahrs_healthy`` false)."""
PARAM_INDEX_UNSOLICITED = 65535
"""param_index of a PARAM_VALUE no request asked for (-1 as the uint16 field carries it), as
ArduPilot's GCS::send_parameter_value sends a change made on board: a ground station must not
count it as one of the list it is about to fetch (MAVProxy then never asks for the list)."""
PARAM_LIST_RATE_HZ = 100.0  # PARAM_VALUEs per second while answering PARAM_REQUEST_LIST
PARAM_LIST_MAX_PER_TICK = 10

_MSG_ID = {name: getattr(M, f"MAVLINK_MSG_ID_{name}") for name in STREAMED}
_MSG_NAME = {v: k for k, v in _MSG_ID.items()}

# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR)
SENSORS_PRESENT = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_AHRS
)
GEOFENCE_BIT = M.MAV_SYS_STATUS_GEOFENCE

CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
"""Honest capabilities: MAVLink 2, parameters as C casts to float (PARAM_ENCODE_C_CAST, and
its deprecated predecessor PARAM_FLOAT for older ground stations), COMMAND_INT (every command is
taken over it, session 12) and MISSION_INT (the mission protocol is spoken in MISSION_REQUEST_INT,
the empty lists answered; both bits under-reported until session 15); no FTP, no offboard."""

MISSION_TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)

# MAVLink FTP (https://mavlink.io/en/services/ftp.html)
FTP_OP_TERMINATE_SESSION = 1
FTP_OP_RESET_SESSIONS = 2
FTP_OP_ACK = 128
FTP_OP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, pad, offset
FTP_PAYLOAD_LEN = 251


def _msg_id(param: float) -> int:
    """A command's message-id parameter (a float on the wire) as an int; -1 (no message) for a
    non-finite one (tests/test_fuzz_gcs.py: NaN and infinity raised out of the face)."""
    return int(param) if math.isfinite(param) else -1


def ftp_header(payload) -> tuple:
    """(seq, session, opcode, size, req_opcode, burst_complete, offset) of an FTP payload."""
    seq, session, opcode, size, req_opcode, burst, _pad, offset = _FTP_HEADER.unpack(bytes(payload[:12]))
    return seq, session, opcode, size, req_opcode, burst, offset


def flight_sw_version(major: int, minor: int, patch: int, release_type: int = M.FIRMWARE_VERSION_TYPE_DEV) -> int:
    """AUTOPILOT_VERSION.flight_sw_version as ArduPilot packs it: major, minor, patch, type bytes."""
    return (major << 24) | (minor << 16) | (patch << 8) | release_type


@dataclass
class FaceStats:
    received: int = 0
    gcs_heartbeats: int = 0
    not_for_us: int = 0  # addressed to another system/component
    unhandled: int = 0  # message types we do not react to
    param_reads: int = 0
    param_read_unknown: int = 0  # PARAM_REQUEST_READ of an unknown name/index: no answer (as ArduPilot)
    param_sets_accepted: int = 0
    param_sets_rejected: int = 0  # out of range, wrong type, not integer, not finite: answered with the value in force
    param_set_unknown: int = 0  # unknown name: no answer (as ArduPilot)
    param_lists: int = 0
    stream_requests: int = 0
    commands: int = 0
    commands_unsupported: int = 0
    ftp_naks: int = 0
    mode_requests: int = 0  # SET_MODE, DO_SET_MODE
    arming_requests: int = 0
    mission_requests: int = 0  # MISSION_REQUEST_LIST, MISSION_COUNT, MISSION_CLEAR_ALL
    signing_unsigned: int = 0  # messages ignored with signing on: no signature (all but RADIO_STATUS)
    timesyncs: int = 0  # TIMESYNC requests answered
    timesync_no_clock: int = 0  # TIMESYNC requests before the first snapshot: no boot clock yet, not answered
    signing_bad: int = 0  # protected messages ignored: wrong key / replayed timestamp
    sent: dict = field(default_factory=dict)  # message name -> packets emitted


@dataclass
class _Stream:
    interval_s: float  # 0: off
    next_due_s: float | None = None  # None: due at the next tick
    last_sent_s: float | None = None
    achieved_s: float | None = None  # running mean of the send intervals since the rate was set


@dataclass
class _Channel:
    """One ground-station link's state, as ArduPilot keeps one MAVLink channel per link: its own
    sequence counter (``mav``), stream rates, heartbeat schedule, parameter-list download and
    the packets other links' requests left for it (a PARAM_SET's broadcast PARAM_VALUE)."""

    mav: MAVLink
    streams: dict
    heartbeat_s: float = HEARTBEAT_PERIOD_S  # 0: off (SET_MESSAGE_INTERVAL -1)
    next_heartbeat_s: float | None = None
    param_queue: list = field(default_factory=list)
    param_credit: float = 0.0
    param_last_s: float | None = None
    outbox: list = field(default_factory=list)
    sensors_healthy: bool | None = None  # the sensor health last said on this link
    home_said: tuple | None = None  # the home (origin) last announced on this link


class VehicleFace:
    """The vehicle a ground station talks to.  See the module docstring and docs/gcs.md.

    ``handle(msg, now_s)`` for every message received on the GCS link (decoded by a plain
    :class:`protocol.mavlink.Decoder`, *without* the signing key: this face checks signatures
    itself); ``tick(now_s, snapshot)`` every frame.  Both return packets to send, in order.
    """

    def __init__(
        self,
        system_id: int = 1,
        component_id: int = 1,
        params: ParamTable | None = None,
        signing: SigningConfig | None = None,
        custom_mode: int = 0,  # ArduCopter flight mode number; 0 = STABILIZE
        version: tuple[int, int, int] = (0, 1, 0),
        banner: str = "quadsitl estimator",
        default_rates_hz: dict[str, float] | None = None,
        links: int = 1,
    ):
        if not isinstance(links, int) or links < 1:
            raise ValueError(f"VehicleFace.links: expected a number of links >= 1, got {links!r}")
        self.system_id = system_id
        self.component_id = component_id
        self.params = params
        self.signing = signing
        self.custom_mode = int(custom_mode)
        self.version = tuple(version)
        self.banner = banner
        self.stats = FaceStats()
        self.gcs_seen: dict[tuple[int, int], float] = {}  # (sys, comp) of GCS heartbeats -> last now_s
        rates = dict(DEFAULT_RATES_HZ if default_rates_hz is None else default_rates_hz)
        unknown = set(rates) - set(STREAMED)
        if unknown:
            raise ValueError(f"default_rates_hz: expected keys among {STREAMED}, got {sorted(unknown)}")
        self._default_rates = {n: float(rates.get(n, 0.0)) for n in STREAMED}
        self._channels: list[_Channel] = []
        for i in range(links):
            mav = make_mav(system_id, component_id)
            if signing is not None:
                s = mav.signing
                s.secret_key = bytes(signing.key)
                s.link_id = (signing.link_id + i) & 0xFF  # one signing stream per link, as ArduPilot's channels
                s.timestamp = signing.initial_timestamp
                s.sign_outgoing = True
            self._channels.append(_Channel(mav, {n: _Stream(self._interval(r)) for n, r in self._default_rates.items()}))
        self._ch: _Channel = self._channels[0]  # the link being answered or ticked
        self._last: VehicleSnapshot | None = None
        self._stream_ts: dict[tuple[int, int, int], int] = {}

    @property
    def links(self) -> int:
        return len(self._channels)

    @property
    def mav(self) -> MAVLink:
        """The MAVLink instance (sequence counter, signing) of the link being served."""
        return self._ch.mav

    def _use(self, link: int | None) -> _Channel:
        if link is not None:
            if not 0 <= link < len(self._channels):
                raise ValueError(f"link: expected 0..{len(self._channels) - 1}, got {link!r}")
            self._ch = self._channels[link]
        return self._ch

    def select_link(self, link: int) -> None:
        """The link that the next :meth:`handle` / :meth:`tick` / :meth:`param_value_packet`
        without a ``link`` argument serve (0 at start)."""
        self._use(link)

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def _interval(rate_hz: float) -> float:
        return 0.0 if rate_hz <= 0 else 1.0 / min(rate_hz, MAX_RATE_HZ)

    def _out(self, msg) -> bytes:
        name = msg.get_type()
        self.stats.sent[name] = self.stats.sent.get(name, 0) + 1
        return encode(self.mav, msg)

    def rate_hz(self, name: str, link: int = 0) -> float:
        """Current rate of a streamed message on ``link`` (0 = off)."""
        iv = self._channels[link].streams[name].interval_s
        return 0.0 if iv == 0 else 1.0 / iv

    def set_rate(self, name: str, rate_hz: float, now_s: float | None = None, link: int | None = None) -> None:
        """Set a stream's rate on ``link``, or on every link when ``link`` is None."""
        for ch in (self._channels if link is None else [self._channels[link]]):
            self._set_stream(ch, name, rate_hz)

    def _set_stream(self, ch: _Channel, name: str, rate_hz: float) -> None:
        st = ch.streams[name]
        st.interval_s = self._interval(rate_hz)
        st.next_due_s = None
        st.last_sent_s = st.achieved_s = None

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.system_id):
            return False
        if target_component is not None and target_component not in (0, self.component_id):
            return False
        return True

    def _signature_ok(self, msg) -> bool | None:
        """True: correctly signed; False: signed but wrong; None: unsigned."""
        buf = bytearray(msg.get_msgbuf())
        if len(buf) < 10 or buf[0] != M.PROTOCOL_MARKER_V2 or not (buf[2] & M.MAVLINK_IFLAG_SIGNED):
            return None
        if len(buf) < 10 + M.MAVLINK_SIGNATURE_BLOCK_LEN:
            return False
        # our own check, hash before timestamp: pymavlink's check_signature records a stream's
        # timestamp before comparing the hash, so one forged packet could lock the real GCS out
        if hashlib.sha256(bytes(self.signing.key) + bytes(buf[:-6])).digest()[:6] != bytes(buf[-6:]):
            return False
        link_id = buf[-13]
        ts = int.from_bytes(bytes(buf[-12:-6]), "little")
        key = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self._stream_ts.get(key)
        if last is not None and ts <= last:
            return False  # replayed or reordered
        ours = max(ch.mav.signing.timestamp for ch in self._channels)
        if last is None and ts + 60 * SIGNING_TICKS_PER_S < ours:
            return False  # a new stream more than a minute in the past (MAVLink 2 signing rule)
        self._stream_ts[key] = ts
        for ch in self._channels:  # the vehicle's signing clock is one, whichever link moved it
            ch.mav.signing.timestamp = max(ch.mav.signing.timestamp, ts)
        return True

    # ------------------------------------------------------------------ incoming

    def handle(self, msg, now_s: float, link: int | None = None) -> list[bytes]:
        """React to one message from GCS link ``link`` (default: the one :meth:`select_link`
        chose); returns the packets to send on that link now. What other links must hear of it
        (a PARAM_SET's PARAM_VALUE) goes out at their next :meth:`tick`."""
        self._use(link)
        self.stats.received += 1
        kind = msg.get_type()
        if self.signing is not None and kind not in UNSIGNED_ALLOWED:
            ok = self._signature_ok(msg)
            if ok is None:
                self.stats.signing_unsigned += 1
                return []
            if not ok:
                self.stats.signing_bad += 1
                return []
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is None:
            self.stats.unhandled += 1
            return []
        return handler(msg, now_s)

    def _on_timesync(self, msg, now_s):
        """A time-sync request (``tc1`` 0) is answered as common.xml defines and ArduPilot does:
        ``tc1`` our own time in ns on the clock the messages' ``time_boot_ms`` run on (the last
        snapshot's, the simulated time since boot; ArduPilot answers ``micros64() * 1000``, its
        ``time_boot_ms`` clock), ``ts1`` the request's echoed. Until session 15 ``tc1`` was the
        wall time since the face started: an offset learnt from it mis-stamped every message by
        the estimator's head start (and drifted at ``--speed max``). Before the first snapshot
        there is no boot clock: not answered (counted). A reply (``tc1`` != 0: someone answering
        ours, which we never send) is ignored."""
        if msg.tc1 != 0:
            return []
        if self._last is None:
            self.stats.timesync_no_clock += 1
            return []
        self.stats.timesyncs += 1
        tc1 = max(1, int(self._last.time_boot_ms) * 1_000_000)  # tc1 0 would read as a request
        return [self._out(M.MAVLink_timesync_message(tc1, msg.ts1))]

    def _on_heartbeat(self, msg, now_s):
        if msg.type == M.MAV_TYPE_GCS:
            self.stats.gcs_heartbeats += 1
            self.gcs_seen[(msg.get_srcSystem(), msg.get_srcComponent())] = now_s
        return []

    # params

    def _param_value(self, index: int, wire_index: int | None = None):
        spec = self.params.spec_at(index)
        return M.MAVLink_param_value_message(
            spec.name.encode("ascii"), float(self.params.value_at(index)), spec.type, len(self.params),
            index if wire_index is None else wire_index,
        )

    def _on_param_request_list(self, msg, now_s):
        if not self._for_us(msg.target_system, msg.target_component) or self.params is None:
            self.stats.not_for_us += 1
            return []
        self.stats.param_lists += 1
        ch = self._ch  # the list goes to the link that asked (ArduPilot: that channel's queue)
        ch.param_queue = list(range(len(self.params)))
        ch.param_credit = 1.0  # the first goes out at the next tick
        ch.param_last_s = now_s
        major, minor, patch = self.version
        text = f"{self.banner} V{major}.{minor}.{patch}"[:50]
        return [self._out(M.MAVLink_statustext_message(M.MAV_SEVERITY_INFO, text.encode("ascii")))]

    def _on_param_request_read(self, msg, now_s):
        if not self._for_us(msg.target_system, msg.target_component) or self.params is None:
            self.stats.not_for_us += 1
            return []
        self.stats.param_reads += 1
        if msg.param_index >= 0:
            if msg.param_index >= len(self.params):
                self.stats.param_read_unknown += 1
                return []
            index = msg.param_index
        else:
            name = _param_name(msg.param_id)
            if name not in self.params:
                self.stats.param_read_unknown += 1
                return []
            index = self.params.index(name)
        return [self._out(self._param_value(index))]

    def _on_param_set(self, msg, now_s):
        if not self._for_us(msg.target_system, msg.target_component) or self.params is None:
            self.stats.not_for_us += 1
            return []
        name = _param_name(msg.param_id)
        result = self.params.set(name, msg.param_value, msg.param_type)
        if result == SetResult.UNKNOWN:
            self.stats.param_set_unknown += 1
            return []
        if result == SetResult.ACCEPTED:
            self.stats.param_sets_accepted += 1
            index = self.params.index(name)
            # every other link hears the new value too (the parameter protocol broadcasts the
            # answer to a write; ArduPilot's AP_Param::save sends it on every channel), as an
            # unsolicited PARAM_VALUE (index 65535: no entry of a list that link may be fetching);
            # until session 15 only the asking link heard it and a second GCS kept the old value
            # kept as a message and encoded at that link's tick: encoded now, it took the link's
            # next sequence number ahead of replies sent on it before its tick (out of order)
            for ch in self._channels:
                if ch is not self._ch:
                    ch.outbox.append(self._param_value(index, PARAM_INDEX_UNSOLICITED))
            return [self._out(self._param_value(index))]
        self.stats.param_sets_rejected += 1
        # the PARAM_VALUE carries the value in force; a STATUSTEXT says why, as ArduPilot says
        # "Param write denied (NAME)" (a ground station shows it; MAVProxy's own line only says
        # the value came back different)
        spec = self.params.spec(name)
        text = _denied_text(name, result, spec)
        return [self._out(self._param_value(self.params.index(name))),
                self._out(M.MAVLink_statustext_message(M.MAV_SEVERITY_WARNING, text.encode("ascii")))]

    # streams and commands

    def _on_request_data_stream(self, msg, now_s):
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats.not_for_us += 1
            return []
        self.stats.stream_requests += 1
        if msg.start_stop not in (0, 1):
            return []
        rate = float(msg.req_message_rate) if msg.start_stop == 1 else 0.0
        if msg.req_stream_id == M.MAV_DATA_STREAM_ALL:
            names = [n for group in STREAM_MESSAGES.values() for n in group]
        else:
            names = list(STREAM_MESSAGES.get(msg.req_stream_id, ()))
        for n in names:  # this link's rates only (ArduPilot's SRn_ parameters are per channel)
            self._set_stream(self._ch, n, rate)
        return []

    def _ack(self, msg, result: int) -> bytes:
        return self._out(
            M.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _on_command_int(self, msg, now_s):
        """COMMAND_INT carries the same commands (common.xml: either carrier may be used); none
        of ours takes a position, so its param1-4 mean what COMMAND_LONG's do and the command is
        answered as over COMMAND_LONG."""
        return self._on_command_long(msg, now_s)

    def _on_command_long(self, msg, now_s):
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats.not_for_us += 1
            return []
        self.stats.commands += 1
        cmd = msg.command
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = _msg_id(msg.param1)
            name = _MSG_NAME.get(msg_id)
            interval_us = msg.param2
            is_heartbeat = msg_id == M.MAVLINK_MSG_ID_HEARTBEAT
            if (name is None and not is_heartbeat) or not math.isfinite(interval_us):
                return [self._ack(msg, M.MAV_RESULT_DENIED)]
            if is_heartbeat:
                # ArduPilot takes an interval for HEARTBEAT like any message's (MSG_HEARTBEAT);
                # DENIED until session 15. On this link only, as every interval
                if interval_us == 0:
                    self._ch.heartbeat_s = HEARTBEAT_PERIOD_S
                elif interval_us < 0:
                    self._ch.heartbeat_s = 0.0
                else:
                    self._ch.heartbeat_s = max(interval_us * 1e-6, 1.0 / MAX_RATE_HZ)
                self._ch.next_heartbeat_s = None
                return [self._ack(msg, M.MAV_RESULT_ACCEPTED)]
            if interval_us == 0:
                rate = self._default_rates[name]
            elif interval_us < 0:
                rate = 0.0
            else:
                rate = 1e6 / interval_us
            self._set_stream(self._ch, name, rate)  # this link's (ArduPilot: per channel)
            return [self._ack(msg, M.MAV_RESULT_ACCEPTED)]
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = _msg_id(msg.param1)
            if msg_id not in M.mavlink_map:
                return [self._ack(msg, M.MAV_RESULT_DENIED)]  # not a message of the dialect
            name = _MSG_NAME.get(msg_id)
            if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
                hb = self._ch.heartbeat_s
                interval_us = -1 if hb == 0 else int(round(hb * 1e6))
            elif name is None:
                interval_us = 0  # MESSAGE_INTERVAL: 0 = not available (we cannot stream it)
            else:
                st = self._ch.streams[name]
                iv = st.interval_s
                if iv != 0 and st.achieved_s is not None and st.achieved_s > iv * ACHIEVED_SLACK:
                    iv = st.achieved_s  # the ticks cannot carry the rate set: say what goes out
                interval_us = -1 if iv == 0 else int(round(iv * 1e6))  # -1 = disabled
            return [
                self._ack(msg, M.MAV_RESULT_ACCEPTED),
                self._out(M.MAVLink_message_interval_message(msg_id, interval_us)),
            ]
        if cmd == M.MAV_CMD_DO_SET_MODE:
            return [self._ack(msg, self._mode_result(msg.param1, msg.param2))]
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            # the estimator does not command the motors: it is armed while the vehicle flies
            # (the heartbeat says so); arming it then is accepted (it holds); disarming, or arming
            # before the flight, FAILED, as ArduPilot answers an arming or disarming it could not
            # do; a param1 other than 0 / 1 UNSUPPORTED, as ArduPilot's handler
            armed = self._last.armed if self._last is not None else False
            self.stats.arming_requests += 1
            if msg.param1 not in (0.0, 1.0):
                return [self._ack(msg, M.MAV_RESULT_UNSUPPORTED)]
            return [self._ack(msg, M.MAV_RESULT_ACCEPTED if msg.param1 == 1.0 and armed else M.MAV_RESULT_FAILED)]
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return [self._ack(msg, M.MAV_RESULT_ACCEPTED), self._out(self.autopilot_version())]
        if cmd == M.MAV_CMD_GET_HOME_POSITION:
            return self._answer_with(msg, "HOME_POSITION")
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            msg_id = _msg_id(msg.param1)
            if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                return [self._ack(msg, M.MAV_RESULT_ACCEPTED), self._out(self.autopilot_version())]
            if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
                return self._answer_with(msg, "HOME_POSITION")
            if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
                return [self._ack(msg, M.MAV_RESULT_ACCEPTED), self._out(self._heartbeat(self._last))]
            if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:
                # no UNIX time here (the simulated GPS carries no date): 0, as ArduPilot sends
                # before its GPS has one; the boot time is the simulated clock's
                boot_ms = self._last.time_boot_ms if self._last is not None else 0
                return [self._ack(msg, M.MAV_RESULT_ACCEPTED), self._out(M.MAVLink_system_time_message(0, boot_ms))]
            if msg_id in _MSG_NAME:
                return self._answer_with(msg, _MSG_NAME[msg_id])
            return [self._ack(msg, M.MAV_RESULT_DENIED)]
        self.stats.commands_unsupported += 1
        return [self._ack(msg, M.MAV_RESULT_UNSUPPORTED)]

    def _mode_result(self, base_mode, custom_mode) -> int:
        """DO_SET_MODE / SET_MODE: the one mode this vehicle has (``custom_mode``, STABILIZE) is
        accepted; any other is FAILED, as ArduPilot answers a mode it cannot enter; a request
        without the custom-mode flag DENIED, as ArduPilot's (it names no ArduPilot mode)."""
        self.stats.mode_requests += 1
        if not (math.isfinite(base_mode) and int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return M.MAV_RESULT_DENIED
        ok = math.isfinite(custom_mode) and custom_mode == self.custom_mode
        return M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_FAILED

    def _on_set_mode(self, msg, now_s):
        if not self._for_us(msg.target_system):
            self.stats.not_for_us += 1
            return []
        # ArduPilot answers the (deprecated) SET_MODE message with a COMMAND_ACK whose command
        # is the message id, 11
        result = self._mode_result(msg.base_mode, msg.custom_mode)
        return [self._out(M.MAVLink_command_ack_message(
            M.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))]

    def param_value_packet(self, name: str, link: int | None = None) -> bytes:
        """PARAM_VALUE of ``name`` with the value in force, encoded for ``link`` (its sequence
        counter): the bridge announces a set it had to undo (docs/gcs.md), so a ground station
        never keeps a value the vehicle does not hold."""
        self._use(link)
        return self._out(self._param_value(self.params.index(name), PARAM_INDEX_UNSOLICITED))

    def _answer_with(self, msg, name: str) -> list[bytes]:
        """ACK then the message, or ACK FAILED if it cannot be built yet (no snapshot / no home)."""
        built = self._build(name, self._last) if self._last is not None else None
        if built is None:
            return [self._ack(msg, M.MAV_RESULT_FAILED)]
        return [self._ack(msg, M.MAV_RESULT_ACCEPTED), self._out(built)]

    def _on_file_transfer_protocol(self, msg, now_s):
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats.not_for_us += 1
            return []
        seq, session, opcode, _size, _req, _burst, offset = ftp_header(msg.payload)
        if opcode in (FTP_OP_TERMINATE_SESSION, FTP_OP_RESET_SESSIONS):
            reply_op, data = FTP_OP_ACK, b""  # no session is open: terminating one trivially succeeds
        else:
            reply_op, data = FTP_OP_NAK, bytes([FTP_ERR_UNKNOWN_COMMAND])
            self.stats.ftp_naks += 1
        header = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply_op, len(data), opcode, 0, 0, offset)
        payload = (header + data).ljust(FTP_PAYLOAD_LEN, b"\0")
        return [
            self._out(
                M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(), payload)
            )
        ]

    def _mission_ack(self, msg, result: int, mission_type: int) -> bytes:
        return self._out(M.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

    def _mission_refusal(self, msg, types) -> list | None:
        """The answer every mission message shares before its own: silence for another
        system's, MISSION_ACK UNSUPPORTED for a mission type outside ``types``; None to go on."""
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats.not_for_us += 1
            return []
        self.stats.mission_requests += 1
        if msg.mission_type not in types:
            return [self._mission_ack(msg, M.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
        return None

    def _on_mission_request_list(self, msg, now_s):
        # MAV_MISSION_TYPE_ALL is for MISSION_CLEAR_ALL only (common.xml)
        refused = self._mission_refusal(msg, MISSION_TYPES)
        if refused is not None:
            return refused
        # no missions, fences or rally points: an empty list ends the GCS's download at once
        return [self._out(M.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))]

    def _on_mission_request_int(self, msg, now_s):
        """An item of a list we reported empty: none exists, so MISSION_ACK INVALID_SEQUENCE at
        once (the mission protocol's answer for a sequence number out of range), not silence."""
        refused = self._mission_refusal(msg, MISSION_TYPES)
        if refused is not None:
            return refused
        return [self._mission_ack(msg, M.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)]

    _on_mission_request = _on_mission_request_int  # the deprecated float form: the same answer

    def _on_mission_count(self, msg, now_s):
        """An upload: this vehicle stores no items, so an empty one is accepted at once (it is
        what we hold) and any other is refused with NO_SPACE before its first item."""
        refused = self._mission_refusal(msg, MISSION_TYPES)
        if refused is not None:
            return refused
        result = M.MAV_MISSION_ACCEPTED if msg.count == 0 else M.MAV_MISSION_NO_SPACE
        return [self._mission_ack(msg, result, msg.mission_type)]

    def _on_mission_clear_all(self, msg, now_s):
        refused = self._mission_refusal(msg, MISSION_TYPES + (M.MAV_MISSION_TYPE_ALL,))
        if refused is not None:
            return refused
        return [self._mission_ack(msg, M.MAV_MISSION_ACCEPTED, msg.mission_type)]  # nothing to clear

    # ------------------------------------------------------------------ outgoing

    def autopilot_version(self):
        major, minor, patch = self.version
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES,
            flight_sw_version(major, minor, patch),
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            0,
            [0] * 18,
        )

    def _heartbeat(self, snap: VehicleSnapshot | None = None):
        armed = snap.armed if snap is not None else False
        # what ArduCopter sends in STABILIZE (GCS_MAVLINK_Copter::base_mode): stabilised, manual
        # input, a custom mode; plus SAFETY_ARMED when armed (209 armed, 81 disarmed)
        base_mode = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                     | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0))
        status = M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY
        return M.MAVLink_heartbeat_message(
            M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode, self.custom_mode, status, 3
        )

    def _build(self, name: str, s: VehicleSnapshot):
        """The message ``name`` from snapshot ``s``; ``None`` when it has nothing to report."""
        if name == "ATTITUDE":
            return encode_attitude(self.mav, s.time_boot_ms, s.q_nb, s.omega_b)
        if name == "LOCAL_POSITION_NED":
            if s.origin is None:  # no local frame before the first fix (ArduPilot sends none either)
                return None
            return encode_local_position_ned(self.mav, s.time_boot_ms, s.p_n, s.v_n)
        if name == "SYS_STATUS":
            return self._sys_status(s)
        if name == "GPS_RAW_INT":
            return _gps_raw_int(s.gps if s.sensors_healthy else None)  # no data: no fix
        if name == "VFR_HUD":
            geo = s.geodetic()
            alt = geo[2] if geo is not None else -float(s.p_n[2])
            w = units.to_wire
            return M.MAVLink_vfr_hud_message(
                s.groundspeed,  # airspeed: no airspeed sensor; ground speed, as ArduCopter without one
                w("VFR_HUD", "groundspeed", s.groundspeed),
                w("VFR_HUD", "heading", s.heading_rad),
                int(s.throttle_pct),
                alt,
                w("VFR_HUD", "climb", s.climb),
            )
        geo = s.geodetic()
        if geo is None:
            return None
        lat, lon, alt = geo
        w = units.to_wire
        if name == "GLOBAL_POSITION_INT":
            return encode_global_position_int(self.mav, s.time_boot_ms, lat, lon, alt, -float(s.p_n[2]),
                                              s.v_n, s.heading_rad)
        if name == "HOME_POSITION":
            lat0, lon0, alt0 = s.origin
            return M.MAVLink_home_position_message(
                units.deg_to_e7(lat0), units.deg_to_e7(lon0), units.m_to_mm(alt0),
                0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.time_boot_ms * 1000,
            )
        if name == "GPS_GLOBAL_ORIGIN":
            lat0, lon0, alt0 = s.origin
            return M.MAVLink_gps_global_origin_message(
                units.deg_to_e7(lat0), units.deg_to_e7(lon0), units.m_to_mm(alt0), s.time_boot_ms * 1000)
        raise KeyError(name)

    def _sys_status(self, s: VehicleSnapshot):
        health = SENSORS_PRESENT | GEOFENCE_BIT  # geofence "healthy" = not breached (ArduPilot sets it so)
        if not s.sensors_healthy:
            # no sensor data: every sensor unhealthy (MAV_SYS_STATUS_SENSOR: 0 = unhealthy), as
            # ArduPilot reports sensors that stopped sampling; present and enabled still
            health = GEOFENCE_BIT
        if s.gps is None or s.gps.fix_type < 3:
            health &= ~M.MAV_SYS_STATUS_SENSOR_GPS
        if not s.ahrs_healthy:
            health &= ~M.MAV_SYS_STATUS_AHRS
        return M.MAVLink_sys_status_message(
            SENSORS_PRESENT, SENSORS_PRESENT, health, 0, UINT16_UNKNOWN, -1, -1, 0, 0, 0, 0, 0, 0
        )

    def tick(self, now_s: float, snapshot: VehicleSnapshot | None = None, link: int | None = None) -> list[bytes]:
        """Packets due at ``now_s`` on ``link`` (default: the one :meth:`select_link` chose):
        what other links' requests left for it, HEARTBEAT at its interval (1 Hz), the streams at
        this link's rates (at most one of each per tick), a STATUSTEXT when the sensor data stops
        or comes back, and the next PARAM_VALUEs of this link's list download (100 per second,
        at most 10 per tick). Without a snapshot only heartbeats and parameters go out. With
        several links, tick each one every frame."""
        ch = self._use(link)
        if self.signing is not None:
            # keep the signing timestamp near real time in real-time runs (it must never go back)
            ts = self.signing.initial_timestamp + int(now_s * SIGNING_TICKS_PER_S)
            ch.mav.signing.timestamp = max(ch.mav.signing.timestamp, ts)
        out: list[bytes] = [self._out(m) for m in ch.outbox]  # messages other links' requests left
        ch.outbox = []
        if ch.heartbeat_s > 0 and (ch.next_heartbeat_s is None or now_s >= ch.next_heartbeat_s):
            out.append(self._out(self._heartbeat(snapshot)))
            ch.next_heartbeat_s = _advance(ch.next_heartbeat_s, ch.heartbeat_s, now_s)
        if snapshot is not None:
            self._last = snapshot
            healthy = bool(snapshot.sensors_healthy)
            if ch.sensors_healthy is not None and healthy != ch.sensors_healthy:
                text = SENSORS_BACK_TEXT if healthy else SENSORS_LOST_TEXT
                sev = M.MAV_SEVERITY_INFO if healthy else M.MAV_SEVERITY_WARNING
                out.append(self._out(M.MAVLink_statustext_message(sev, text.encode("ascii"))))
            ch.sensors_healthy = healthy
            if snapshot.origin is None:
                ch.home_said = None  # a reset: the next origin is announced, even the same one
            elif snapshot.origin != ch.home_said:
                # home is announced unasked once set (and when it moves), as ArduPilot's
                # AP_AHRS::set_home sends HOME_POSITION and GPS_GLOBAL_ORIGIN: a ground station
                # that asked before the first fix had its answer FAILED and asks no more
                ch.home_said = snapshot.origin
                out.append(self._out(self._build("HOME_POSITION", snapshot)))
                out.append(self._out(self._build("GPS_GLOBAL_ORIGIN", snapshot)))
            for name in STREAMED:
                st = ch.streams[name]
                if st.interval_s == 0:
                    continue
                if st.next_due_s is None or now_s >= st.next_due_s - 1e-9:
                    st.next_due_s = _advance(st.next_due_s, st.interval_s, now_s)
                    built = self._build(name, snapshot)
                    if built is not None:
                        out.append(self._out(built))
                        if st.last_sent_s is not None:
                            d = now_s - st.last_sent_s
                            st.achieved_s = d if st.achieved_s is None else st.achieved_s + ACHIEVED_GAIN * (d - st.achieved_s)
                        st.last_sent_s = now_s
        if ch.param_queue:
            dt = max(0.0, now_s - ch.param_last_s)
            ch.param_last_s = now_s
            ch.param_credit = min(ch.param_credit + dt * PARAM_LIST_RATE_HZ, PARAM_LIST_MAX_PER_TICK)
            while ch.param_queue and ch.param_credit >= 1.0:
                ch.param_credit -= 1.0
                out.append(self._out(self._param_value(ch.param_queue.pop(0))))
        return out


def _advance(due: float | None, period: float, now_s: float) -> float:
    """Next due time: one period after the last due time (no drift), or after now if we fell
    more than a period behind (no burst of catch-up messages)."""
    if due is None:
        return now_s + period
    nxt = due + period
    return nxt if nxt > now_s else now_s + period


SENSORS_LOST_TEXT = "No sensor data: sensors unhealthy, disarmed"
SENSORS_BACK_TEXT = "Sensor data back"

STATUSTEXT_LEN = 50


def _fmt_bound(x: float, digits: int) -> str:
    return f"{x:.{digits}g}"


def _denied_text(name: str, result: str, spec: ParamSpec) -> str:
    """The STATUSTEXT of a refused PARAM_SET, at most 50 characters and never cut inside a
    number: "Param NAME denied: outside LO..HI", shortened (no "Param ", then the bounds to
    fewer digits) until it fits. Until session 15 it was cut at 50 characters, which could take
    the last digit off a bound ("outside -3.14159..3.1415" for COMPASS_DEC)."""
    if result != SetResult.OUT_OF_RANGE:
        why = {SetResult.WRONG_TYPE: "wrong type", SetResult.NOT_INTEGER: "not an integer",
               SetResult.NOT_FINITE: "not finite", SetResult.REFUSED: "not possible now"}.get(result, str(result))
        for text in (f"Param {name} denied: {why}", f"{name} denied: {why}"):
            if len(text) <= STATUSTEXT_LEN:
                return text
        return f"{name}: {why}"[:STATUSTEXT_LEN]
    for digits in (6, 4, 3, 2):
        rng = f"{_fmt_bound(spec.min, digits)}..{_fmt_bound(spec.max, digits)}"
        for text in (f"Param {name} denied: outside {rng}", f"{name} denied: outside {rng}", f"{name}: outside {rng}"):
            if len(text) <= STATUSTEXT_LEN:
                return text
    return f"{name} denied: out of range"[:STATUSTEXT_LEN]


def _param_name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.split("\0", 1)[0]


def _gps_raw_int(fix: GpsFix | None):
    """GPS_RAW_INT of the receiver's last report. ``None`` (no report, none for the timeout, or
    the sensors stopped): NO_GPS with 0 satellites, what ArduPilot's AP_GPS sends once its
    GPS_TIMEOUT_MS clears the receiver's state. A report without a position (fix type 0 or 1)
    keeps its fix type and satellites; any field a report lacks (NaN: a 2D fix's altitude, a
    VTG without a course) goes out as 65535 for vel/cog (common.xml's unknown) and 0 for
    lat/lon/alt (common.xml defines no unknown value for them; the fix type says what holds),
    never as a crash that costs the tick its other messages."""
    if fix is None or int(fix.fix_type) < 2:
        kind = M.GPS_FIX_TYPE_NO_GPS if fix is None else int(fix.fix_type)
        sats = 0 if fix is None else int(fix.satellites)
        return M.MAVLink_gps_raw_int_message(
            0 if fix is None else units.to_wire("GPS_RAW_INT", "time_usec", fix.t_s), kind, 0, 0, 0,
            UINT16_UNKNOWN, UINT16_UNKNOWN, UINT16_UNKNOWN, UINT16_UNKNOWN, sats
        )
    g = "GPS_RAW_INT"
    w = units.to_wire
    known = math.isfinite
    vel = fix.ground_speed
    # eph/epv here are HDOP/VDOP x 100 (common.xml), not the accuracy in cm HIL_GPS carries;
    # the accuracies go in the MAVLink 2 extensions h_acc / v_acc (mm). HIL_GPS gives no HDOP:
    # then the one its accuracy implies at the NMEA path's 2 m UERE (eph_m = HDOP x UERE), as
    # ArduPilot always sends an HDOP (65535 read as HDOP 655.35 in a ground station)
    dop = fix.hdop
    if math.isnan(dop) and math.isfinite(fix.eph_m):
        dop = fix.eph_m / UERE_M
    hdop = w(g, "eph", dop)
    h_acc = 0 if math.isnan(fix.eph_m) else units.m_to_mm(fix.eph_m)
    v_acc = 0 if math.isnan(fix.epv_m) else units.m_to_mm(fix.epv_m)
    return M.MAVLink_gps_raw_int_message(
        w(g, "time_usec", fix.t_s),
        int(fix.fix_type),
        w(g, "lat", fix.lat_deg) if known(fix.lat_deg) else 0,
        w(g, "lon", fix.lon_deg) if known(fix.lon_deg) else 0,
        w(g, "alt", fix.alt_m) if known(fix.alt_m) else 0,
        hdop,
        UINT16_UNKNOWN,
        w(g, "vel", vel) if known(vel) else UINT16_UNKNOWN,
        w(g, "cog", fix.course_rad if known(vel) and vel > 0 else None),
        int(fix.satellites),
        0,
        h_acc,
        v_acc,
        0,
        0,
        0,
    )
