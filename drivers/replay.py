"""The ``replay`` backend: a recording fed back through the DAQ interface.

The recorded engineering values are turned back into volts with each channel's
calibration, so they pass the same scaling path as live data; real time or faster.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from drivers.config import RigConfig
from drivers.daq import DAQBackend
from drivers.errors import ConfigError, DaqError


class EndOfRecordingError(DaqError):
    """The replayed recording has no more samples."""


def _contiguous(path, key: str, rc, first: int | None) -> int:
    """The replay plays samples in order, one per tick: a gap in a channel (a chunk a
    recovery dropped, samples an overflow lost) or channels that start apart would be
    spliced together, the knock shifted in time against the other channels, without a
    word. Refused, naming the channel and where; returns the first sample index."""
    idx = np.asarray(rc.index)
    if not idx.size:
        raise ConfigError(f"{path}: {key} holds no samples to replay")
    start = int(idx[0]) if first is None else first
    if int(idx[0]) != start:
        raise ConfigError(f"{path}: {key} starts at sample {int(idx[0])}, the channels before "
                          f"it at {start}: a replay would play them out of step")
    jumps = np.flatnonzero(np.diff(idx) != 1)
    if jumps.size:
        j = int(jumps[0])
        a, b = int(idx[j]) + 1, int(idx[j + 1])
        what = (f"samples {a} .. {b - 1} are missing ({(b - a) / rc.rate_hz:.3g} s at "
                f"t = {a / rc.rate_hz:.3f} s)" if b > a else
                f"sample {b} comes after sample {a - 1}")
        raise ConfigError(f"{path}: {key}: {what}: a replay would splice across the gap, "
                          "the rest of the recording shifted in time; replay a whole "
                          "recording")
    return start


class ReplayBackend(DAQBackend):
    """Each sample at its recorded index: the conversion offsets it was taken with are the
    source recording's (its metadata), not this config's product's."""

    def __init__(self, config: RigConfig, recording: str | Path | None = None,
                 speed: str = "max", **_ignored):
        super().__init__(config)
        import recordings

        path = recording or config.replay_file
        if path is None:
            raise ConfigError(f"{config.origin}: daq.replay_file: the replay backend needs a "
                              "recording")
        self.recording = recordings.open(path)
        self.speed = speed
        self._volts = []
        first: int | None = None
        for ch in config.channels:
            key = f"daq/{ch.name}"
            if key not in self.recording.channels:
                raise ConfigError(f"{path}: no channel {key!r} for rig channel {ch.name}")
            rc = self.recording.channels[key]
            if rc.rate_hz != config.rate_hz:
                raise ConfigError(f"{path}: {key} was sampled at {rc.rate_hz:g} S/s, the rig "
                                  f"config says {config.rate_hz:g}")
            first = _contiguous(path, key, rc, first)
            self._volts.append(ch.calibration.to_volts(rc.values))
        self.n_samples = min(len(v) for v in self._volts)
        self._t0 = 0.0

    @classmethod
    def probe(cls, config: RigConfig):
        from drivers.devices import DeviceCheck

        r = cls(config)
        return DeviceCheck("daq: replay", True, f"{r.recording.path}: {r.n_samples} samples")

    def sample_offsets_s(self) -> dict[str, float]:
        offsets = self.recording.sample_offsets_s
        return {c.name: offsets.get(c.name, 0.0) for c in self.config.channels}

    def convert_interval_s(self) -> tuple[float, str]:
        return 0.0, f"as recorded in {Path(self.recording.path).name}"

    def _start_impl(self) -> None:
        self._t0 = time.monotonic()

    def _read_volts_impl(self, first_index: int, n: int, out: np.ndarray) -> None:
        end = first_index + n
        if end > self.n_samples:
            raise EndOfRecordingError(f"{self.recording.path}: end of recording at sample "
                                 f"{self.n_samples}")
        if self.speed == "realtime":
            wait = self._t0 + end / self.rate_hz - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        for i, v in enumerate(self._volts):
            out[i, :n] = v[first_index:end]

    def _write_line_impl(self, line: str, state: bool, hw_index: int) -> None:
        return None  # a recording cannot be actuated; writes stay in the line log
