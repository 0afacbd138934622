"""
Read GPS, IMU and rudder messages from ROS bags, whatever container they come in.

Supported inputs (:func:`open_bag` picks the reader from the path):

* a rosbag2 **directory** (``metadata.yaml`` + ``.mcap`` or ``.db3`` files) and a ROS 1 ``.bag``
  file: read with ``rosbags.highlevel.AnyReader``; message definitions embedded in the bag are used
  when present, the ROS 2 Jazzy type store otherwise;
* a bare ``.mcap`` **file** without ``metadata.yaml`` (as Foxglove and other recorders write them):
  read with the ``mcap`` library's reader; the ``ros2msg``/``ros2idl`` schemas the file carries are
  registered in a rosbags type store, which deserializes the CDR payloads (Jazzy types where a
  channel has no schema).

Every failure is a :class:`BagReadError` naming the bag, the topic and what was found.

:func:`read_sensors` turns the three sensor topics into plain arrays (:class:`SensorLog`), applying
the settings of :class:`ExtractSettings` (topic names, rudder unit and sign, IMU mounting yaw) and
rejecting -- and counting by reason -- every message that must not reach the estimator: fixes with
status NO_FIX, NaN/Inf fields, zero or non-increasing stamps, bad quaternions, a missing rudder
joint. (Impossible position jumps are rejected in :mod:`ship_ident.bagio.estimate`, after
projection.) With ``gps_velocity_topic`` set, the receiver's velocity too (ENU -> NED here, by
:func:`enu_to_ned`; NaN/Inf, a speed of ``max_speed_mps`` or more and bad stamps rejected).
"""

from __future__ import annotations

import math
import os
import sqlite3
import struct
from collections import Counter
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence

import numpy as np

from ship_ident.errors import ShipIdentError

NAVSATFIX = 'sensor_msgs/msg/NavSatFix'
IMU = 'sensor_msgs/msg/Imu'
FLOAT64 = 'std_msgs/msg/Float64'
JOINTSTATE = 'sensor_msgs/msg/JointState'
RUDDER_TYPES = (FLOAT64, JOINTSTATE)
TWIST_COV_STAMPED = 'geometry_msgs/msg/TwistWithCovarianceStamped'
TWIST_STAMPED = 'geometry_msgs/msg/TwistStamped'
GPS_VELOCITY_TYPES = (TWIST_COV_STAMPED, TWIST_STAMPED)
NAVSAT_STATUS_NO_FIX = -1  # sensor_msgs/NavSatStatus.STATUS_NO_FIX
MAX_ACCEL = 16 * 9.80665  # m/s^2: above the range of the MEMS accelerometers of ship IMUs


class BagReadError(ShipIdentError):
    """
    A bag cannot be read: missing, truncated or corrupt, or a required topic absent or mistyped.

    The message is always one line: runs of whitespace (the newlines of a wrapped library message,
    such as a YAML parser's pointer to the bad column) become single spaces.
    """

    def __init__(self, message: str = ''):
        super().__init__(one_line(message))


def one_line(text, limit: int = 0) -> str:
    """``text`` on one line (whitespace runs -> one space); cut to ``limit`` characters if > 0."""
    out = ' '.join(str(text).split())
    if limit and len(out) > limit:
        out = out[: max(0, limit - 3)].rstrip() + '...'
    return out


@dataclass
class ExtractSettings:
    """
    Every setting of ``ship-ident extract`` and of the ``player`` node (same names, same defaults).

    Angles in the bag are interpreted as follows: the rudder value (Float64 ``data`` or the
    JointState position of ``rudder_joint``) times ``rudder_sign``, converted from ``rudder_unit``,
    is the core's delta (rad, positive turning the ship to starboard). ``imu_yaw_offset_deg`` is
    the yaw of the IMU's x axis relative to the bow, counter-clockwise positive (REP 103 sense):
    the ship's ENU yaw is the IMU yaw minus the offset.
    """

    gps_topic: str = '/gps/fix'
    imu_topic: str = '/imu/data'
    rudder_topic: str = '/rudder'
    rudder_joint: str = 'rudder'
    rudder_unit: str = 'rad'  # 'rad' | 'deg'
    rudder_sign: float = 1.0  # +1 | -1
    imu_yaw_offset_deg: float = 0.0
    rate_hz: float = 10.0  # identification rate of the output grid
    stamp_source: str = 'header'  # 'header' (message stamps) | 'log' (bag receive times)
    gps_latency_s: float = 0.0  # subtracted from GPS times (when stamps are receive times)
    max_stamp_skew_s: float = 5.0  # a header stamp farther than this from its log time is rejected
    gps_sigma_m: float = 1.0  # horizontal GPS noise (1 sigma) assumed by the Kalman filter
    accel_noise: float = 0.005  # m/s^2/sqrt(Hz): accelerometer white noise assumed by the filter
    accel_bias_walk: float = 0.0005  # m/s^2/sqrt(s): random walk of the accelerometer bias
    accel_bias_sigma: float = (
        0.02  # m/s^2: initial uncertainty of the horizontal accelerometer bias
    )
    estimate_gyro_bias: bool = (
        True  # offline: remove the gyro's mean bias, from the heading's change
    )
    gyro_bias_sigma_deg_s: float = 0.2  # live: the gyro's turn-on bias, 1 sigma (deg/s)
    use_accel: bool = True  # aid the filter with the IMU's accelerations when it has them
    no_accel_noise: float = 0.05  # m/s^2/sqrt(Hz): body u, v random walk when not aided
    max_speed_mps: float = 25.0  # implied speed above which a fix is an impossible jump
    jump_tolerance_m: float = 10.0  # ... plus this allowance for GPS noise
    max_gps_gap_s: float = 1.0  # grid points inside a longer gap between good fixes are dropped
    max_imu_gap_s: float = 0.2  # ... or farther than this from any good IMU sample
    max_rudder_age_s: float = 1.0  # ... or with a rudder reading older than this
    rudder_mode: str = 'hold'  # 'hold' (last value) | 'interp' (linear)
    gps_antenna_x_m: float = 0.0  # GPS antenna relative to the IMU (body origin), forward (FLU)
    gps_antenna_y_m: float = 0.0  # ... to port (FLU)
    gps_covariance: str = 'message'  # 'message' (the fix's own covariance when known) | 'fixed'
    output_lag_s: float = 2.0  # live estimate: published this long after its time (fixed lag)
    max_wait_s: float = 0.5  # live estimate: wait at most this for a late GPS or rudder
    startup_s: float = 30.0  # live estimate: the states of a (re)started filter's first seconds
    # are not published (its velocity and accelerometer bias are still converging)
    gps_velocity_topic: str = ''  # the receiver's ENU velocity (Doppler); '' = not used
    gps_velocity_sigma: float = 0.1  # m/s per axis, when the message has no usable covariance

    def validate(self) -> 'ExtractSettings':
        err = []
        for name in ('gps_topic', 'imu_topic', 'rudder_topic'):
            if not str(getattr(self, name)).startswith('/'):
                err.append(
                    f'{name} must be an absolute topic name starting with "/", got '
                    f'{getattr(self, name)!r}'
                )
        vt = str(self.gps_velocity_topic)
        if vt and not vt.startswith('/'):
            err.append(
                f'gps_velocity_topic must be empty (not used) or an absolute topic name '
                f'starting with "/", got {vt!r}'
            )
        if self.rudder_unit not in ('rad', 'deg'):
            err.append(f"rudder_unit must be 'rad' or 'deg', got {self.rudder_unit!r}")
        if float(self.rudder_sign) not in (1.0, -1.0):
            err.append(f'rudder_sign must be 1 or -1, got {self.rudder_sign!r}')
        if self.stamp_source not in ('header', 'log'):
            err.append(f"stamp_source must be 'header' or 'log', got {self.stamp_source!r}")
        if self.rudder_mode not in ('hold', 'interp'):
            err.append(f"rudder_mode must be 'hold' or 'interp', got {self.rudder_mode!r}")
        if self.gps_covariance not in ('message', 'fixed'):
            err.append(f"gps_covariance must be 'message' or 'fixed', got {self.gps_covariance!r}")
        for name in ('output_lag_s', 'max_wait_s', 'startup_s'):
            v = float(getattr(self, name))
            lo, hi = SETTING_RANGES[name]
            if not (math.isfinite(v) and lo <= v <= hi):
                err.append(
                    f'{name} must be between {lo:g} and {hi:g} s, got {getattr(self, name)!r}'
                )
        positive = (
            'rate_hz',
            'max_stamp_skew_s',
            'gps_sigma_m',
            'accel_noise',
            'accel_bias_walk',
            'accel_bias_sigma',
            'no_accel_noise',
            'gyro_bias_sigma_deg_s',
            'max_speed_mps',
            'max_gps_gap_s',
            'max_imu_gap_s',
            'max_rudder_age_s',
            'gps_velocity_sigma',
        )
        for name in positive:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                err.append(f'{name} must be a positive number, got {getattr(self, name)!r}')
        for name in (
            'imu_yaw_offset_deg',
            'gps_latency_s',
            'jump_tolerance_m',
            'gps_antenna_x_m',
            'gps_antenna_y_m',
        ):
            if not math.isfinite(float(getattr(self, name))):
                err.append(f'{name} must be finite, got {getattr(self, name)!r}')
        if self.rate_hz > 1000:
            err.append(f'rate_hz must be at most 1000, got {self.rate_hz}')
        if err:
            raise BagReadError('invalid extraction settings: ' + '; '.join(err))
        return self

    @classmethod
    def names(cls) -> List[str]:
        return [f.name for f in fields(cls)]


SETTING_HELP = {
    'gps_topic': 'GPS topic (sensor_msgs/NavSatFix)',
    'imu_topic': 'IMU topic (sensor_msgs/Imu: orientation of the FLU body in ENU, REP 145)',
    'rudder_topic': 'rudder indicator topic (std_msgs/Float64, or sensor_msgs/JointState when '
    'stamped)',
    'rudder_joint': 'name of the rudder joint in a JointState rudder topic',
    'rudder_unit': "unit of the rudder value in the bag: 'rad' or 'deg'",
    'rudder_sign': 'sign of the rudder value: +1 if positive turns the ship to starboard, -1 if '
    'to port',
    'imu_yaw_offset_deg': 'IMU mounting yaw: angle of the IMU x axis from the bow, '
    'counter-clockwise (deg)',
    'rate_hz': 'identification rate: the output grid (Hz)',
    'stamp_source': "time of each message: 'header' (its stamp; Float64 has none and uses the log "
    "time) "
    "or 'log' (the bag's receive time)",
    'gps_latency_s': 'subtracted from GPS times (use when the fixes are stamped on reception)',
    'max_stamp_skew_s': 'a header stamp farther than this from the message\'s log time is '
    'rejected (a broken '
    'or unsynchronised clock: use stamp_source log for such bags) (s)',
    'gps_sigma_m': 'horizontal GPS noise, 1 sigma (m), for the Kalman filter',
    'accel_noise': 'accelerometer white noise density (m/s^2/sqrt(Hz)) for the Kalman filter',
    'accel_bias_walk': 'random walk of the accelerometer bias (m/s^2/sqrt(s))',
    'accel_bias_sigma': 'initial uncertainty (1 sigma) of the horizontal accelerometer bias, '
    'levelling '
    'error included (m/s^2)',
    'estimate_gyro_bias': 'remove the gyro bias, estimated from the heading (offline: its mean; '
    'live: a bias filter)',
    'gyro_bias_sigma_deg_s': 'live (causal) estimate: prior uncertainty (1 sigma) of the gyro '
    'bias, its turn-on bias (deg/s); the bias is then estimated from the heading',
    'use_accel': "aid the velocity filter with the IMU's accelerations (when the IMU provides "
    "them)",
    'no_accel_noise': 'without accelerations: random-walk density of body u, v (m/s^2/sqrt(Hz))',
    'max_speed_mps': 'a fix implying a higher speed from the last good one is an impossible jump '
    '(m/s)',
    'jump_tolerance_m': 'allowance added to the jump test for GPS noise (m)',
    'max_gps_gap_s': 'grid points inside a longer gap between good fixes are dropped (s)',
    'max_imu_gap_s': 'grid points inside a longer gap between IMU samples are dropped (s)',
    'max_rudder_age_s': 'grid points whose last rudder reading is older are dropped (s)',
    'rudder_mode': "rudder on the grid: 'hold' (last reading) or 'interp' (linear between "
    "readings; "
    "offline only, the live estimate holds)",
    'gps_antenna_x_m': 'GPS antenna position relative to the IMU (the body origin), forward (m, '
    'body FLU)',
    'gps_antenna_y_m': 'GPS antenna position relative to the IMU (the body origin), to port (m, '
    'body FLU)',
    'gps_covariance': "GPS noise of each fix: 'message' (its position_covariance when the type is "
    "not "
    "UNKNOWN, else gps_sigma_m) or 'fixed' (gps_sigma_m)",
    'output_lag_s': 'live (causal) estimate: the state at t is published once the sensors have '
    'reported '
    'up to t + this lag, and uses them (fixed-lag smoother; 0 = forward filter only) (s)',
    'max_wait_s': 'live (causal) estimate: a GPS or rudder stream that has not reported past a '
    'grid time '
    'is waited for at most this long, on the IMU\'s clock (s)',
    'startup_s': 'live (causal) estimate: the states of the first this many seconds after the '
    'filter starts (the first fix; again after a restart) are not published, counted: its '
    'velocity and accelerometer bias are still converging from their priors (0 = publish from '
    'the start) (s)',
    'gps_velocity_topic': "live (causal) estimate: the GPS receiver's own velocity (Doppler), "
    'ENU, geometry_msgs/TwistWithCovarianceStamped (ublox_gps fix_velocity) or TwistStamped '
    "(nmea_navsat_driver vel), type taken from the topic; '' = not used",
    'gps_velocity_sigma': 'noise of the GPS velocity per axis, 1 sigma (m/s), when the message '
    "has no usable covariance (TwistStamped, or gps_covariance 'fixed')",
}
SETTING_CHOICES = {
    'rudder_unit': ('rad', 'deg'),
    'rudder_sign': (1.0, -1.0),
    'stamp_source': ('header', 'log'),
    'rudder_mode': ('hold', 'interp'),
    'gps_covariance': ('message', 'fixed'),
}
SETTING_RANGES = {
    'rate_hz': (0.1, 1000.0),
    'gps_sigma_m': (0.001, 1000.0),
    'accel_noise': (1e-6, 100.0),
    'accel_bias_walk': (1e-9, 10.0),
    'accel_bias_sigma': (1e-6, 10.0),
    'no_accel_noise': (1e-6, 100.0),
    'gyro_bias_sigma_deg_s': (1e-6, 100.0),
    'max_speed_mps': (0.1, 1000.0),
    'jump_tolerance_m': (0.0, 1e6),
    'max_gps_gap_s': (0.01, 3600.0),
    'max_imu_gap_s': (0.001, 3600.0),
    'max_rudder_age_s': (0.001, 3600.0),
    'imu_yaw_offset_deg': (-360.0, 360.0),
    'gps_latency_s': (-10.0, 10.0),
    'max_stamp_skew_s': (0.001, 1.0e9),
    'gps_antenna_x_m': (-1000.0, 1000.0),
    'gps_antenna_y_m': (-1000.0, 1000.0),
    'output_lag_s': (0.0, 10.0),
    'max_wait_s': (0.0, 10.0),
    'startup_s': (0.0, 600.0),
    'gps_velocity_sigma': (0.001, 100.0),
}


# --------------------------------------------------------------------------- readers


@dataclass
class BagMessage:
    """One message: topic, type, bag (log) time in ns, and the deserialized message object."""

    topic: str
    msgtype: str
    log_ns: int
    msg: object


def _describe(exc: BaseException) -> str:
    """
    Describe a library exception for an error line.

    The line gives its class and message, on one line, at most 400 characters.
    """
    text = one_line(exc, 400) or exc.__class__.__name__
    return f'{exc.__class__.__name__}: {text}' if exc.__class__.__name__ not in text else text


# What the libraries raise on damaged input (rosbags, mcap, sqlite3, struct, zstd/lz4, yaml).
def _corrupt_errors():
    errs = [
        struct.error,
        EOFError,
        OSError,
        ValueError,
        KeyError,
        IndexError,
        TypeError,
        AssertionError,
        sqlite3.Error,
        UnicodeDecodeError,
        RuntimeError,
        AttributeError,
        OverflowError,
        MemoryError,
        NotImplementedError,
        LookupError,
        ArithmeticError,
    ]
    for mod, name in (
        ('backports.zstd', 'ZstdError'),
        ('compression.zstd', 'ZstdError'),
        ('zstandard', 'ZstdError'),
        ('lz4.frame', 'LZ4FrameError'),
    ):
        try:
            errs.append(getattr(__import__(mod, fromlist=[name]), name))
        except (ImportError, AttributeError):
            pass
    try:
        from mcap.exceptions import McapError

        errs.append(McapError)
    except ImportError:  # pragma: no cover
        pass
    try:
        from rosbags.highlevel import AnyReaderError
        from rosbags.rosbag1 import ReaderError as R1
        from rosbags.rosbag2 import ReaderError as R2
        from rosbags.serde import SerdeError
        from rosbags.typesys import TypesysError

        errs += [AnyReaderError, R1, R2, SerdeError, TypesysError]
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


CORRUPT_ERRORS = _corrupt_errors()


class BagReader:
    """
    Define the common interface of the two readers.

    Use as a context manager (``with open_bag(p) as bag``).
    """

    path: str
    kind: str

    def __enter__(self) -> 'BagReader':
        self.open()
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def topics(self) -> Dict[str, str]:
        """``{topic: msgtype}`` (msgtype in ``pkg/msg/Name`` form)."""
        raise NotImplementedError

    def iter_messages(self, topics: Sequence[str]) -> Iterator[BagMessage]:
        """Messages of ``topics`` in log-time order."""
        raise NotImplementedError

    def require(self, topic: str, allowed: Sequence[str], role: str) -> str:
        """
        Return the type of ``topic``.

        Raises BagReadError if it is absent or of another type than ``allowed``.
        """
        have = self.topics()
        if topic not in have:
            listing = (
                ', '.join(f'{t} ({m})' for t, m in sorted(have.items())) or 'no topics at all'
            )
            raise BagReadError(
                f'{self.path}: required {role} topic {topic!r} ({" or ".join(allowed)}) '
                f'not found; the bag has {listing}'
            )
        if have[topic] not in allowed:
            raise BagReadError(
                f'{self.path}: topic {topic!r} has type {have[topic]}, expected '
                f'{" or ".join(allowed)} for the {role}'
            )
        return have[topic]


class RosbagsReader(BagReader):
    """rosbag2 directories (mcap, sqlite3) and ROS 1 ``.bag`` files through rosbags' AnyReader."""

    def __init__(self, path: str):
        self.path = path
        self.kind = 'ros1' if path.endswith('.bag') and os.path.isfile(path) else 'rosbag2'
        self._reader = None

    def open(self) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        if os.path.isdir(self.path):
            for f in sorted(os.listdir(self.path)):
                if f.endswith('.db3'):
                    _check_sqlite(self.path, os.path.join(self.path, f))
        try:
            self._reader = AnyReader(
                [Path(self.path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)
            )
            self._reader.open()
        except FileNotFoundError as exc:
            self._reader = None
            raise BagReadError(f'{self.path}: not a readable bag: {_describe(exc)}') from None
        except CORRUPT_ERRORS as exc:
            self._reader = None
            raise BagReadError(
                f'{self.path}: truncated or corrupt bag, cannot open it ' f'({_describe(exc)})'
            ) from None

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except CORRUPT_ERRORS:
                pass
            self._reader = None

    def topics(self) -> Dict[str, str]:
        out = {}
        for conn in self._reader.connections:
            out.setdefault(conn.topic, conn.msgtype)
        return out

    def iter_messages(self, topics: Sequence[str]) -> Iterator[BagMessage]:
        conns = [c for c in self._reader.connections if c.topic in set(topics)]
        if not conns:
            return
        topic = '?'
        expected = Counter()
        for c in conns:
            expected[c.topic] += int(c.msgcount)
        seen = Counter()
        it = self._reader.messages(connections=conns)
        while True:
            try:
                conn, ts, raw = next(it)
            except StopIteration:
                _check_counts(self.path, expected, seen)
                return
            except CORRUPT_ERRORS as exc:
                raise BagReadError(
                    f'{self.path}: truncated or corrupt bag: reading messages failed '
                    f'{_where(topic)} ({_describe(exc)})'
                ) from None
            topic = conn.topic
            seen[topic] += 1
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except CORRUPT_ERRORS as exc:
                raise BagReadError(
                    f'{self.path}: corrupt message on topic {conn.topic!r} at log time '
                    f'{ts * 1e-9:.3f} s: cannot deserialize {conn.msgtype} '
                    f'({_describe(exc)})'
                ) from None
            yield BagMessage(conn.topic, conn.msgtype, int(ts), msg)


class McapFileReader(BagReader):
    """
    A bare ``.mcap`` file (no metadata.yaml) through the ``mcap`` library's reader.

    Schemas carried by the file (encodings ``ros2msg`` and ``ros2idl``) are registered in a fresh
    rosbags type store; channels without a schema fall back to the Jazzy types.
    """

    def __init__(self, path: str):
        self.path = path
        self.kind = 'mcap'
        self._f = None
        self._channels: Dict[int, tuple] = {}  # channel id -> (topic, msgtype)
        self._typestore = None

    def open(self) -> None:
        from mcap.reader import make_reader
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

        try:
            self._f = open(self.path, 'rb')
        except OSError as exc:
            raise BagReadError(f'{self.path}: cannot open: {exc.strerror or exc}') from None
        try:
            reader = make_reader(self._f, validate_crcs=True)
            reader.get_header()  # checks the magic
            summary = reader.get_summary()
            if summary is None:
                raise BagReadError(
                    f'{self.path}: truncated or corrupt MCAP file: no summary section '
                    f'(footer missing), the recording did not finish'
                )
            jazzy = get_typestore(Stores.ROS2_JAZZY)
            typs = {}
            for ch in summary.channels.values():
                schema = summary.schemas.get(ch.schema_id)
                if ch.message_encoding != 'cdr':
                    continue
                name = schema.name if schema is not None else ''
                msgtype = _normalize_msgtype(name)
                self._channels[ch.id] = (ch.topic, msgtype)
                if schema is None or not schema.data:
                    if msgtype in jazzy.types:
                        typs.update({msgtype: jazzy.fielddefs[msgtype]})
                    continue
                text = schema.data.decode('utf-8')
                if schema.encoding == 'ros2msg':
                    typs.update(get_types_from_msg(text, msgtype))
                elif schema.encoding == 'ros2idl':
                    typs.update(get_types_from_idl(text))
            store = get_typestore(Stores.EMPTY)
            store.register(typs)
            self._typestore = store
            self._reader = reader
            self._summary = summary
        except BagReadError:
            self.close()
            raise
        except CORRUPT_ERRORS as exc:
            self.close()
            raise BagReadError(
                f'{self.path}: truncated or corrupt MCAP file ({_describe(exc)})'
            ) from None

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def topics(self) -> Dict[str, str]:
        out = {}
        for topic, msgtype in self._channels.values():
            out.setdefault(topic, msgtype)
        return out

    def iter_messages(self, topics: Sequence[str]) -> Iterator[BagMessage]:
        wanted = set(topics)
        it = self._reader.iter_messages(topics=list(wanted), log_time_order=True)
        topic = '?'
        expected = Counter()
        stats = self._summary.statistics
        if stats is not None:
            for cid, n in stats.channel_message_counts.items():
                if cid in self._channels and self._channels[cid][0] in wanted:
                    expected[self._channels[cid][0]] += int(n)
        seen = Counter()
        while True:
            try:
                schema, channel, message = next(it)
            except StopIteration:
                if stats is not None:
                    _check_counts(self.path, expected, seen)
                return
            except CORRUPT_ERRORS as exc:
                raise BagReadError(
                    f'{self.path}: truncated or corrupt MCAP file: reading messages failed '
                    f'{_where(topic)} ({_describe(exc)})'
                ) from None
            if channel.id not in self._channels:
                continue
            topic, msgtype = self._channels[channel.id]
            seen[topic] += 1
            try:
                msg = self._typestore.deserialize_cdr(message.data, msgtype)
            except CORRUPT_ERRORS as exc:
                raise BagReadError(
                    f'{self.path}: corrupt message on topic {topic!r} at log time '
                    f'{message.log_time * 1e-9:.3f} s: cannot deserialize {msgtype} '
                    f'({_describe(exc)})'
                ) from None
            yield BagMessage(topic, msgtype, int(message.log_time), msg)


def _check_sqlite(bag: str, db: str) -> None:
    """
    Detect a truncated or damaged rosbag2 sqlite3 file.

    The checks are its header's page count against its size, and SQLite's own
    ``PRAGMA quick_check`` (read-only).
    """
    try:
        size = os.path.getsize(db)
        with open(db, 'rb') as f:
            head = f.read(100)
    except OSError as exc:
        raise BagReadError(
            f'{bag}: cannot read {os.path.basename(db)}: {exc.strerror or exc}'
        ) from None
    if len(head) < 100 or not head.startswith(b'SQLite format 3\x00'):
        raise BagReadError(
            f'{bag}: truncated or corrupt bag: {os.path.basename(db)} is not an SQLite database'
        )
    page = int.from_bytes(head[16:18], 'big')
    page = 65536 if page == 1 else page
    pages = int.from_bytes(head[28:32], 'big')
    if pages and size < page * pages:
        raise BagReadError(
            f'{bag}: truncated bag: {os.path.basename(db)} has {size} bytes, its header '
            f'says {page * pages} ({pages} pages of {page})'
        )
    try:
        con = sqlite3.connect(f'file:{db}?mode=ro', uri=True)
        try:
            rows = con.execute('PRAGMA quick_check').fetchall()
        finally:
            con.close()
    except sqlite3.Error as exc:
        raise BagReadError(
            f'{bag}: truncated or corrupt bag: {os.path.basename(db)}: {exc}'
        ) from None
    if rows != [('ok',)]:
        raise BagReadError(
            f'{bag}: corrupt bag: {os.path.basename(db)} fails SQLite quick_check: '
            f'{"; ".join(str(r[0]) for r in rows[:3])}'
        )


def _where(topic: str) -> str:
    return 'at the first message' if topic == '?' else f'after a message on {topic!r}'


def _check_counts(path, expected: Counter, seen: Counter) -> None:
    short = {t: (n, seen[t]) for t, n in expected.items() if seen[t] < n}
    if short:
        what = '; '.join(
            f'topic {t!r}: {got} of {n} messages' for t, (n, got) in sorted(short.items())
        )
        raise BagReadError(
            f'{path}: truncated or corrupt bag: its index lists more messages than could '
            f'be read ({what})'
        )


def _normalize_msgtype(name: str) -> str:
    """
    Normalise a message type name.

    ``sensor_msgs/NavSatFix`` or ``sensor_msgs/msg/NavSatFix`` -> ``sensor_msgs/msg/NavSatFix``.
    """
    parts = name.split('/')
    if len(parts) == 2:
        return f'{parts[0]}/msg/{parts[1]}'
    return name


def open_bag(path) -> BagReader:
    """
    Return a reader for ``path``, not yet open.

    Use it as ``with open_bag(path) as bag:``.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise BagReadError(f'{path}: no such bag (file or directory)')
    if os.path.isdir(path):
        if not os.path.exists(os.path.join(path, 'metadata.yaml')):
            mcaps = sorted(p for p in os.listdir(path) if p.endswith('.mcap'))
            if len(mcaps) == 1:  # a rosbag2 directory whose metadata.yaml went missing
                return McapFileReader(os.path.join(path, mcaps[0]))
            raise BagReadError(f'{path}: a directory without metadata.yaml is not a rosbag2 bag')
        return RosbagsReader(path)
    if path.endswith('.mcap'):
        return McapFileReader(path)
    if path.endswith('.bag'):
        return RosbagsReader(path)
    if path.endswith('.db3'):
        raise BagReadError(
            f'{path}: give the rosbag2 directory holding this .db3 file and its metadata.yaml'
        )
    raise BagReadError(
        f'{path}: unknown bag format (expected a rosbag2 directory, a .mcap file or a ROS 1 .bag)'
    )


# --------------------------------------------------------------------------- sensor arrays


@dataclass
class SensorLog:
    """
    The accepted samples of the three sensor streams, times in ns on the bag's timeline.

    ``gps_*``: fixes with status >= STATUS_FIX and finite fields; ``imu_yaw``: ship ENU yaw (rad,
    mounting offset removed, in (-pi, pi]); ``imu_wz``: body FLU z rate (rad/s);
    ``imu_fn, imu_fe``: horizontal specific force North/East (m/s^2, NaN if the IMU has none);
    ``rudder``: the core's delta (rad). ``rejected`` counts what was dropped, ``'<stream>:
    <reason>'`` -> count. ``gps_index`` is the message index of each accepted fix in the bag's GPS
    stream.
    """

    path: str
    settings: ExtractSettings
    gps_t: np.ndarray
    gps_lat: np.ndarray
    gps_lon: np.ndarray
    gps_alt: np.ndarray
    imu_t: np.ndarray
    imu_yaw: np.ndarray
    imu_wz: np.ndarray
    imu_fn: np.ndarray
    imu_fe: np.ndarray
    rudder_t: np.ndarray
    rudder: np.ndarray
    rejected: Counter = field(default_factory=Counter)
    counts: Counter = field(default_factory=Counter)
    start_ns: int = 0
    end_ns: int = 0
    gps_var: Optional[np.ndarray] = (
        None  # horizontal variance of each fix (m^2); None: gps_sigma_m
    )
    # the receiver's velocity (gps_velocity_topic; None when not used): stamps, NED m/s, the
    # variances of its North and East components (m^2/s^2)
    vel_t: Optional[np.ndarray] = None
    vel_n: Optional[np.ndarray] = None
    vel_e: Optional[np.ndarray] = None
    vel_var_n: Optional[np.ndarray] = None
    vel_var_e: Optional[np.ndarray] = None


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _finite(*vals) -> bool:
    return all(math.isfinite(float(v)) for v in vals)


def enu_to_ned(east: float, north: float):
    """
    Return (North, East) of an ENU horizontal vector (East, North) (REP 103 -> the core's NED).

    The one ENU -> NED swap of the sensor samples (the IMU's specific force, the GPS velocity).
    """
    return north, east


MAX_VEL_VAR = 1.0e4  # (m/s)^2: a larger velocity variance is no information (sigma 100 m/s)


class SensorDecoder:
    """
    Turns one message at a time into an accepted sample or a counted rejection.

    Shared by :func:`read_sensors` (whole bag) and the player node (message by message), so the two
    accept exactly the same messages.
    """

    def __init__(self, settings: ExtractSettings):
        self.s = settings
        self.rejected: Counter = Counter()
        self.counts: Counter = Counter()
        self._last = {'gps': -1, 'imu': -1, 'rudder': -1, 'gps_velocity': -1}
        self._unit = math.pi / 180.0 if settings.rudder_unit == 'deg' else 1.0
        self._offset = math.radians(settings.imu_yaw_offset_deg)
        self._latency_ns = int(round(settings.gps_latency_s * 1e9))
        self._skew_ns = int(round(settings.max_stamp_skew_s * 1e9))

    def _time(self, stream: str, msg, log_ns: int) -> Optional[int]:
        if self.s.stamp_source == 'header' and hasattr(msg, 'header'):
            t = _stamp_ns(msg.header)
            if t <= 0:
                self.rejected[f'{stream}: zero stamp'] += 1
                return None
            if abs(t - log_ns) > self._skew_ns:
                self.rejected[
                    f'{stream}: stamp more than {self.s.max_stamp_skew_s:g} s from the log time'
                ] += 1
                return None
        else:
            t = log_ns
        if stream == 'gps':
            t -= self._latency_ns
        if t <= self._last[stream]:
            self.rejected[f'{stream}: stamp not increasing'] += 1
            return None
        return t

    def gps(self, msg, log_ns: int):
        """(t_ns, lat, lon, alt) or None."""
        self.counts['gps'] += 1
        if int(msg.status.status) <= NAVSAT_STATUS_NO_FIX:
            self.rejected['gps: NO_FIX'] += 1
            return None
        if not _finite(msg.latitude, msg.longitude):
            self.rejected['gps: NaN/Inf latitude or longitude'] += 1
            return None
        if not (-90.0 <= msg.latitude <= 90.0 and -180.0 <= msg.longitude <= 180.0):
            self.rejected['gps: latitude/longitude out of range'] += 1
            return None
        t = self._time('gps', msg, log_ns)
        if t is None:
            return None
        self._last['gps'] = t
        alt = float(msg.altitude) if math.isfinite(float(msg.altitude)) else 0.0
        return t, float(msg.latitude), float(msg.longitude), alt

    def gps_variance(self, msg) -> float:
        """
        Return the horizontal variance (m^2) of an accepted fix.

        That is its covariance (mean of the East and North diagonal terms) when
        ``gps_covariance`` is 'message' and the type is not UNKNOWN, else ``gps_sigma_m`` squared.
        """
        fixed = float(self.s.gps_sigma_m) ** 2
        if self.s.gps_covariance != 'message':
            return fixed
        kind = int(getattr(msg, 'position_covariance_type', 0) or 0)
        cov = getattr(msg, 'position_covariance', None)
        if kind <= 0 or cov is None or len(cov) < 5:
            return fixed
        var = 0.5 * (float(cov[0]) + float(cov[4]))
        if not (math.isfinite(var) and 1e-6 <= var <= 1e8):
            self.counts['gps: unusable covariance (gps_sigma_m used)'] += 1
            return fixed
        return var

    def imu(self, msg, log_ns: int):
        """
        (t_ns, ship ENU yaw rad, FLU z rate rad/s, f_N, f_E) or None.

        ``f_N, f_E``: the horizontal specific force (m/s^2) in the world frame, North and East:
        the accelerometer vector rotated by the full orientation (any mounting), NaN when the IMU
        gives no acceleration (covariance[0] == -1 per sensor_msgs/Imu, or non-finite values).
        """
        self.counts['imu'] += 1
        q = msg.orientation
        w = msg.angular_velocity
        if not _finite(q.x, q.y, q.z, q.w, w.z):
            self.rejected['imu: NaN/Inf orientation or angular velocity'] += 1
            return None
        norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
        if abs(norm - 1.0) > 0.1:
            self.rejected['imu: orientation is not a unit quaternion'] += 1
            return None
        if abs(w.z) > 10.0:
            self.rejected['imu: angular velocity above 10 rad/s'] += 1
            return None
        t = self._time('imu', msg, log_ns)
        if t is None:
            return None
        self._last['imu'] = t
        x, y, z, ww = q.x / norm, q.y / norm, q.z / norm, q.w / norm
        yaw = math.atan2(2.0 * (ww * z + x * y), 1.0 - 2.0 * (y * y + z * z)) - self._offset
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        a = msg.linear_acceleration
        f_n = f_e = math.nan
        cov = msg.linear_acceleration_covariance
        if _finite(a.x, a.y, a.z) and max(abs(a.x), abs(a.y), abs(a.z)) > MAX_ACCEL:
            self.rejected['imu: acceleration beyond 16 g (the sample used without it)'] += 1
        elif _finite(a.x, a.y, a.z) and not (len(cov) and cov[0] == -1.0) and (a.x or a.y or a.z):
            # rotate the sensor-frame vector into ENU with the unit quaternion
            ax = (
                (1 - 2 * (y * y + z * z)) * a.x
                + 2 * (x * y - ww * z) * a.y
                + 2 * (x * z + ww * y) * a.z
            )
            ay = (
                2 * (x * y + ww * z) * a.x
                + (1 - 2 * (x * x + z * z)) * a.y
                + 2 * (y * z - ww * x) * a.z
            )
            f_n, f_e = enu_to_ned(ax, ay)
        else:
            self.counts['imu without acceleration'] += 1
        return t, yaw, float(w.z), f_n, f_e

    def gps_velocity(self, msgtype: str, msg, log_ns: int):
        """
        (t_ns, v_N, v_E, var_N, var_E) of a GPS velocity message, or None (counted by reason).

        ``msg`` is a geometry_msgs/TwistWithCovarianceStamped or TwistStamped whose linear x, y
        are the antenna's East and North velocity (m/s): ENU, as ublox_gps's ``fix_velocity``
        and nmea_navsat_driver's ``vel`` publish it, whatever the header's frame_id names (the
        GPS frame, by those drivers); linear.z and the angular part are not used. The variances
        are the message's East and North diagonal terms when it has them (TwistWithCovariance,
        ``gps_covariance`` 'message', both finite, positive and at most MAX_VEL_VAR), else
        ``gps_velocity_sigma`` squared. A speed of ``max_speed_mps`` or more is rejected.
        """
        self.counts['gps_velocity'] += 1
        cov = None
        if msgtype == TWIST_COV_STAMPED:
            lin = msg.twist.twist.linear
            cov = msg.twist.covariance
        else:
            lin = msg.twist.linear
        if not _finite(lin.x, lin.y):
            self.rejected['gps_velocity: NaN/Inf velocity'] += 1
            return None
        v_n, v_e = enu_to_ned(float(lin.x), float(lin.y))
        if math.hypot(v_n, v_e) >= self.s.max_speed_mps:
            self.rejected['gps_velocity: speed of max_speed_mps or more'] += 1
            return None
        t = self._time('gps_velocity', msg, log_ns)
        if t is None:
            return None
        self._last['gps_velocity'] = t
        fixed = float(self.s.gps_velocity_sigma) ** 2
        var_n = var_e = fixed
        if cov is not None and self.s.gps_covariance == 'message' and len(cov) >= 8:
            ve, vn = float(cov[0]), float(cov[7])
            if _finite(ve, vn) and 0.0 < ve <= MAX_VEL_VAR and 0.0 < vn <= MAX_VEL_VAR:
                var_n, var_e = enu_to_ned(ve, vn)
            else:
                self.counts['gps_velocity: unusable covariance (gps_velocity_sigma used)'] += 1
        return t, v_n, v_e, var_n, var_e

    def rudder(self, msgtype: str, msg, log_ns: int):
        """(t_ns, delta rad in the core's sign) or None."""
        self.counts['rudder'] += 1
        if msgtype == JOINTSTATE:
            try:
                i = list(msg.name).index(self.s.rudder_joint)
                value = float(msg.position[i])
            except (ValueError, IndexError):
                self.rejected[f'rudder: no position of joint {self.s.rudder_joint!r}'] += 1
                return None
        else:
            value = float(msg.data)
        if not math.isfinite(value):
            self.rejected['rudder: NaN/Inf value'] += 1
            return None
        delta = float(self.s.rudder_sign) * value * self._unit
        if abs(delta) > math.radians(90.0):
            self.rejected['rudder: angle beyond 90 deg (wrong unit?)'] += 1
            return None
        t = self._time('rudder', msg, log_ns)  # Float64 has no header: its log time
        if t is None:
            return None
        self._last['rudder'] = t
        return t, delta


def check_topics(bag: BagReader, s: ExtractSettings) -> Dict[str, str]:
    """Types of the three sensor topics, BagReadError if one is missing or of the wrong type."""
    return {
        'gps': bag.require(s.gps_topic, (NAVSATFIX,), 'GPS'),
        'imu': bag.require(s.imu_topic, (IMU,), 'IMU'),
        'rudder': bag.require(s.rudder_topic, RUDDER_TYPES, 'rudder'),
    }


def read_sensors(path, settings: Optional[ExtractSettings] = None) -> SensorLog:
    """Read and check the GPS, IMU and rudder streams of the bag at ``path``."""
    s = (settings or ExtractSettings()).validate()
    path = os.fspath(path)
    dec = SensorDecoder(s)
    gps, imu, rud = [], [], []
    start = end = None
    vel = []
    vt = s.gps_velocity_topic
    with open_bag(path) as bag:
        types = check_topics(bag, s)
        topics = [s.gps_topic, s.imu_topic, s.rudder_topic]
        if vt:
            types['gps_velocity'] = bag.require(vt, GPS_VELOCITY_TYPES, 'GPS velocity')
            topics.append(vt)
        for m in bag.iter_messages(topics):
            if vt and m.topic == vt:  # outside start/end: the same time origin without it
                out = dec.gps_velocity(types['gps_velocity'], m.msg, m.log_ns)
                if out:
                    vel.append(out)
                continue
            start = m.log_ns if start is None else start
            end = m.log_ns
            if m.topic == s.gps_topic:
                out = dec.gps(m.msg, m.log_ns)
                if out:
                    gps.append(out + (dec.gps_variance(m.msg),))
            elif m.topic == s.imu_topic:
                out = dec.imu(m.msg, m.log_ns)
                if out:
                    imu.append(out)
            else:
                out = dec.rudder(types['rudder'], m.msg, m.log_ns)
                if out:
                    rud.append(out)
    for name, arr, topic in (
        ('GPS', gps, s.gps_topic),
        ('IMU', imu, s.imu_topic),
        ('rudder', rud, s.rudder_topic),
    ):
        if len(arr) < 2:
            why = ', '.join(f'{k}: {v}' for k, v in sorted(dec.rejected.items())) or 'no messages'
            raise BagReadError(
                f'{path}: topic {topic!r} has fewer than 2 usable {name} messages '
                f'({dec.counts[name.lower()]} read; rejected: {why})'
            )
    g = np.array(gps, dtype=object)
    i = np.array(imu, dtype=object)
    r = np.array(rud, dtype=object)
    va = np.array(vel, dtype=float).reshape(-1, 5) if vt else None
    return SensorLog(
        path=path,
        settings=s,
        gps_t=g[:, 0].astype(np.int64),
        gps_lat=g[:, 1].astype(float),
        gps_lon=g[:, 2].astype(float),
        gps_alt=g[:, 3].astype(float),
        gps_var=g[:, 4].astype(float),
        imu_t=i[:, 0].astype(np.int64),
        imu_yaw=i[:, 1].astype(float),
        imu_wz=i[:, 2].astype(float),
        imu_fn=i[:, 3].astype(float),
        imu_fe=i[:, 4].astype(float),
        rudder_t=r[:, 0].astype(np.int64),
        rudder=r[:, 1].astype(float),
        rejected=dec.rejected,
        counts=dec.counts,
        start_ns=int(start or 0),
        end_ns=int(end or 0),
        vel_t=None if va is None else np.array([int(v[0]) for v in vel], dtype=np.int64),
        vel_n=None if va is None else va[:, 1],
        vel_e=None if va is None else va[:, 2],
        vel_var_n=None if va is None else va[:, 3],
        vel_var_e=None if va is None else va[:, 4],
    )
