"""The twin alongside the rig: initialised at arm time to the case and the measured state
before the knock, advanced in lock-step with the acquisition clock on its own thread,
fed the detected knock time; it records its prediction and the residual, each measured
signal against the twin when that sample was converted (a multiplexed ADC's scan).

It never blocks the loop: chunks are queued; if it falls behind the run goes on and its
lag (acquisition time minus twin time) is reported in the loop statistics.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable

import numpy as np

from analysis.compare import residual
from analysis.feature_specs import COMPARED_SIGNALS
from recordings import Recorder
from sim import Case, FastSolver, Parameters, prepare
from sim.simulation import SIGNALS, signals_from

TWIN_SIGNALS = COMPARED_SIGNALS   # predicted beside the rig: the signals the report compares
# sink(signals, first twin index, twin rate, predictions, residuals): the live view, one
# call per chunk with a row per signal (one hand-over, not one per signal)
TwinSink = Callable[[tuple[str, ...], int, float, np.ndarray, np.ndarray], None]
MAX_TWIN_RATE = 10_000.0


def at_conversion(y: np.ndarray, before: float | None, frac: float) -> np.ndarray:
    """The twin's samples ``y`` taken ``frac`` of a twin step after each tick, linear from
    the step before (``before``: the sample ahead of ``y[0]``; None: flat). Causal, as the
    next twin sample is not yet computed: off by a few mbar only where the transient
    bends within one step."""
    if not frac or not len(y):
        return y
    prev = np.empty_like(y, dtype=float)
    prev[0] = y[0] if before is None else before
    prev[1:] = y[:-1]
    return y + frac * (y - prev)


class LiveTwin:
    def __init__(self, params: Parameters, daq_rate_hz: float, recorder: Recorder,
                 knock_delay_s: float, sink: TwinSink | None = None,
                 offsets_s: dict[str, float] | None = None):
        self.params = params
        self.rate = daq_rate_hz
        self.decim = max(1, math.ceil(daq_rate_hz / MAX_TWIN_RATE - 1e-9))
        self.twin_rate = daq_rate_hz / self.decim
        self.recorder = recorder
        self.knock_delay_s = knock_delay_s
        self.sink = sink
        # each measured signal's conversion after its tick, in twin steps (the residual
        # takes the twin then); the twin's last sample of the chunk before
        self._frac = {s: (offsets_s or {}).get(s, 0.0) * self.twin_rate for s in TWIN_SIGNALS}
        self._last: dict[str, float] | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._solver: FastSolver | None = None
        self._j0 = 0                    # twin index of the solver's first sample
        self.error: BaseException | None = None
        self.acquired_index = 0         # latest DAQ sample index handed over
        self.done_index = 0             # latest DAQ sample index the twin has covered
        self.max_lag_s = 0.0
        self.knock_t_s: float | None = None
        self._thread = threading.Thread(target=self._run, name="prvbench-twin", daemon=True)
        self._h_twin = {s: recorder.add_channel(s, SIGNALS[s], self.twin_rate, "twin")
                        for s in TWIN_SIGNALS}
        self._h_res = {s: recorder.add_channel(s, SIGNALS[s], self.twin_rate, "residual")
                       for s in TWIN_SIGNALS}
        self._thread.start()

    @property
    def queue_depth(self) -> int:
        return self._q.qsize()

    @property
    def lag_s(self) -> float:
        return max(0, self.acquired_index - self.done_index) / self.rate

    # -- loop side (cheap) -----------------------------------------------------------
    def arm(self, case: Case, p1_bar: float, p2v_bar: float, index: int) -> None:
        """Start from the case with the measured p1, p2V as its set points."""
        self.acquired_index = self.done_index = index
        self._q.put(("arm", case, p1_bar, p2v_bar, index))

    def knock(self, t_line_s: float) -> None:
        """The knock line rose at t_line_s: the valve closes after the nominal delay."""
        self._q.put(("knock", t_line_s + self.knock_delay_s))

    def release(self, t_s: float, q20_m3s: float) -> None:
        self._q.put(("release", t_s, q20_m3s))

    def feed(self, first_index: int, values: dict[str, np.ndarray]) -> None:
        n = len(next(iter(values.values())))
        self.acquired_index = first_index + n
        self._q.put(("chunk", first_index, {k: v.copy() for k, v in values.items()}))

    def close(self, timeout: float = 30.0) -> None:
        self._q.put(("stop",))
        self._thread.join(timeout)

    # -- twin thread -----------------------------------------------------------------
    def _run(self) -> None:
        try:
            while True:
                item = self._q.get()
                kind = item[0]
                if kind == "stop":
                    return
                if kind == "arm":
                    self._arm(*item[1:])
                elif kind == "knock" and self._solver is not None:
                    t = item[1]
                    self.knock_t_s = t
                    self._solver.knock(max(t - self._t0, self._solver.t))
                elif kind == "release" and self._solver is not None:
                    self._solver.set_valve(item[2], max(item[1] - self._t0, self._solver.t),
                                           t_ramp=0.05)
                elif kind == "chunk":
                    self._chunk(item[1], item[2])
        except BaseException as e:  # reported to the loop, which goes safe
            self.error = e

    def _arm(self, case: Case, p1: float, p2v: float, index: int) -> None:
        c = Case(volume_cm3=case.volume_cm3, q20_lpm=case.q20_lpm, p10_bar=p1, p20_bar=p2v,
                 t1_ms=case.t1_ms)
        _, ss, p, u = prepare(c, self.params)
        self._j0 = math.ceil(index / self.decim)
        self._t0 = self._j0 / self.twin_rate
        self._p = p
        self._solver = FastSolver(p, ss.y, u, 0.0, self.twin_rate)
        self._last = None
        self.knock_t_s = None

    def _chunk(self, first: int, meas: dict[str, np.ndarray]) -> None:
        n = len(next(iter(meas.values())))
        end = first + n
        if self._solver is None:
            self.done_index = end
            return
        s = self._solver
        j_end = (end - 1) // self.decim            # last twin index inside this chunk
        k_need = j_end - self._j0
        if k_need > s.k:
            out = s.advance(k_need - s.k)
            sig = signals_from(out.y, out.aux, self._p)
            j = self._j0 + out.index              # global twin indices
            daq_idx = j * self.decim
            sel = (daq_idx >= first) & (daq_idx < end)
            names = list(TWIN_SIGNALS)
            pred = np.vstack([sig[n] for n in names])
            # one queue item per kind and chunk (see Recorder.write_blocks)
            self.recorder.write_blocks([self._h_twin[n] for n in names], int(j[0]), pred)
            last = self._last
            self._last = {n: float(sig[n][-1]) for n in names}
            if sel.all():
                res = np.vstack([residual(meas[n][daq_idx - first], at_conversion(
                    sig[n], None if last is None else last[n], self._frac[n]))
                    for n in names])
                self.recorder.write_blocks([self._h_res[n] for n in names], int(j[0]), res)
                if self.sink is not None:
                    self.sink(TWIN_SIGNALS, int(j[0]), self.twin_rate, pred, res)
        self.done_index = end
        self.max_lag_s = max(self.max_lag_s, self.lag_s)

