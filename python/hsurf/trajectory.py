"""A moving sensor's positions over time, so that each point of a mobile scan can be oriented
towards where the sensor was when it measured the point.

A mobile mapping system records its trajectory (an SBET; hsurf reads an export of it as a
point table of x, y, z and time);
its LAS files give each point's ``gps_time``. :meth:`Trajectory.positions_at` interpolates the
sensor position linearly between the two trajectory samples around each time, so that
``orient_normals(points, normals, viewpoint=trajectory, times=gps_time)`` faces every normal
towards its own sensor position. The times must use the same time base (GPS week seconds or
adjusted standard GPS time, as the LAS header's global encoding says) and the positions the
points' coordinate system; times outside the trajectory's span are refused rather than
extrapolated.
"""

from __future__ import annotations

import os

import numpy as np

from ._arrays import as_real
from .errors import InputError, PointCloudFileError

#: Attribute names taken as the sample times of a trajectory file, or as the points' times.
TIME_NAMES = ("gps_time", "time", "timestamp", "timeStamp", "t")


def point_times(attributes: dict, what: str) -> np.ndarray:
    """The (N,) float64 time of each point, from attributes as :func:`hsurf.read` returns
    them: the first of :data:`TIME_NAMES` present, in any case (LAS ``gps_time``, E57
    ``timeStamp``, a text column named time or t); InputError naming `what` otherwise."""
    lowered = {name.lower(): name for name in attributes if not name.startswith("_")}
    for name in TIME_NAMES:
        if name.lower() in lowered:
            values = np.asarray(attributes[lowered[name.lower()]])
            if values.ndim == 1 and values.dtype.kind in "iuf":
                return values.astype(np.float64)
    raise InputError(f"{what} has no time per point (an attribute named "
                     f"{', '.join(TIME_NAMES[:-1])} or {TIME_NAMES[-1]})")


class TimeSpan:
    """The first and last of the point times of `what` (a file), seen chunk by chunk; a NaN
    or infinite time is refused at once (InputError naming `what`)."""

    def __init__(self, what: str) -> None:
        self.what, self.low, self.high = what, np.inf, -np.inf

    def add(self, times: object) -> None:
        t = np.asarray(times, dtype=np.float64)
        if not np.isfinite(t).all():
            raise InputError(f"{self.what}: {int((~np.isfinite(t)).sum())} points have a NaN "
                             "or infinite gps_time, which a trajectory cannot place")
        if t.size:
            self.low, self.high = min(self.low, float(t.min())), max(self.high, float(t.max()))


class Trajectory:
    """Sensor positions at increasing times.

    Args:
        times: (M,) sample times, M >= 2, any order (sorted here), all different.
        positions: (M, 3) sensor positions in the points' coordinates.
    """

    def __init__(self, times: object, positions: object) -> None:
        t = as_real(times, "trajectory times")
        p = as_real(positions, "trajectory positions")
        if t.ndim != 1 or len(t) < 2:
            raise InputError(f"a trajectory needs at least 2 samples (times of shape (M,)), got "
                             f"shape {t.shape}")
        if p.shape != (len(t), 3):
            raise InputError(f"trajectory positions must have shape ({len(t)}, 3), got {p.shape}")
        if not (np.isfinite(t).all() and np.isfinite(p).all()):
            raise InputError("trajectory times and positions must be finite")
        order = np.argsort(t, kind="stable")
        t, p = t[order], p[order]
        repeated = np.flatnonzero(np.diff(t) == 0)
        if repeated.size:
            raise InputError(f"trajectory samples {repeated.size} times repeat a time (first: "
                             f"{float(t[repeated[0]])!r}); each time needs one position")
        self.times, self.positions = t, p

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> Trajectory:
        """A trajectory from a point-cloud file that :func:`hsurf.read` reads: its points are
        the positions, and its times the attribute named as :data:`TIME_NAMES` lists, or the
        only other column (e.g. a text table ``x y z t`` without a header)."""
        from . import io

        points, attributes = io.read(path)
        columns = [name for name in attributes
                   if not name.startswith("_") and name != "normals"]
        try:
            times = point_times(attributes, str(path))
        except InputError:
            if len(columns) != 1:
                raise PointCloudFileError(
                    f"{path}: a trajectory file needs x, y, z and a time column (named "
                    f"{', '.join(TIME_NAMES)}, or the only other column); it has "
                    f"{', '.join(columns) or 'none'}") from None
            times = np.asarray(attributes[columns[0]], dtype=np.float64)
            # Read as x y z t, a time-first file (t x y z) takes heights for times. When the
            # first column increases throughout and the last does not, either can be the
            # time (a climbing platform's heights dip now and then; a file's times can be a
            # little out of order): ambiguous, so the columns must be named.
            first = points[:, 0]
            if len(first) > 2 and np.all(np.diff(first) > 0) and not np.all(np.diff(times) > 0):
                raise PointCloudFileError(
                    f"{path}: its first column increases throughout and its last does not, so "
                    "either could be the time (x y z t, or t x y z?); without a header hsurf "
                    "would take the last. Name the columns in a header line (e.g. x,y,z,time "
                    "or time,x,y,z)") from None
        try:
            return cls(times, points)
        except InputError as exc:
            raise PointCloudFileError(f"{path}: {exc}") from None

    @property
    def span(self) -> tuple[float, float]:
        """The first and last sample times."""
        return float(self.times[0]), float(self.times[-1])

    def check_covers(self, low: float, high: float, what: str) -> None:
        """InputError unless the times `low` .. `high` of `what` lie within the span."""
        first, last = self.span
        if low < first or high > last:
            raise InputError(
                f"{what}: times {low!r} .. {high!r} reach beyond the trajectory's "
                f"{first!r} .. {last!r}; the positions would be guesses (check that both use "
                "the same time base, GPS week seconds or adjusted standard GPS time)")

    def check_span(self, span: TimeSpan) -> None:
        """InputError unless the times `span` saw lie within the trajectory's span."""
        if span.low <= span.high:
            self.check_covers(span.low, span.high, span.what)

    def check_times(self, times: np.ndarray, what: str) -> None:
        """InputError unless every one of the (N,) `times` of `what` is finite and within
        the span."""
        if not np.isfinite(times).all():
            raise InputError(f"{what}: {int((~np.isfinite(times)).sum())} point times are NaN "
                             "or infinite")
        if times.size:
            self.check_covers(float(times.min()), float(times.max()), what)

    def positions_at(self, times: object, what: str = "the points") -> np.ndarray:
        """(N, 3) float64 sensor positions at the (N,) `times`, interpolated linearly;
        errors name `what` (the file the times come from)."""
        t = as_real(times, "times")
        if t.ndim != 1:
            raise InputError(f"times must have shape (N,), got {t.shape}")
        self.check_times(t, what)
        return np.column_stack([np.interp(t, self.times, self.positions[:, axis])
                                for axis in range(3)])

    def __repr__(self) -> str:
        first, last = self.span
        return f"Trajectory({len(self.times)} samples, times {first!r} .. {last!r})"

