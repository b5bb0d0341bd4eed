"""Sensor and device health checks on every chunk: how each injected fault is seen.

The table of fault kinds, what each acts on and how it is seen, is
``drivers.fault_kinds.FAULT_KINDS``; this module holds the per-chunk checks of the
transducer faults (rail, stuck, noise, drift against the gateway's redundant reading)
and of the knock's response.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.calibration import RAIL_MARGIN_V, readable_range
from drivers.config import ChannelConfig, RigConfig
from drivers.daq import Chunk

RAIL_SAMPLES = 5
STUCK_HOLD_S = 0.05
NOISE_SIGMA_V = 0.02
DRIFT_TOLERANCE_FRACTION = 0.01    # of the input range in engineering units
DRIFT_HOLD_CHUNKS = 5              # chunks in a row of disagreement before it is a fault
KNOCK_RISE_BAR = 5.0
KNOCK_WINDOW_S = 0.05


@dataclass(frozen=True)
class HealthFault:
    kind: str
    channel: str
    t_s: float
    detail: str


class ChannelHealth:
    """Stateful per-channel checks (stuck needs history across chunks).

    The array work of every channel is done at once on the chunk's (channels, samples)
    block, then each channel's few scalars are judged: per channel, the ~10 numpy calls
    on a 100-sample row cost more in call overhead than in arithmetic, on every chunk of
    every run (146 -> 66 us a chunk of the shipped rig's 5 channels x 96 samples here,
    the faults found identical over 6,000 random chunks of every kind)."""

    def __init__(self, config: RigConfig, skip: tuple[str, ...] = ("knock_line_v",)):
        self.config = config
        self.skip = set(skip)
        self._checked = [(i, ch) for i, ch in enumerate(config.channels)
                         if ch.name not in self.skip]
        self._rows = np.array([i for i, _ in self._checked], dtype=np.intp)
        self._hi = np.array([[ch.max_v - RAIL_MARGIN_V] for _, ch in self._checked])
        self._lo = np.array([[ch.min_v + RAIL_MARGIN_V] for _, ch in self._checked])
        self._stuck_since: dict[str, float | None] = {}
        self._last_v: dict[str, float] = {}
        self._railed_tail: dict[str, int] = {}   # railed samples ending the last chunk

    def check(self, chunk: Chunk) -> list[HealthFault]:
        n = chunk.n
        if n == 0 or not self._checked:
            return []
        out = []
        t = chunk.t_s
        v = chunk.volts[self._rows, :n]                        # (channels, n)
        rail = (v >= self._hi) | (v <= self._lo)
        free = ~rail
        n_rail = rail.sum(axis=1).tolist()
        any_free = free.any(axis=1).tolist()
        head = np.argmax(free, axis=1).tolist()                # first sample off the rail
        last_free = (n - 1 - np.argmax(free[:, ::-1], axis=1)).tolist()
        first_rail = np.argmax(rail, axis=1).tolist()
        d = np.diff(v, axis=1)
        constant = (d == 0).all(axis=1).tolist()
        # white noise sigma: E|d2| = sigma sqrt(6) sqrt(2/pi)
        sigma = (np.mean(np.abs(np.diff(d, axis=1)), axis=1) /
                 (np.sqrt(6.0) * np.sqrt(2 / np.pi))).tolist() if d.shape[1] > 4 else None
        first, last = v[:, 0].tolist(), v[:, -1].tolist()
        t0, t1 = float(t[0]), float(t[-1])
        for r, (_, ch) in enumerate(self._checked):
            name = ch.name
            # a run of railed samples across the chunk boundary counts as one: 3 + 3 is
            # a rail of 6, whatever the chunking
            tail = self._railed_tail.get(name, 0)
            h = head[r] if any_free[r] else n
            self._railed_tail[name] = n - 1 - last_free[r] if any_free[r] else tail + n
            if n_rail[r] >= RAIL_SAMPLES or (h and tail + h >= RAIL_SAMPLES):
                out.append(HealthFault("open_wire", name, float(t[first_rail[r]]),
                                       f"{name} at the input rail "
                                       f"({v[r, first_rail[r]]:+.2f} V): "
                                       "open wire, sensor supply lost, or a value beyond "
                                       "what the transducer and range can read"))
                continue
            stuck = constant[r] and self._last_v.get(name) == first[r]
            self._last_v[name] = last[r]
            if stuck:
                since = self._stuck_since.get(name)
                if since is None:
                    self._stuck_since[name] = since = t0
                if t1 - since >= STUCK_HOLD_S:
                    out.append(HealthFault("stuck", name, since,
                                           f"{name} frozen at {first[r]:+.4f} V for "
                                           f"{t1 - since:.3f} s"))
            else:
                self._stuck_since[name] = None
            if sigma is not None and sigma[r] > NOISE_SIGMA_V:
                out.append(HealthFault("noise_burst", name, t0,
                                       f"{name} noise {sigma[r]:.3f} V rms"))
        return out


def drift_tolerance(ch: ChannelConfig) -> float:
    """How far DAQ and CAN may disagree on a channel: a fraction of its input range in
    engineering units."""
    return drift_tolerance_of(ch.calibration.coeffs, (ch.min_v, ch.max_v))


def drift_tolerance_of(coeffs, range_v: tuple[float, float]) -> float:
    """:func:`drift_tolerance` from a calibration's coefficients (eng = sum c_i v^i) and
    input range (V), as a recording's metadata keeps them."""
    lo, hi = readable_range(coeffs, range_v, margin_v=0.0)
    return DRIFT_TOLERANCE_FRACTION * (hi - lo)


def _disagreement(chunk: Chunk, ch: ChannelConfig, ref: float, tol: float
                  ) -> HealthFault | None:
    """The chunk's last tenth on the DAQ against the gateway's ``ref``: a drift fault if
    they differ by more than ``tol``."""
    meas = float(np.mean(chunk[ch.name][-max(1, chunk.n // 10):]))
    if abs(meas - ref) <= tol:
        return None
    return HealthFault("drift", ch.name, float(chunk.t_s[-1]),
                       f"{ch.name}: DAQ {meas:.3f} vs CAN {ref:.3f} {ch.unit} "
                       f"(tolerance {tol:.3f})")


class RedundancyCheck:
    """The DAQ against the gateway's redundant reading of the same quantity, on every
    chunk: a transducer drifting off (its offset or gain) reads the interlocks' inputs
    wrong while every other check sees a healthy signal.

    Compared only where neither CAN's latency nor its age can make a difference: the
    chunk's DAQ values span less than half the tolerance (a steady signal; a knock's
    rise is skipped) and the CAN value arrived within two chunk periods; a fault after
    DRIFT_HOLD_CHUNKS such chunks in a row (a single disagreeing chunk is not one)."""

    def __init__(self, config: RigConfig):
        self.max_age_s = 2 * config.chunk_s
        self._run: dict[str, int] = {}
        # each channel with its tolerance, once: this runs on every chunk
        self._channels = {ch.name: (ch, drift_tolerance(ch)) for ch in config.channels}

    def blind_to(self, cycles_s: dict[str, float | None]) -> list[str]:
        """The redundant channels this check can never compare: their CAN message comes
        less often than a value may be old (``cycles_s``: channel -> its message's
        cycle, s), so a drifting transducer there goes unseen; said, never silent."""
        return [f"{name}: its CAN message comes every {cyc:g} s, the DAQ-vs-CAN drift check "
                f"compares values under {self.max_age_s:g} s old: {name} is never "
                "cross-checked" for name, cyc in cycles_s.items()
                if name in self._channels and cyc is not None and cyc > self.max_age_s]

    def check(self, chunk: Chunk, latest: dict[str, tuple[float, float]]) -> HealthFault | None:
        """``latest``: channel -> (the gateway's value, its age in s)."""
        for name, (value, age_s) in latest.items():
            if name not in self._channels or name not in chunk.names or chunk.n == 0 or \
                    age_s > self.max_age_s:
                continue
            ch, tol = self._channels[name]
            if float(np.ptp(chunk[name])) > tol / 2:
                continue                      # moving: CAN's latency would disagree
            fault = _disagreement(chunk, ch, value, tol)
            if fault is None:
                self._run[name] = 0
                continue
            self._run[name] = self._run.get(name, 0) + 1
            if self._run[name] >= DRIFT_HOLD_CHUNKS:
                return fault
        return None


def knock_response(t_s: np.ndarray, p2v_bar: np.ndarray, t_command_s: float,
                   baseline_bar: float | None = None) -> bool:
    """Did p2V rise by KNOCK_RISE_BAR within KNOCK_WINDOW_S of the knock command?

    The baseline is ``baseline_bar`` or the median of the 20 ms before the command."""
    after = p2v_bar[(t_s >= t_command_s) & (t_s <= t_command_s + KNOCK_WINDOW_S)]
    if baseline_bar is None:
        before = p2v_bar[(t_s < t_command_s) & (t_s >= t_command_s - 0.02)]
        if before.size == 0:
            return False
        baseline_bar = float(np.median(before))
    if after.size == 0:
        return False
    return float(after.max() - baseline_bar) >= KNOCK_RISE_BAR
