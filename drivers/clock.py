"""One time base: the host's monotonic clock mapped onto the DAQ's sample clock.

Three clocks meet on a rig: the DAQ's sample clock (``index / rate``, the recording's
time base), the host's monotonic clock (when the loop got a chunk, when a CAN frame
arrived) and each CAN interface's own timestamp clock (epoch seconds on socketcan, an
adapter counter on PCAN/Vector/Kvaser; python-can's ``msg.timestamp`` is one of these).
Only the first two are compared: CAN frames keep their interface timestamp as data and
are placed on the sample clock through their host arrival time.

:class:`ClockMap` learns ``host = a + t_sample * (1 + b)`` from every read: after a read
that ended at sample ``k``, the host time is at least ``a + k / rate`` (the data cannot
arrive before it was sampled), so the lower envelope of ``host - k / rate`` is the
offset, and its slope over a run is the drift of the DAQ's crystal against the host.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

WINDOW_S = 1.0         # one envelope point per second of sample time


@dataclass
class ClockMap:
    rate_hz: float
    reads: int = 0
    # second -> (t, host - t) of the lowest point seen in that second
    _buckets: dict[int, tuple[float, float]] = field(default_factory=dict)
    a: float = math.nan        # host time of sample 0 (s, host monotonic clock)
    b: float = 0.0             # drift (relative): host runs 1 + b times the sample clock

    def update(self, host_s: float, next_index: int) -> None:
        """A read returned samples up to ``next_index - 1`` at host time ``host_s``."""
        t = next_index / self.rate_hz
        d = host_s - t
        k = int(t // WINDOW_S)
        if d < self._buckets.get(k, (0.0, math.inf))[1]:
            self._buckets[k] = (t, d)
            self._fit()
        self.reads += 1

    def _fit(self) -> None:
        pts = [v for _, v in sorted(self._buckets.items())]
        if len(pts) < 3:     # an offset only until three seconds are seen
            self.a, self.b = min(d for _, d in pts), 0.0
            return
        ts = [t for t, _ in pts]
        ds = [d for _, d in pts]
        n = len(ts)
        mt, md = sum(ts) / n, sum(ds) / n
        var = sum((t - mt) ** 2 for t in ts)
        slope = sum((t - mt) * (d - md) for t, d in zip(ts, ds, strict=True)) / var
        # the line through the lowest point with the fitted slope: an envelope, not a mean
        off = min(d - slope * t for t, d in zip(ts, ds, strict=True))
        self.a, self.b = off, slope

    def to_sample(self, host_s: float) -> float:
        """Sample-clock time (s since acquisition start) of a host time."""
        if math.isnan(self.a):
            return math.nan
        return (host_s - self.a) / (1.0 + self.b)

    def as_dict(self) -> dict:
        return {"host_at_sample0_s": None if math.isnan(self.a) else self.a,
                "drift_ppm": self.b * 1e6, "reads": self.reads,
                "model": "host = host_at_sample0_s + t_sample * (1 + drift_ppm * 1e-6)"}


__all__ = ["ClockMap"]
