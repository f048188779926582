"""The one validator of vehicle data (speed and time stamps), for the readers and for ``fdn doctor``.

The metric scale comes from the displacement dx = 0.5 (v_a + v_b) |t_b - t_a| between
two frames (paper, "Solving Scale Factor Ambiguity"; computed by
:func:`fdn.geometry.pose.vehicle_displacement`), which is wrong without finite speeds
>= 0 in km/h and microsecond time stamps that go forward at a plausible rate.

Every check reports to a *sink*: :data:`STRICT` (the readers) raises a
:class:`~fdn.sources.base.FormatError` at the first error and ignores warnings; the
doctor's checker collects both (:class:`ProblemSink`). Messages name the file and the
field. The thresholds, where the readers and the doctor disagreed before they shared
this module, are the readers' for errors and the doctor's for warnings:

==========================  ==========================  ====================================
what                        error (readers' value)       warning (doctor's value)
==========================  ==========================  ====================================
speed                       not finite, or < 0 km/h     > :data:`MAX_SPEED_KMH` (250 km/h)
frame interval              not > 0; < 1 ms; > 10 s     > min(1 s, 3 x the typical interval)
change of speed             -                           > 15 m/s^2 (1.5 g)
==========================  ==========================  ====================================
"""

from __future__ import annotations

import math
import os
from typing import Any, Protocol, Sequence

import numpy as np

from fdn.geometry.pose import vehicle_displacement
from fdn.sources.base import FormatError

__all__ = [
    "MAX_ACCELERATION_MPS2",
    "MAX_FRAME_INTERVAL_US",
    "MAX_GAP",
    "MAX_SPEED_KMH",
    "MAX_TIMESTAMP_US",
    "MIN_FRAME_INTERVAL_US",
    "NEIGHBOUR_INTERVAL_S",
    "STRICT",
    "ProblemSink",
    "check_interval",
    "check_intervals",
    "check_speed",
    "check_timestamp",
    "check_vehicle_series",
    "displacement_m",
    "typical_interval_us",
    "vehicle_record",
]

#: Consecutive frames must be 1 ms to 10 s apart (1000 to 0.1 frames/s): closer
#: stamps are seconds (or milliseconds) written as microseconds, farther ones
#: nanoseconds, or frames of different recordings (errors).
MIN_FRAME_INTERVAL_US = 1_000
MAX_FRAME_INTERVAL_US = 10_000_000
#: Time stamps are microseconds (since any epoch) below 2^53 (285 years): beyond it float64, in
#: which the displacement is computed, cannot tell consecutive microseconds apart, so frames
#: 100 ms apart read as the same instant (reported as a "duplicate" before this bound).
MAX_TIMESTAMP_US = 2**53
#: Faster is a warning (km/h expected: m/h or m/s written as km/h show up here).
MAX_SPEED_KMH = 250.0
#: A frame interval over NEIGHBOUR_INTERVAL_S, or over MAX_GAP times the series' typical one, is a warning.
NEIGHBOUR_INTERVAL_S = 1.0
MAX_GAP = 3.0
#: A change of speed between two frames over this (1.5 g) is a warning.
MAX_ACCELERATION_MPS2 = 15.0


class ProblemSink(Protocol):
    """Where the checks report: ``error(message)`` and ``warning(message)`` (the message names file and field)."""

    def error(self, message: str) -> None: ...

    def warning(self, message: str) -> None: ...


class _Strict:
    """The readers' sink: the first error raises FormatError; warnings are not the readers' business."""

    def error(self, message: str) -> None:
        raise FormatError(message)

    def warning(self, message: str) -> None:
        pass


#: The readers' sink (raises at the first error).
STRICT: ProblemSink = _Strict()


def _number(data: dict, key: str, where: str, sink: ProblemSink) -> float | None:
    if key not in data:
        sink.error(f"{where}: missing field '{key}'")
        return None
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        sink.error(f"{where}: field '{key}' is not a number: {value!r}")
        return None
    try:
        number = float(value)
    except OverflowError:  # a JSON integer beyond float64 (10**400): a traceback before
        sink.error(f"{where}: field '{key}' is out of range: an integer of {len(str(abs(value)))} digits")
        return None
    if not math.isfinite(number):
        sink.error(f"{where}: field '{key}' must be a finite number, got {value!r}")
        return None
    return number


def vehicle_record(
    data: Any, where: str | os.PathLike, sink: ProblemSink = STRICT, optional: Sequence[str] = ("yaw_rate",)
) -> dict[str, float] | None:
    """A parsed vehicle_data JSON -> {"timestamp": us, "ego_speed": km/h, + ``optional`` fields present} (floats).

    Checks the object, the two required fields and the ``optional`` ones present (numbers,
    finite); the values are checked by :func:`check_speed` / :func:`check_timestamp`. None
    (after reporting to ``sink``) when a required field is unusable.
    """
    if not isinstance(data, dict):
        sink.error(f"{where}: expected a JSON object with 'timestamp' and 'ego_speed'")
        return None
    out: dict[str, float] = {}
    for key in ("timestamp", "ego_speed", *(k for k in optional if k in data)):
        value = _number(data, key, str(where), sink)
        if value is not None:
            out[key] = value
    return out if "timestamp" in out and "ego_speed" in out else None


def check_speed(kmh: float, where: str, sink: ProblemSink = STRICT, field: str = "ego_speed",
                max_kmh: float = MAX_SPEED_KMH) -> bool:  # fmt: skip
    """Error when ``kmh`` is not finite or negative, warning over ``max_kmh``; whether it is usable (finite, >= 0)."""
    if not math.isfinite(kmh):
        sink.error(f"{where}: field '{field}' is {float(kmh)!r} km/h: not a finite number")
        return False
    if kmh < 0:
        sink.error(f"{where}: field '{field}' is {kmh!r} km/h: negative (driving backwards is not supported)")
        return False
    if kmh > max_kmh:
        sink.warning(f"{where}: field '{field}': implausible speed {kmh:g} km/h (> {max_kmh:g}; km/h expected)")
    return True


def check_timestamp(t_us: float, where: str, sink: ProblemSink = STRICT) -> bool:
    """Error unless ``t_us`` is finite, >= 0 and < :data:`MAX_TIMESTAMP_US` (microseconds); whether it is usable."""
    if not math.isfinite(t_us) or t_us < 0:
        sink.error(f"{where}: field 'timestamp' is {t_us!r}: expected microseconds >= 0")
        return False
    if t_us >= MAX_TIMESTAMP_US:
        sink.error(f"{where}: field 'timestamp' is {t_us:.6g} us: out of range (microseconds must be < 2^53 = "
                   f"{MAX_TIMESTAMP_US:.4g}, 285 years; beyond it consecutive microseconds are not representable "
                   "and frames would read as the same instant)")  # fmt: skip
        return False
    return True


def displacement_m(a: dict[str, float], b: dict[str, float]) -> float:
    """dx in metres between two records {"timestamp": us, "ego_speed": km/h} (fdn.geometry.pose.vehicle_displacement)."""
    return float(vehicle_displacement(a["ego_speed"], b["ego_speed"], a["timestamp"], b["timestamp"]))


def typical_interval_us(timestamps_us: Sequence[float]) -> float | None:
    """Median of the positive differences of consecutive time stamps (us), or None."""
    dt = np.diff(np.asarray(timestamps_us, dtype=np.float64))
    positive = dt[dt > 0]
    return float(np.median(positive)) if positive.size else None


def check_interval(a: dict[str, float], b: dict[str, float], where_a: str, where_b: str, sink: ProblemSink = STRICT,
                   typical_us: float | None = None, max_gap: float = MAX_GAP,
                   neighbour_s: float = NEIGHBOUR_INTERVAL_S) -> bool:  # fmt: skip
    """Record ``b`` (file ``where_b``) after record ``a``: time goes forward by 1 ms to 10 s (errors); a
    warning past ``neighbour_s`` or ``max_gap`` times ``typical_us`` (the series' typical interval),
    and for a change of speed over 1.5 g. Whether the interval passed the error checks."""
    ta, tb = a["timestamp"], b["timestamp"]
    dt_us = tb - ta
    if dt_us == 0:
        sink.error(f"{where_b}: field 'timestamp' repeats {where_a} ({tb:.0f} us): a duplicate timestamp "
                   "(no time between the frames: dx = 0)")  # fmt: skip
        return False
    if dt_us < 0:
        sink.error(f"{where_b}: field 'timestamp' {tb:.0f} us goes backwards from {ta:.0f} us of {where_a}")
        return False
    if dt_us < MIN_FRAME_INTERVAL_US:
        median = f" (median {typical_us:g} us)" if typical_us is not None else ""
        sink.error(f"{where_b}: field 'timestamp': {dt_us:g} us between frames after {where_a}{median}: timestamps "
                   "must be microseconds, these look like seconds or milliseconds")  # fmt: skip
        return False
    dx = displacement_m(a, b)
    if dt_us > MAX_FRAME_INTERVAL_US:
        sink.error(f"{where_b}: field 'timestamp': {dt_us / 1e6:g} s between frames after {where_a} (dx = {dx:.2f} m): "
                   f"more than {MAX_FRAME_INTERVAL_US / 1e6:g} s, not a neighbouring frame (nanoseconds written as "
                   "microseconds, or frames of different recordings in one folder)")  # fmt: skip
        return False
    limit_s = neighbour_s if typical_us is None else min(neighbour_s, max_gap * typical_us * 1e-6)
    if dt_us * 1e-6 > limit_s:
        typ = "" if typical_us is None else f", typical frame interval {typical_us * 1e-3:.0f} ms"
        sink.warning(f"{where_b}: field 'timestamp': {dt_us * 1e-6:.3f} s after {where_a} (dx = {dx:.2f} m{typ}): "
                     "not a neighbouring frame?")  # fmt: skip
    accel = abs(b["ego_speed"] - a["ego_speed"]) / 3.6 / (dt_us * 1e-6)
    if accel > MAX_ACCELERATION_MPS2:
        sink.warning(f"{where_b}: field 'ego_speed' changes by {accel:.1f} m/s^2 from {where_a} (> 1.5 g)")
    return True


def check_intervals(records: Sequence[tuple[str, dict[str, float]]], sink: ProblemSink = STRICT,
                    max_gap: float = MAX_GAP, neighbour_s: float = NEIGHBOUR_INTERVAL_S) -> None:  # fmt: skip
    """Every consecutive pair of a series of (file, record), against the series' typical interval."""
    typical = typical_interval_us([r["timestamp"] for _, r in records])
    for (wa, a), (wb, b) in zip(records, records[1:]):
        check_interval(a, b, wa, wb, sink, typical, max_gap, neighbour_s)


def check_vehicle_series(
    timestamps_us: Sequence[float],
    speeds_kmh: Sequence[float],
    where: Sequence[str],
    frames: Sequence[int],
    sink: ProblemSink = STRICT,
) -> None:
    """Vehicle data of one sequence, in frame order, as the metric scale needs it.

    ``timestamps_us`` [F], ``speeds_kmh`` [F]; ``where[k]`` names the file of frame
    ``frames[k]`` (a vehicle_data JSON, an oxts line). Every speed (:func:`check_speed`),
    then every time stamp (:func:`check_timestamp`), then every interval
    (:func:`check_interval`); with :data:`STRICT`, FormatError at the first error.
    """
    t = [float(x) for x in timestamps_us]
    v = [float(x) for x in speeds_kmh]
    speeds_ok = [check_speed(v[k], where[k], sink) for k in range(len(v))]
    stamps_ok = [check_timestamp(t[k], where[k], sink) for k in range(len(t))]
    usable = [k for k in range(len(t)) if speeds_ok[k] and stamps_ok[k]]
    typical = typical_interval_us([t[k] for k in usable])
    for i, j in zip(usable, usable[1:]):
        check_interval({"timestamp": t[i], "ego_speed": v[i]}, {"timestamp": t[j], "ego_speed": v[j]},
                       f"{where[i]} (frame {frames[i]})", where[j], sink, typical)  # fmt: skip
