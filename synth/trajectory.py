"""Trajectories: arc-length parametrised centrelines, speed profiles, the ego car and traffic.

A :class:`Centreline` is a planar curve z = 0 given by its curvature as a piecewise-linear
function of arc length (straights, circular arcs and clothoid transitions), integrated once on
a fine grid (``ds`` = 2 cm) and then interpolated linearly in arc length s:

    heading(s) = heading_0 + int_0^s kappa(u) du,    xy(s) = xy_0 + int_0^s (cos, sin)(heading(u)) du.

A :class:`SpeedProfile` is a sequence of phases, each blending the speed from the previous value to
a target with a smoothstep S(tau) = 3 tau^2 - 2 tau^3 (continuous acceleration); its arc length
s(t) is integrated in closed form (int S = tau^3 - tau^4 / 2).  A :class:`PathFollower` puts a
body frame on the centreline at arc length s0 + s(t): x along the tangent, y to the left, z up.
:class:`EgoTrajectory` is the follower of the ego car's rear axle (the vehicle origin), so
speed_mps is the rear-axle speed and yaw_rate = kappa(s) * v.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


def _as_times(time_s: float | np.ndarray) -> tuple[np.ndarray, bool]:
    t = np.asarray(time_s, dtype=np.float64)
    return np.atleast_1d(t), t.ndim == 0


def pose_matrices(x: np.ndarray, y: np.ndarray, heading: np.ndarray, z: float | np.ndarray = 0.0) -> np.ndarray:
    """[N,4,4] poses with origin (x, y, z), x axis at `heading` (rad, from world x towards y), z up."""
    c, s = np.cos(heading), np.sin(heading)
    T = np.zeros((len(x), 4, 4))
    T[:, 0, 0], T[:, 0, 1] = c, -s
    T[:, 1, 0], T[:, 1, 1] = s, c
    T[:, 2, 2] = 1.0
    T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = x, y, z
    return T


class Centreline:
    """Planar arc-length parametrised curve (see module docstring).

    Built from ``segments = [(length_m, kappa_start, kappa_end), ...]`` (1/m, positive = turning
    left) starting at ``start_xy`` with ``start_heading`` (rad), or from dense samples
    (:meth:`from_samples`).  Evaluation beyond the ends extrapolates along the end tangents
    (straight lines), so followers are defined for all times.
    """

    def __init__(self, start_xy: Sequence[float], start_heading: float,
                 segments: Sequence[tuple[float, float, float]], ds: float = 0.02) -> None:
        if not segments:
            raise ValueError("Centreline: at least one segment is required")
        # integrate segment by segment so that curvature jumps at segment boundaries (straight ->
        # arc) are exact rather than smeared over one step
        s_parts, x_parts, y_parts, h_parts, k_parts = [], [], [], [], []
        s0, x0, y0, h0 = 0.0, float(start_xy[0]), float(start_xy[1]), float(start_heading)
        for index, (length, k0, k1) in enumerate(segments):
            if not length > 0:
                raise ValueError(f"Centreline: segment {index} length must be > 0, got {length}")
            n = max(2, int(np.ceil(length / ds)) + 1)
            u = np.linspace(0.0, 1.0, n)
            d = np.diff(u * length)
            kappa = k0 + (k1 - k0) * u
            heading = h0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * d)])
            # the chord of each step uses the mid-step heading and the arc/chord ratio of the mean
            # curvature: exact for arcs, O(ds^3 dkappa) for clothoids
            h_mid = 0.5 * (heading[1:] + heading[:-1])
            chord = d * np.sinc(0.5 * (kappa[1:] + kappa[:-1]) * d / (2 * np.pi))
            x = x0 + np.concatenate([[0.0], np.cumsum(chord * np.cos(h_mid))])
            y = y0 + np.concatenate([[0.0], np.cumsum(chord * np.sin(h_mid))])
            first = 0 if index == 0 else 1   # drop the shared boundary sample
            s_parts.append(s0 + u[first:] * length)
            x_parts.append(x[first:])
            y_parts.append(y[first:])
            h_parts.append(heading[first:])
            k_parts.append(kappa[first:])
            s0, x0, y0, h0 = s0 + length, float(x[-1]), float(y[-1]), float(heading[-1])
        s = np.concatenate(s_parts)
        x, y = np.concatenate(x_parts), np.concatenate(y_parts)
        heading, kappa = np.concatenate(h_parts), np.concatenate(k_parts)
        # exact piecewise-linear curvature for evaluate() (the samples would smear jumps over ds)
        self._seg_start = np.concatenate([[0.0], np.cumsum([seg[0] for seg in segments])[:-1]])
        self._seg = np.array([[seg[0], seg[1], seg[2]] for seg in segments], dtype=np.float64)
        self._set(s, x, y, heading, kappa)

    @classmethod
    def from_samples(cls, s: np.ndarray, x: np.ndarray, y: np.ndarray, heading: np.ndarray,
                     kappa: np.ndarray) -> "Centreline":
        obj = cls.__new__(cls)
        obj._seg_start, obj._seg = None, None
        obj._set(np.asarray(s, float), np.asarray(x, float), np.asarray(y, float),
                 np.asarray(heading, float), np.asarray(kappa, float))
        return obj

    def _set(self, s: np.ndarray, x: np.ndarray, y: np.ndarray, heading: np.ndarray, kappa: np.ndarray) -> None:
        if not (np.all(np.diff(s) > 0) and len(s) >= 2):
            raise ValueError("Centreline: arc length must increase strictly")
        self.s, self.x, self.y, self.heading, self.kappa = s, x, y, heading, kappa

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def evaluate(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading, kappa) at arc lengths s [N]; straight extrapolation beyond the ends."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        x = np.interp(s, self.s, self.x)
        y = np.interp(s, self.s, self.y)
        heading = np.interp(s, self.s, self.heading)
        if self._seg is not None:
            i = np.clip(np.searchsorted(self._seg_start, s, side="right") - 1, 0, len(self._seg) - 1)
            length, k0, k1 = self._seg[i].T
            u = np.clip((s - self._seg_start[i]) / length, 0.0, 1.0)
            kappa = k0 + (k1 - k0) * u
        else:
            kappa = np.interp(s, self.s, self.kappa)
        before, after = s < self.s[0], s > self.s[-1]
        for mask, i in ((before, 0), (after, -1)):
            if mask.any():
                ds = s[mask] - self.s[i]
                x[mask] = self.x[i] + ds * np.cos(self.heading[i])
                y[mask] = self.y[i] + ds * np.sin(self.heading[i])
                heading[mask] = self.heading[i]
                kappa[mask] = 0.0
        return x, y, heading, kappa

    def offset(self, lateral_m: float) -> "Centreline":
        """The parallel curve at `lateral_m` to the left (negative: right), re-parametrised by its own
        arc length; heading unchanged, kappa' = kappa / (1 - d kappa).  Requires |d kappa| < 1."""
        d = float(lateral_m)
        if np.any(1.0 - d * self.kappa <= 0.05):
            raise ValueError(f"Centreline.offset: offset {d} m exceeds the radius of curvature")
        x = self.x - d * np.sin(self.heading)
        y = self.y + d * np.cos(self.heading)
        seg = np.hypot(np.diff(x), np.diff(y))
        s = np.concatenate([[0.0], np.cumsum(seg)])
        return Centreline.from_samples(s, x, y, self.heading.copy(), self.kappa / (1.0 - d * self.kappa))


@dataclass(frozen=True)
class SpeedPhase:
    """Blend the speed to `speed_mps` over `duration_s` with a smoothstep."""

    duration_s: float
    speed_mps: float


class SpeedProfile:
    """v(t) from phases; s(t) = int_0^t v in closed form; constant speed outside the phases.

    ``initial_speed_mps`` holds for t <= 0; phase i runs over [t_i, t_i + T_i] blending from the
    previous speed v_a to v_b: v = v_a + (v_b - v_a) S(tau), tau = (t - t_i) / T_i.
    """

    def __init__(self, initial_speed_mps: float, phases: Sequence[SpeedPhase]) -> None:
        if initial_speed_mps < 0 or any(p.speed_mps < 0 or p.duration_s <= 0 for p in phases):
            raise ValueError("SpeedProfile: speeds must be >= 0 and phase durations > 0")
        self.v0 = float(initial_speed_mps)
        self.phases = list(phases)
        self.t_start = np.concatenate([[0.0], np.cumsum([p.duration_s for p in phases])])
        v = [self.v0] + [p.speed_mps for p in phases]
        self.v_a = np.array(v[:-1]) if phases else np.zeros(0)
        self.v_b = np.array(v[1:]) if phases else np.zeros(0)
        lengths = [p.duration_s * (va + vb) / 2.0 for p, va, vb in zip(phases, self.v_a, self.v_b)]
        self.s_start = np.concatenate([[0.0], np.cumsum(lengths)])
        self.v_end = float(v[-1])

    @property
    def end_time_s(self) -> float:
        return float(self.t_start[-1])

    def _phase(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(self.t_start, t, side="right") - 1, 0, max(len(self.phases) - 1, 0))
        T = np.array([p.duration_s for p in self.phases])[i]
        tau = np.clip((t - self.t_start[i]) / T, 0.0, 1.0)
        return i, T, tau

    def speed(self, time_s: float | np.ndarray) -> np.ndarray:
        t, scalar = _as_times(time_s)
        if not self.phases:
            v = np.full_like(t, self.v0)
        else:
            i, _, tau = self._phase(t)
            v = self.v_a[i] + (self.v_b[i] - self.v_a[i]) * (3 * tau**2 - 2 * tau**3)
            v = np.where(t <= 0, self.v0, np.where(t >= self.end_time_s, self.v_end, v))
        return v[0] if scalar else v

    def acceleration(self, time_s: float | np.ndarray) -> np.ndarray:
        t, scalar = _as_times(time_s)
        if not self.phases:
            a = np.zeros_like(t)
        else:
            i, T, tau = self._phase(t)
            a = (self.v_b[i] - self.v_a[i]) / T * 6 * tau * (1 - tau)
            a = np.where((t <= 0) | (t >= self.end_time_s), 0.0, a)
        return a[0] if scalar else a

    def distance(self, time_s: float | np.ndarray) -> np.ndarray:
        """Arc length travelled since t = 0 (negative for t < 0)."""
        t, scalar = _as_times(time_s)
        if not self.phases:
            s = self.v0 * t
        else:
            i, T, tau = self._phase(t)
            s = self.s_start[i] + T * (self.v_a[i] * tau + (self.v_b[i] - self.v_a[i]) * (tau**3 - tau**4 / 2))
            s = np.where(t <= 0, self.v0 * t, s)
            s = np.where(t >= self.end_time_s, self.s_start[-1] + self.v_end * (t - self.end_time_s), s)
        return s[0] if scalar else s

    def time_at_distance(self, s: float) -> float:
        """Earliest time at which distance(t) >= s (bisection; distance is non-decreasing)."""
        lo, hi = -1e3, self.end_time_s + 1e3
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if self.distance(mid) >= s:
                hi = mid
            else:
                lo = mid
        return hi


class PathFollower:
    """A body frame on a centreline at arc length s0 + profile.distance(t) (x along the tangent)."""

    def __init__(self, centreline: Centreline, profile: SpeedProfile, s0: float = 0.0) -> None:
        self.centreline, self.profile, self.s0 = centreline, profile, float(s0)

    def arc_length(self, time_s: float | np.ndarray) -> np.ndarray:
        return self.s0 + self.profile.distance(time_s)

    def T_world_object(self, time_s: float | np.ndarray) -> np.ndarray:
        """[4,4] (or [N,4,4] for N times) pose of the body at time_s."""
        t, scalar = _as_times(time_s)
        x, y, heading, _ = self.centreline.evaluate(self.arc_length(t))
        T = pose_matrices(x, y, heading)
        return T[0] if scalar else T

    def speed_mps(self, time_s: float | np.ndarray) -> np.ndarray:
        return self.profile.speed(time_s)

    def yaw_rate_dps(self, time_s: float | np.ndarray) -> np.ndarray:
        """Heading rate d(heading)/dt = kappa(s(t)) v(t), degrees per second."""
        t, scalar = _as_times(time_s)
        _, _, _, kappa = self.centreline.evaluate(self.arc_length(t))
        rate = np.degrees(kappa * self.profile.speed(t))
        return rate[0] if scalar else rate


class EgoTrajectory(PathFollower):
    """The ego car: its vehicle origin (ground below the rear axle) follows the centreline.

    T_world_vehicle(t) [4,4] (or [N,4,4]); speed_mps(t) forward speed of the vehicle origin;
    yaw_rate_dps(t); T_world_camera(t, T_vehicle_camera) = T_world_vehicle(t) @ T_vehicle_camera.
    ``events`` names times of interest (e.g. ``stop_start_s``, ``turn_start_s``).
    """

    def __init__(self, centreline: Centreline, profile: SpeedProfile, s0: float = 0.0,
                 events: dict[str, float] | None = None) -> None:
        super().__init__(centreline, profile, s0)
        self.events = dict(events or {})

    def T_world_vehicle(self, time_s: float | np.ndarray) -> np.ndarray:
        return self.T_world_object(time_s)

    def T_world_camera(self, time_s: float | np.ndarray, T_vehicle_camera: np.ndarray) -> np.ndarray:
        return self.T_world_vehicle(time_s) @ np.asarray(T_vehicle_camera, dtype=np.float64)


class StaticPath:
    """A constant pose (parked / analytic objects that should still count as 'moving' ids)."""

    def __init__(self, T_world_object: np.ndarray) -> None:
        self.T = np.asarray(T_world_object, dtype=np.float64).reshape(4, 4)

    def T_world_object(self, time_s: float | np.ndarray) -> np.ndarray:
        t, scalar = _as_times(time_s)
        return self.T.copy() if scalar else np.repeat(self.T[None], len(t), axis=0)


class PosesPath:
    """Piecewise-linear interpolation of given poses at given times (translation linear,
    rotation about z linear in heading); used for 'given ego poses' in analytic worlds."""

    def __init__(self, times_s: np.ndarray, T_world_object: np.ndarray) -> None:
        self.times = np.asarray(times_s, dtype=np.float64)
        self.T = np.asarray(T_world_object, dtype=np.float64)
        if self.T.shape != (len(self.times), 4, 4) or not np.all(np.diff(self.times) > 0):
            raise ValueError("PosesPath: need increasing times [N] and poses [N,4,4]")

    def T_world_object(self, time_s: float | np.ndarray) -> np.ndarray:
        t, scalar = _as_times(time_s)
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 1)
        j = np.minimum(i + 1, len(self.times) - 1)
        span = np.where(j > i, self.times[j] - self.times[i], 1.0)
        w = np.clip((t - self.times[i]) / span, 0.0, 1.0)[:, None, None]
        # nearest-rotation blend is adequate for the small steps of validation sequences
        T = (1 - w) * self.T[i] + w * self.T[j]
        u, _, vt = np.linalg.svd(T[:, :3, :3])
        T[:, :3, :3] = u @ vt
        return T[0] if scalar else T


class PosesEgo:
    """An ego 'trajectory' from given vehicle poses at given times (analytic validation worlds).

    T_world_vehicle interpolates the poses (PosesPath); speed_mps and yaw_rate_dps are the
    finite differences of the given poses, piecewise constant between samples (forward speed =
    displacement projected on the vehicle x axis / dt; yaw rate = wrapped heading change / dt).
    With a single pose the ego is static (speed 0, yaw rate 0).
    """

    def __init__(self, times_s: np.ndarray, T_world_vehicle: np.ndarray) -> None:
        T = np.asarray(T_world_vehicle, dtype=np.float64)
        times = np.atleast_1d(np.asarray(times_s, dtype=np.float64))
        if T.shape == (4, 4):
            T = T[None]
        if len(times) == 1:
            times = np.array([0.0, 1.0])
            T = np.repeat(T, 2, axis=0)
        self.path = PosesPath(times, T)
        self.times = times
        dt = np.diff(times)
        d = T[1:, :3, 3] - T[:-1, :3, 3]
        self._speed = np.einsum("ni,ni->n", d, T[:-1, :3, 0]) / dt
        heading = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        dh = (np.diff(heading) + np.pi) % (2 * np.pi) - np.pi
        self._yaw = np.degrees(dh / dt)
        self.events: dict[str, float] = {}

    def _segment(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)

    def T_world_vehicle(self, time_s: float | np.ndarray) -> np.ndarray:
        return self.path.T_world_object(time_s)

    def T_world_camera(self, time_s: float | np.ndarray, T_vehicle_camera: np.ndarray) -> np.ndarray:
        return self.T_world_vehicle(time_s) @ np.asarray(T_vehicle_camera, dtype=np.float64)

    def speed_mps(self, time_s: float | np.ndarray) -> np.ndarray:
        t, scalar = _as_times(time_s)
        v = self._speed[self._segment(t)]
        return v[0] if scalar else v

    def yaw_rate_dps(self, time_s: float | np.ndarray) -> np.ndarray:
        t, scalar = _as_times(time_s)
        r = self._yaw[self._segment(t)]
        return r[0] if scalar else r
