"""The real-time loop of one case: bring the rig up, wait for steady state, arm, knock,
detect it, capture, settle, release; one recording per knock.

Every chunk goes through ``_step``: read, interlocks, record, twin, live view, gateway
service, statistics. A trip, a signal, a consumer failure or any exception drives the
safe state before anything else (the DAQ's own ``close`` does it again on the way out),
and the open recording is finalised with the cause as an event.
"""

from __future__ import annotations

import contextlib
import getpass
import hashlib
import json
import math
import platform
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from analysis.conditions import (
    CONDITIONS_METADATA,
    OIL,
    OIL_U95,
    oil_implausible,
    oil_outside,
)
from bench import safe_stop
from bench.case_errors import CaseRefusedError, RunAbortedError, RunFailedError
from bench.interlocks import InterlockMonitor, InterlockTripError, Trip
from bench.live_twin import TWIN_SIGNALS, LiveTwin
from bench.plan import Plan, PlanCase
from bench.plan_on_rig import (
    FLOW,
    KNOCK_HIGH_V,
    KNOCK_LINE,
    KNOCK_THRESHOLD_V,
    reading_label,
    reading_source,
)
from bench.prompts import PromptDeclinedError, Prompter
from bench.safe_stop import PUMP_DROP_OUT_S, SafeStop
from drivers.can_gateway import CanGateway
from drivers.clock import ClockMap
from drivers.config import RigConfig
from drivers.daq import Chunk, DAQBackend, open_daq
from drivers.errors import DaqOverflowError
from drivers.health import knock_response
from prvbench.names import units_of_name
from recordings import Recorder, RecordingError
from recordings.schemas import (
    CAN_METADATA,
    CAN_PATH_METADATA,
    DBC_MEDIA_TYPE,
    END_METADATA,
    RUN_METADATA,
    TWIN_PARAMETERS_METADATA,
)
from sim import ParameterError, Parameters, load_parameters
from sim.fluid import REFERENCE_DEGC, in_oil

STATS_EVERY_S = 0.5
# at most one "can_path" event this often: the counts lost or garbled since the last
CAN_PATH_EVENT_EVERY_S = 0.5
OIL_NOTE_EVERY_S = 30.0      # a line while the bench waits for the oil's temperature
OIL_FIRST_READING_S = 1.0    # a case's first reading may take this long (GW_Aux: 10 Hz)
# a question asked while the rig is armed (--force) is declined when nobody answers
LIVE_ANSWER_TIMEOUT_S = 120.0


def end_status(error: BaseException | None) -> tuple[str, str]:
    """(status, cause) of a case, recording or run that ended with ``error`` (None: it
    completed). Status is one of analysis.verdict.END_VERDICT's keys."""
    if error is None:
        return "complete", ""
    if isinstance(error, InterlockTripError):
        t = error.trip
        return "interlock", f"interlock {t.cause} on {t.channel}: {t.message}"
    if isinstance(error, RunAbortedError | KeyboardInterrupt):
        return "aborted", str(error) or "interrupted (Ctrl-C)"
    if isinstance(error, PromptDeclinedError):
        return "aborted", f"operator abort: {error}"
    if isinstance(error, CaseRefusedError):
        return "refused", str(error)
    if isinstance(error, RunFailedError):
        return "failed", f"procedure failure: {error}"
    return "failed", f"{type(error).__name__}: {error}"


@dataclass
class KnockOutcome:
    case_id: str
    repetition: int
    recording: Path
    knock_fired_index: int
    knock_detected_s: float | None
    settled_s: float | None
    status: str = "ok"
    message: str = ""


@dataclass
class LoopStats:
    chunk_period_s: float
    proc: list[float] = field(default_factory=list)
    dropped_samples: int = 0
    twin_lag_max_s: float = 0.0

    def summary(self) -> dict:
        p = np.array(self.proc[-2000:] or [0.0])
        return {"chunk_period_s": self.chunk_period_s,
                "proc_p50_s": float(np.percentile(p, 50)),
                "proc_p99_s": float(np.percentile(p, 99)), "proc_max_s": float(p.max()),
                "utilisation_p99": float(np.percentile(p, 99)) / self.chunk_period_s,
                "dropped_samples": self.dropped_samples, "twin_lag_s": self.twin_lag_max_s}


class CaseRun(SafeStop):
    """One case of a plan on one rig session."""

    def __init__(self, rig: RigConfig, plan: Plan, pcase: PlanCase, out_dir: Path,
                 prompter: Prompter, *, stop_flag: list, params: Parameters | None = None,
                 live=None, status=None, case_no: int = 1, n_cases: int = 1,
                 gateway: bool = True, run_uid: str = "", valve: tuple[str, str] = ("", ""),
                 force: bool = False, plant: dict | None = None):
        self.rig = rig
        # the rig's state that outlives a case's DAQ session (DAQBackend.plant_state)
        self.plant = {} if plant is None else plant
        self.plan = plan
        self.pcase = pcase
        self.out_dir = out_dir
        self.prompter = prompter
        self.stop_flag = stop_flag
        self.params = params or load_parameters()
        self.live = live
        self.status = status
        self.case_no, self.n_cases = case_no, n_cases
        self.run_uid = run_uid
        self.valve = valve                 # (serial, type) of the valve under test
        self.force = force                 # fire a refused knock after the operator confirms
        self.prediction = None
        self.use_gateway = gateway and rig.can is not None
        self.daq: DAQBackend | None = None
        self.gw: CanGateway | None = None
        # the gateway's counters at the last drain, and at the drain before the open
        # recording's first (the frames after it are the recording's)
        self._can_drained: dict[str, int] = {}
        self._can_before: dict[str, int] | None = None
        self._can_seen: dict[str, int] = {}     # counters at the last can_path event
        self._line_offset_s = 0.0      # the knock line's conversion after the sample clock
        self._can_event_t = -math.inf
        self._can_names: tuple[str, ...] | None = None
        self.rec: Recorder | None = None
        self.twin: LiveTwin | None = None
        self.monitor: InterlockMonitor | None = None
        self.handles: dict = {}
        self.buf: Chunk | None = None
        self.pre = deque()
        # the oil's last reading, where it was read, its expanded uncertainty (K)
        self._oil: tuple[float | None, str, float] = (None, "none", 0.0)
        self._flow: tuple[float | None, str, float] = (None, "none", 0.0)   # likewise
        self._twin_params = self.params          # the twin's, in the oil at arm
        self.stats = LoopStats(rig.chunk_s)
        self.outcomes: list[KnockOutcome] = []
        self.warnings: list[str] = []
        self.recordings: list[Path] = []   # every file this run opened, finished or not
        self.phase = "setup"
        self._last_stats_t = 0.0
        self.safe_index: int | None = None
        # the sample the safe state acts from: the hardware's when it was written, ahead
        # of what the loop had read by the backlog (the stop's checks time from it)
        self.safe_acts_index: int | None = None
        self._safe_said = False        # the safe_state event is logged once, however often
        self.safe_state_error: str | None = None   # the outputs could not be made safe
        self.trip: Trip | None = None
        self._watch_knock = False
        self._watch_release = False
        self._k_release = 0
        self._armed = False
        self._k_fire = 0
        self._last_line: tuple[int, float] | None = None   # knock line's previous sample
        self.t_det: float | None = None
        self.clock_map: ClockMap | None = None
        self._pump_on_t: float | None = None   # pump on written (host clock)
        self._stop_checked: set[Callable] = set()   # the stop's checks run, once a case
        self.pump_stop_seen = False    # the pump's stop confirmed by its feedback
        self.relieved: str | None = None   # what the pressures read, relieved
        self._pump_feedback_wrong: str | None = None   # why its feedback is not believed
        self._faults_reported = False

    # -- lifecycle ------------------------------------------------------------------
    def run(self) -> list[KnockOutcome]:
        try:
            for text in self.pcase.prompts():
                self._confirm_stoppable(text)
            self.daq = open_daq(self.rig)
            if self.live is not None:
                self.live.new_case()        # this DAQ counts from 0 again
            self.daq.configure_case(self.pcase.case(), self.plant)
            self.clock_map = ClockMap(self.daq.rate_hz)
            # Warm the twin's compiled kernels and root finder here, not at arm time on the
            # twin thread, where the first call would hold the GIL just before the knock.
            from sim import prepare
            from sim.solvers.fast import warm_up

            warm_up()
            prepare(self.pcase.case(), self.params)
            if self.use_gateway:
                self.gw = CanGateway(self.rig.can, self.rig.origin, bus=self.daq.can_bus(),
                                     clock=self.daq.host_time, own_bus=True)
                self._can_drained = self.gw.counters.as_dict()     # nothing yet
            self.monitor = InterlockMonitor(self.rig, self.plan.interlocks, self.gw)
            with self.daq:
                if self.gw is not None:
                    self.gw.start()
                    self._can_seen = self.gw.counters.as_dict()
                self.buf = Chunk.allocate(self.rig)
                self._line_offset_s = self.daq.sample_offsets_s().get(KNOCK_LINE, 0.0)
                try:
                    self._bring_up()
                    for rep in range(1, self.pcase.repetitions + 1):
                        self._repetition(rep)
                    self._go_safe("case done")
                    # the case's last recording holds the stop, and what the pump did
                    self._confirm_stop()
                    self._report_faults(completed=True)
                    self._finish_recording()
                except BaseException as e:
                    # the pump's stop read while the DAQ still reads (closed on the way
                    # out of this block); the error goes on as it came
                    with contextlib.suppress(Exception):
                        self._go_safe(f"{type(e).__name__}: {e}")
                    self._confirm_stop(after_abort=True)
                    raise
        except BaseException as e:
            with contextlib.suppress(Exception):    # a failure is in daq.safe_state_error
                self._go_safe(f"{type(e).__name__}: {e}")
            if self.daq is not None and self.daq.safe_state_error:
                # the DAQ could not be written (a device gone): said, never claimed safe
                self.safe_state_error = (f"{self.daq.safe_state_error}: the outputs could "
                                         "not be written; the watchdog relay drops the pump "
                                         "and opens the dump when its toggling stops")
                with contextlib.suppress(RecordingError):
                    self._event("safe_state_failed", self.safe_state_error)
            with contextlib.suppress(RecordingError):    # the error raised below says it
                self._report_faults(completed=False)
            self._finish_recording(e)
            raise
        finally:
            if self.gw is not None:
                self.gw.stop()
            if self.daq is not None:
                self.plant.update(self.daq.plant_state())
        return self.outcomes

    def _go_safe(self, why: str) -> None:
        """Both paths safe, then said so: a recorder that failed (a full disk) raises
        where it failed, never here, so it cannot keep the CAN command from going out."""
        if self.daq is None:
            return
        try:
            if not self.daq.closed:   # a closed DAQ already went safe in close()
                self.daq.safe_state()
        finally:
            if self.safe_index is None:
                self.safe_index = hw = self.daq.read_index
                with contextlib.suppress(Exception):     # a device gone: what was read
                    hw = max(hw, self.daq.hardware_index())
                self.safe_acts_index = hw
            if self.gw is not None and self.gw.bus is not None:
                # The DO lines are already safe; CAN is the second path and may be down.
                with contextlib.suppress(Exception):
                    self.gw.command(knock=False, pump=False, dump=True)
            # else never "safe": said by the caller. Once: a trip goes safe, then its
            # error's handler re-asserts the outputs (logged twice, the second naming the
            # exception that carried the first's cause)
            if not self.daq.safe_state_error and not self._safe_said:
                with contextlib.suppress(RecordingError):
                    self._event("safe_state", f"outputs safe: {why}", lines=dict(
                        self.daq.line_state))
                    self._safe_said = True

    def _now(self) -> float:
        return self.daq.read_index / self.daq.rate_hz if self.daq else 0.0

    # -- one chunk ------------------------------------------------------------------
    def _step(self) -> Chunk:
        if self.stop_flag:
            raise RunAbortedError(*self.stop_flag[0])
        try:
            c = self.daq.read(self.buf)
        except DaqOverflowError as e:
            self.stats.dropped_samples += e.lost
            trip = Trip("daq_overflow", "daq", float(e.lost), self.daq.read_index, str(e),
                        self.daq.read_index)
            self._trip(trip)
        t0 = time.perf_counter()
        self.clock_map.update(self.daq.host_time(), c.first_index + c.n)
        self.daq.toggle_watchdog()
        if self.gw is not None:
            t_sync = time.perf_counter()
            self.daq.sync(lambda: self.gw.counters.frames)
            t0 += time.perf_counter() - t_sync  # the simulated world's time, not the loop's
        trip = self.monitor.check(c)
        if trip is not None:
            self._trip(trip)
        for phase, w in self.monitor.warnings:   # a noise burst: recorded, judged by analysis
            self._burst_event(phase, w)
        self.monitor.warnings.clear()
        self._record(c)
        self.pre.append((c.first_index, c.values[:, : c.n].copy()))
        n_pre = max(1, int(self.plan.windows.pre_trigger_s / self.rig.chunk_s) + 1)
        while len(self.pre) > n_pre:
            self.pre.popleft()
        if self._armed:
            self._check_knock_line_low(c)
        if self._watch_knock:
            self._detect_knock(c)
        if self._watch_release:
            self._detect_release(c)
        self._keep_last_line(c)
        if self.twin is not None:
            if self.twin.error is not None:
                raise RunFailedError(f"twin failed: {type(self.twin.error).__name__}: "
                                f"{self.twin.error}")
            self.twin.feed(c.first_index, {n: c[n] for n in TWIN_SIGNALS})
            self.stats.twin_lag_max_s = max(self.stats.twin_lag_max_s, self.twin.lag_s)
        if self.gw is not None:
            self.gw.service()
            self._watch_can_path(float(c.t_s[-1]) if c.n else 0.0)
        self._show_live(c)
        self.stats.proc.append(time.perf_counter() - t0)
        t_end = float(c.t_s[-1])
        if self.rec is not None and t_end - self._last_stats_t >= STATS_EVERY_S:
            self._last_stats_t = t_end
            s = self.stats.summary()
            s["queue_depth"] = self.rec.queue_depth
            s["twin_queue_depth"] = self.twin.queue_depth if self.twin is not None else 0
            self.rec.loop_stats(t_end, **s)
        if self.status is not None:
            self.status(self, c)
        return c

    def _watch_can_path(self, t_s: float) -> None:
        """Frames the CAN path lost or garbled, as an event (recording, live view, replay
        timeline) at most every CAN_PATH_EVENT_EVERY_S: where on the run it happened."""
        if t_s - self._can_event_t < CAN_PATH_EVENT_EVERY_S:
            return
        from analysis.can_path import trouble_text, troubles

        now = self.gw.counters.as_dict()     # one snapshot: the reader thread counts on
        more = troubles(self.gw.counters.since(self._can_seen, now))
        if not more:
            return
        self._event("can_path", f"CAN path: {trouble_text(more)} since the last report",
                    **more)
        self._can_seen, self._can_event_t = now, t_s

    def _show_live(self, c: Chunk) -> None:
        """A chunk to the live view, with the gateway's readings of the same signals."""
        if self.live is not None:
            self.live.chunk(c)
            if self.gw is not None:
                self.live.can(c, self._can_shown(c), self.gw.latest())

    def _can_shown(self, c: Chunk) -> tuple[str, ...]:
        """The DAQ signals the gateway also sends, in the chunk's order (once)."""
        if self._can_names is None:
            self._can_names = tuple(n for n in c.names if n in self.gw.mapping)
        return self._can_names

    def _check_knock_line_low(self, c: Chunk) -> None:
        """Armed, the knock has not been fired: its loop-back must read low, else an edge
        would be taken for the knock (a stuck output or miswired loop-back)."""
        if KNOCK_LINE not in c.names:
            return
        v = float(np.max(c[KNOCK_LINE]))
        if v > KNOCK_THRESHOLD_V:
            raise RunFailedError(f"the knock line {KNOCK_LINE} reads {v:.2f} V while armed, "
                                 "before the knock was fired: the knock output is stuck on "
                                 "or its loop-back is miswired (case "
                                 f"{self.pcase.id})")

    def _edge(self, c: Chunk, rising: bool, from_index: int) -> float | None:
        """Time of the knock line's edge in ``c``, interpolated to a fraction of a sample,
        searched only from ``from_index`` (the sample the hardware had reached when the
        line was written: the loop-back cannot move before the command)."""
        line = c[KNOCK_LINE]
        past = (line > KNOCK_THRESHOLD_V) if rising else (line < KNOCK_THRESHOLD_V)
        hit = past & (c.index >= from_index)
        if not hit.any():
            return None
        i = int(np.argmax(hit))
        b = float(line[i])
        if i > 0:
            a = float(line[i - 1])
        elif self._last_line is not None and self._last_line[0] == c.first_index - 1:
            a = self._last_line[1]          # the edge straddles two chunks
        else:
            a = 0.0 if rising else KNOCK_HIGH_V   # nothing before it: the edge is here
        if (a > KNOCK_THRESHOLD_V) == rising:
            raise RunFailedError(f"the knock line {KNOCK_LINE} was already "
                                 f"{'high' if rising else 'low'} when it was commanded at "
                                 f"sample {from_index}: another source drives it or the "
                                 "loop-back is miswired")
        frac = (b - KNOCK_THRESHOLD_V) / (b - a)
        # on the knock line's own conversion times (later in the scan than its index)
        return float(c.t_s[i] - frac / self.daq.rate_hz) + self._line_offset_s

    def _detect_knock(self, c: Chunk) -> None:
        """The knock line's rising edge; the twin gets it before it is fed this chunk, so
        it knocks at the right time."""
        if KNOCK_LINE not in c.names:
            return
        t_det = self._edge(c, True, self._k_fire)
        if t_det is None:
            return
        self.t_det = t_det
        self._watch_knock = False
        if self.twin is not None:
            self.twin.knock(t_det)
        if self.live is not None:
            self.live.knock(t_det)
        self._event("knock_detected", f"knock line edge at {t_det:.5f} s",
                    index=round(t_det * self.daq.rate_hz), t_knock_s=t_det)

    def _detect_release(self, c: Chunk) -> None:
        """The falling edge: the directional valve starts to reopen (the twin follows)."""
        if KNOCK_LINE not in c.names:
            self._watch_release = False
            return
        t = self._edge(c, False, self._k_release)
        if t is None:
            return
        self._watch_release = False
        if self.twin is not None:
            self.twin.release(t, self.pcase.q20_lpm / 6e4)
        self._event("released", f"knock line released at {t:.5f} s",
                    index=round(t * self.daq.rate_hz), t_release_s=t)

    def _record(self, c: Chunk) -> None:
        if self.rec is None:
            return
        try:
            self.rec.write_blocks([self.handles[n] for n in c.names], c.first_index,
                                  c.values[:, : c.n])
            self._record_can()
        except RecordingError as e:     # names the file and says "recorder failed"
            raise RunFailedError(str(e)) from None

    def _record_can(self) -> None:
        """Every CAN frame received since the last call, host arrival times onto the
        sample clock."""
        if self.gw is None:
            return
        m = self.clock_map.to_sample
        d = self.gw.drain()
        self._can_drained = d.counters
        self.rec.can_frames([(m(f.host_t_s), f.arbitration_id, f.data, f.direction,
                              f.is_extended_id, f.decoded, f.interface_t_s, f.error_frame)
                             for f in d.frames])
        self.rec.can_signals_many([(m(t), name, sig) for t, name, sig in d.decoded])

    def _trip(self, trip: Trip) -> None:
        self._go_safe(trip.message)
        self.trip = trip
        if self.rec is not None:
            self.rec.event("interlock_trip", trip.sample_index / self.daq.rate_hz, trip.message,
                           sample_index=trip.sample_index, cause=trip.cause,
                           channel=trip.channel, value=None if np.isnan(trip.value)
                           else trip.value, safe_state_index=self.safe_index)
        self._to_live("interlock_trip", trip.message, trip.sample_index)
        raise InterlockTripError(trip)

    def _event(self, kind: str, message: str = "", index: int | None = None, **data) -> None:
        if self.rec is None and self.live is None:
            return
        idx = self.daq.read_index if index is None else index
        if self.rec is not None and not self.rec.closed:
            self.rec.event(kind, idx / self.daq.rate_hz, message, sample_index=idx, **data)
        if kind != "phase":                         # phases: the status line's job
            self._to_live(kind, message, idx)

    def _to_live(self, kind: str, message: str, index: int) -> None:
        """A bench event in the live view's event log, as the replay writes it."""
        if self.live is not None:
            self.live.event(index / self.daq.rate_hz,
                            f"{kind}: {message}" if message else kind, kind)

    # -- phases ---------------------------------------------------------------------
    def _set_phase(self, phase: str) -> None:
        self.phase = phase
        self._event("phase", phase, phase=phase)

    def _bring_up(self) -> None:
        self.phase = "bring-up"
        self._check_pump_stopped_before()
        said = [f"daq.lines.{line}: the safe state energises this output; a dead process "
                "or an unplugged USB leaves it as it was (README, 'Wiring the rig safely')"
                for line in self.rig.energised_in_safe_state()]
        if self.gw is not None and self.monitor is not None:
            said += self.monitor.redundancy.blind_to(self.gw.cycle_s)
        for m in said:
            self._say_once(m)
        self.daq.write_line("dump", False)
        self.daq.write_line("pump", True)
        self._pump_on_t = self.daq.host_time()
        if self.gw is not None:
            self.gw.command(pump=True, dump=False, knock=False)

    def _check_pump_stopped_before(self) -> None:
        """Before pump on: the pump's feedback must not say running with the safe state
        written (pump off since the task started): a pump the bench does not control
        (welded contacts, another controller) is no case to start. No frame: the stop at
        the case's end is confirmed, or said unconfirmed, then."""
        gw = self.gw
        if gw is None or gw.pump_feedback_timeout_s is None:
            return
        limit = PUMP_DROP_OUT_S + gw.pump_feedback_timeout_s
        # the interlocks on (its silence trips as it would after pump on); none came in
        # the feedback's own timeout: not waited for further
        if self._pump_stop_seen(limit, self._step,
                                silent_after_s=gw.pump_feedback_timeout_s) is not False:
            return
        msg = (f"the pump runs before the bench switched it on: {gw.pump_feedback_name} "
               f"says running {limit:g} s into the case with pump off written (DO line "
               "pump, BENCH_Command PumpEnable 0): welded contactor contacts, another "
               "controller or a bridged output; no case is started on a pump the bench "
               "does not control; isolate the pump at its supply")
        self.safe_state_error = msg
        raise RunFailedError(msg)

    def _check_pump_feedback(self) -> None:
        """With the rig steady, pump on, the gateway's pump feedback must say running: a
        feedback stuck at 0 (a broken auxiliary contact) would confirm any stop. None
        came: the data timeouts trip on a silent message, and no stop is confirmed
        without one."""
        gw = self.gw
        if gw is None or gw.pump_feedback_timeout_s is None or self._pump_on_t is None:
            return
        if gw.pump_running_since(self._pump_on_t) is not False:
            return
        name = gw.pump_feedback_name
        self._pump_feedback_wrong = f"{name} said the pump stopped with the pump on"
        raise RunFailedError(
            f"the rig is steady, pump on, but {name} says the pump stopped: the "
            "feedback that confirms the pump's stop cannot be believed; check the pump "
            f"contactor's auxiliary contact and the gateway's input (case {self.pcase.id})")

    def _confirm_stop(self, after_abort: bool = False) -> None:
        """The stop confirmed on the plant (bench.safe_stop): each check in its order,
        once a case (a check that fails the case is not run again by its abort)."""
        for check in safe_stop.STOP_CHECKS:
            if check not in self._stop_checked:
                self._stop_checked.add(check)
                check(self, after_abort)

    def _keep_last_line(self, c: Chunk) -> None:
        """The knock line's last sample read (an edge across two chunks; the release and
        the stop's check read it)."""
        if KNOCK_LINE in c.names and c.n:
            self._last_line = (c.first_index + c.n - 1, float(c[KNOCK_LINE][-1]))

    def _read_after_stop(self) -> Chunk:
        """One chunk read and recorded, nothing else: the outputs are safe, and no
        interlock has anything left to act on."""
        c = self.daq.read(self.buf)
        self.daq.toggle_watchdog()     # the process is alive: every chunk read toggles it
        if self.gw is not None:        # (the relief is read on a rig without one too)
            self.daq.sync(lambda: self.gw.counters.frames)
        self._keep_last_line(c)
        with contextlib.suppress(RunFailedError):   # a failed recorder: said already
            self._record(c)
        self._show_live(c)             # the viewer sees the stop's run-down too
        return c

    @property
    def oil_temp_degc(self) -> float | None:
        """The oil's last reading while waiting for steady state (None: none yet)."""
        return self._oil[0]

    def _reading(self, c: Chunk, name: str) -> tuple[float | None, str, float]:
        """A condition's reading now (the oil's temperature, degC; the flow, l/min), where
        it was read and the reading's expanded uncertainty as the rig states it: the DAQ
        channel, else the gateway's value while it is fresh, by the gateway's own data
        timeout (the age past which the interlocks call a value stopped; None: no
        reading)."""
        src = reading_source(self.rig, name)
        if src == "daq":
            value = float(np.mean(c[name]))
            return (value, reading_label(self.rig, name, src),
                    self.rig.reading_u95(name, value, "daq"))
        if src is None or self.gw is None:
            return None, "none", 0.0
        where = reading_label(self.rig, name, src)
        value = self.gw.latest().get(name)
        if value is None or value[1] > self.gw.data_timeout_s[name]:
            return None, where, 0.0
        return float(value[0]), where, self.rig.reading_u95(name, float(value[0]), "can")

    def _wait_steady(self) -> None:
        """Until p1 and p2V hold their set points for ``hold_s``, the flow its q20 where
        the rig reads it (the technician's flow regulator setting: a knock at another
        flow is another test), and the oil is inside the plan's band. The timeout counts
        from when the oil came into band: warming the oil takes minutes (its own
        timeout), the hydraulics seconds."""
        ss, cond = self.plan.steady, self.plan.conditions
        self._set_phase("wait-steady")
        t_start = t_oil_ok = self._now()
        ok_since = None
        target = {"p1_bar": self.pcase.p10_bar, "p2v_bar": self.pcase.p20_bar}
        band = {"p1_bar": ss.band_p1_bar, "p2v_bar": ss.band_p2v_bar}
        flow_src = reading_source(self.rig, FLOW)
        read_flow = flow_src is not None
        if read_flow:       # guarded by the reading's uncertainty, as the oil's band is
            flow_u95 = self.rig.reading_u95(FLOW, self.pcase.q20_lpm, flow_src)
            target[FLOW], band[FLOW] = self.pcase.q20_lpm, ss.band_q20_lpm - flow_u95
        else:
            self._say_once(f"the flow is not checked against each case's q20: the rig "
                           f"reads no {FLOW} (a daq.channels or can.map entry)")
        oil_band = None if cond.oil_temp_degc is None else (cond.oil_temp_degc,
                                                            cond.oil_temp_band_degc)
        told = waited = None      # the last line said; the first reading out of band
        while True:
            c = self._step()
            means = {k: float(np.mean(c[k])) for k in target if k != FLOW}
            t = float(c.t_s[-1])
            if read_flow:          # NaN until a reading comes: not steady without one
                flow = self._flow = self._reading(c, FLOW)
                means[FLOW] = math.nan if flow[0] is None else flow[0]
            self._oil = self._reading(c, OIL)
            if (bad := oil_implausible(self._oil[0])) is not None:
                # the twin is set up in this reading too, condition or none: not waited on
                raise RunFailedError(f"the oil temperature reading from {self._oil[1]}: "
                                     f"{bad}; check the tank's temperature sensor (case "
                                     f"{self.pcase.id})")
            oil_why = None if oil_band is None else oil_outside(self._oil[0], oil_band,
                                                                self._oil[2])
            if oil_why is not None:
                t_oil_ok, ok_since = t, None
                if self._oil[0] is None:
                    if t - t_start < OIL_FIRST_READING_S:
                        continue       # the gateway's first frames of the case: not yet
                    # no reading (none came, or none fresh): warming is waited for, a
                    # reading that does not come is not (600 s of "waiting for the oil")
                    raise RunFailedError(
                        f"no oil temperature reading from {self._oil[1]} after "
                        f"{t - t_start:.1f} s (none came, or the last is older than its "
                        f"data timeout): the plan's oil condition cannot be shown met "
                        f"(case {self.pcase.id})")
                if waited is None:     # one event a knock, however the reading flickers
                    waited = oil_why
                    self._event("conditions_wait", oil_why, oil_temp_degc=self._oil[0])
                if told is None or t - told >= OIL_NOTE_EVERY_S:
                    self._note(f"case {self.pcase.id}: waiting for the oil ({self._oil[1]}): "
                               f"{oil_why} (pump on; {t - t_start:.0f} s of "
                               f"{cond.oil_temp_timeout_s:g} s)")
                    told = t
                if t - t_start > cond.oil_temp_timeout_s:
                    raise RunFailedError(
                        f"the oil did not come into the plan's band within "
                        f"{cond.oil_temp_timeout_s:g} s: {oil_why} (case {self.pcase.id})")
                continue
            inside = all(abs(means[k] - target[k]) <= band[k] for k in target)
            if inside:
                ok_since = float(c.t_s[0]) if ok_since is None else ok_since
                if t - ok_since >= ss.hold_s:
                    if waited is not None:
                        self._event("conditions_met", f"oil at {self._oil[0]:.1f} C, inside "
                                    f"{oil_band[0]:g} +- {oil_band[1]:g} C by more than its "
                                    f"reading's uncertainty ({self._oil[2]:g} K)",
                                    oil_temp_degc=self._oil[0])
                    self._check_pump_feedback()
                    self._event("steady", f"steady for {ss.hold_s:g} s", **means)
                    return
            else:
                ok_since = None
            if t - t_oil_ok > ss.timeout_s:
                off = {k: abs(means[k] - target[k]) / band[k] for k in target}
                off = {k: math.inf if math.isnan(v) else v for k, v in off.items()}
                # one that is out, if any; else (in, not for hold_s) the pressures as before
                outside = [k for k, v in off.items() if v > 1.0] or \
                    [k for k in off if k != FLOW]
                worst = max(outside, key=off.__getitem__)
                unit = units_of_name(worst)[0]
                said = "no reading" if math.isnan(means[worst]) else \
                    f"{means[worst]:.2f} {unit}"
                hint = "" if worst != FLOW else f" ({flow[1]}: set the flow regulator)" + (
                    f" (the band {ss.band_q20_lpm:g} l/min less the reading's U95 "
                    f"{flow_u95:g} l/min)" if flow_u95 else "")
                raise RunFailedError(
                    f"no steady state within {ss.timeout_s:g} s: {worst} = {said}, expected "
                    f"{target[worst]:g} +- {band[worst]:g} {unit}{hint} "
                    f"(case {self.pcase.id})")

    def _say_once(self, text: str) -> None:
        """A warning for the run, once however many cases and knocks say it."""
        if text not in self.warnings:
            self.warnings.append(text)

    def _open_recording(self, rep: int) -> Path:
        path = self.out_dir / f"{self.plan.name}_{self.pcase.id}_r{rep}.mcap"
        self.rec = Recorder(path, start_time_ns=time.time_ns() - int(self._now() * 1e9),
                            sample_codec=self.rig.sample_codec)
        self.recordings.append(path)
        if self.live is not None:
            self.live.begin(self.pcase.id, rep, path.stem)
        self.handles = {ch.name: self.rec.add_channel(ch.name, ch.unit, self.daq.rate_hz)
                        for ch in self.rig.channels}
        self.rec.metadata(RUN_METADATA, {
            "kind": "bench", "plan": self.plan.name, "plan_file": self.plan.origin,
            "case": asdict(self.pcase), "case_id": self.pcase.id, "repetition": rep,
            "rig": self.rig.name, "rig_file": self.rig.origin, "backend": self.rig.backend,
            "replay_file": str(self.rig.replay_file) if self.rig.replay_file else None,
            "rate_hz": self.daq.rate_hz, "chunk_s": self.rig.chunk_s,
            "product": self.rig.product,
            "windows": asdict(self.plan.windows), "steady_state": asdict(self.plan.steady),
            "conditions": asdict(self.plan.conditions),
            "interlocks": asdict(self.plan.interlocks), "tolerances": self.plan.tolerances,
            "operator": getpass.getuser(), "host": platform.node(),
            "run_uid": self.run_uid,
            "valve": {"serial": self.valve[0], "type": self.valve[1]},
            "planned_knocks": self.plan.knocks(),
            "planned_cases": {c.id: c.repetitions for c in self.plan.cases},
            "knock_delay_s": self.rig.knock_delay_s,
            "calibrations": {ch.name: {"kind": ch.calibration.kind,
                                       "coeffs": list(ch.calibration.coeffs),
                                       "serial": ch.calibration.serial,
                                       "date": ch.calibration.date,
                                       "due": ch.calibration.due, "unit": ch.unit,
                                       "physical_channel": ch.physical_channel,
                                       "range_v": [ch.min_v, ch.max_v],
                                       "terminal": ch.terminal}
                             for ch in self.rig.channels},
            "transducers": self.rig.datasheets()["transducers"],
            # each channel's conversion after the sample clock (a multiplexed ADC's scan)
            "sample_offsets_s": self.daq.sample_offsets_s(),
            "sample_offsets_source": self.daq.convert_interval_s()[1],
        })
        self.rec.metadata(TWIN_PARAMETERS_METADATA, {
            "origin": self.params.origin, "parameters": self.params.to_table()})
        if self.gw is not None:
            self._record_can_database()
        for text, answer in self.prompter.log:
            self._event("operator_prompt", text)
            self._event("operator_answer", answer, prompt=text)
        if self.monitor is not None:        # a burst going on as this recording opens
            for w in self.monitor.bursts_now():
                self._burst_event("start", w)
        return path

    def _record_can_database(self) -> None:
        """The DBC the gateway decodes with, kept whole in the recording (the bytes it
        parsed, not the file as it may read later) with the bus and the channel map: the
        raw frames decode, and the CAN signals have units, without the rig folder."""
        cfg = self.rig.can
        name = Path(cfg.dbc).name
        self.rec.attachment(name, DBC_MEDIA_TYPE, self.gw.dbc_bytes)
        self.rec.metadata(CAN_METADATA, {
            "dbc_file": str(cfg.dbc), "dbc_attachment": name,
            "dbc_sha256": hashlib.sha256(self.gw.dbc_bytes).hexdigest(),
            "interface": cfg.interface, "channel": str(cfg.channel), "bitrate": cfg.bitrate,
            "map": dict(cfg.map), "heartbeat_timeout_s": cfg.heartbeat_timeout_s})
        self._can_before = self._can_drained    # the frames since are this recording's

    def _burst_event(self, phase: str, w) -> None:
        """A noise burst's start or end as the event the analysis reads
        (analysis.knock.noise_bursts)."""
        self._event("sensor_warning", w.detail, round(w.t_s * self.daq.rate_hz),
                    channel=w.channel, fault=w.kind, phase=phase)

    def _finish_recording(self, error: BaseException | None = None) -> None:
        if self.twin is not None:
            self.twin.close()
            self.twin = None
        if self.rec is None:
            return
        try:
            # the frames that came after the last chunk was recorded: among them the one
            # a gateway interlock tripped on (its heartbeat), checked after the drain
            self._record_can()
            status, cause = end_status(error)
            if status in ("aborted", "failed"):    # trips and refusals have their event
                self._event("abort" if status == "aborted" else "error", cause,
                            safe_state_index=self.safe_index)
            # how this recording ended: analysis never calls an early end PASS
            self.rec.metadata("prvbench.clock", {
                "sample_clock": "DAQ sample index / rate_hz (the recording's time base)",
                "can_t_s": "host arrival time mapped onto the sample clock",
                "can_interface_timestamp": "the CAN interface's own timestamp, as given",
                **self.clock_map.as_dict()})
            if self.gw is not None and self._can_before is not None:
                self.rec.metadata(CAN_PATH_METADATA, self.gw.counters.since(
                    self._can_before, self._can_drained))
            s = self.stats.summary()
            s["queue_depth"] = self.rec.queue_depth
            self.rec.loop_stats(self._now(), **s)
            # last: a file cut anywhere before it holds no end record, so reads INCOMPLETE
            # its knock ran to completion before the end (a stop that failed after it):
            # analysis counts that knock done, under the end's verdict all the same
            complete = bool(self.outcomes) and self.outcomes[-1].recording == self.recordings[-1]
            self.rec.metadata(END_METADATA, {
                "status": status, "cause": cause, "ended_s": self._now(),
                "knock_complete": complete,
                "trip": None if self.trip is None else _finite(asdict(self.trip))})
            self.rec.close()
        except RecordingError:
            pass
        finally:
            self.rec = None
            self._can_before = None

    def _repetition(self, rep: int) -> None:
        w = self.plan.windows
        path = self._open_recording(rep)
        self._event("phase", f"case {self.pcase.id} repetition {rep}", phase="start")
        self._wait_steady()
        # Arm: the twin starts from the measured state before the knock.
        self._set_phase("armed")
        vals = np.concatenate([v for _, v in self.pre], axis=1)
        names = self.buf.names
        p1 = float(np.mean(vals[names.index("p1_bar")]))
        p2v = float(np.mean(vals[names.index("p2v_bar")]))
        # the twin in the oil the knock is fired in (its file holds the values at 40 C)
        oil, where, oil_u95 = self._oil
        from sim import SteadyStateError, prepare

        try:
            self._twin_params = self.params if oil is None else in_oil(self.params, oil)
            prepare(self.pcase.case(), self._twin_params)   # its operating point there
        except (ParameterError, SteadyStateError) as e:
            if oil is None:
                raise
            # oil too cold (or hot) for the twin: its viscous losses leave no reference
            # point, or the viscosity its own plausible range
            raise RunFailedError(f"the twin cannot be set up in the oil the knock would be "
                                 f"fired in ({oil:.1f} C, {where}): {e}; warm or cool the "
                                 "oil, or give the plan an oil condition the twin can "
                                 f"model (case {self.pcase.id})") from None
        self.twin = LiveTwin(self._twin_params, self.daq.rate_hz, self.rec,
                             self.rig.knock_delay_s,
                             sink=self.live.twin if self.live is not None else None,
                             offsets_s=self.daq.sample_offsets_s())
        self.twin.arm(self.pcase.case(), p1, p2v, self.daq.read_index)
        self.rec.metadata(CONDITIONS_METADATA, {
            OIL: None if oil is None else round(oil, 2), OIL_U95: oil_u95, "source": where,
            "t_s": self._now(),
            # the flow at steady state, where the rig reads it (None: it reads none)
            FLOW: None if self._flow[0] is None else round(self._flow[0], 3),
            "flow_source": self._flow[1],
            # what the twin (and its prediction) ran in: its viscous parameters taken there
            "twin_oil_temp_degc": oil if oil is not None else REFERENCE_DEGC})
        self._event("armed", f"pre-trigger state p1 {p1:.2f} bar, p2V {p2v:.2f} bar"
                    + (f", oil {oil:.1f} C" if oil is not None else ""),
                    p1_bar=p1, p2v_bar=p2v, oil_temp_degc=oil)
        self._predict(p1, p2v)
        # Fill the pre-trigger window with the twin running beside the rig, then trigger.
        t_fire = self._now() + w.pre_trigger_s
        self._armed = True
        while self._now() < t_fire:
            self._step()
        self._armed = False
        # Fire the knock: DO line and CAN command. Where the command is on the sample
        # clock is where the hardware was when it was written, not the next sample read.
        fire = self.daq.write_line("knock", True)
        k_fire = self._k_fire = max(fire.hw_index, fire.sample_index)
        if self.gw is not None:
            self.gw.command(knock=True)
        self._set_phase("knock")
        self._event("knock_fired", "knock line commanded", index=k_fire,
                    read_index=fire.sample_index, hardware_index=fire.hw_index)
        t_limit = k_fire / self.daq.rate_hz + w.knock_detect_timeout_s
        chunks_t, chunks_p = [], []
        self.t_det = None
        self._watch_knock = True
        while self.t_det is None:
            c = self._step()
            chunks_t.append(c.t_s.copy())
            chunks_p.append(c["p2v_bar"].copy())
            if self.t_det is None and float(c.t_s[-1]) > t_limit:
                raise RunFailedError(f"knock not detected on {KNOCK_LINE} within "
                                f"{w.knock_detect_timeout_s:g} s of firing it")
        t_det = self.t_det
        self._set_phase("capture")
        t_end = t_det + w.post_trigger_s
        while self._now() < t_end:
            c = self._step()
            chunks_t.append(c.t_s.copy())
            chunks_p.append(c["p2v_bar"].copy())
        t = np.concatenate(chunks_t)
        p2v_post = np.concatenate(chunks_p)
        self._check_prediction(t, p2v_post, t_det)
        if not knock_response(t, p2v_post, t_det, baseline_bar=p2v):
            self._event("fault", "knock fired but p2V did not rise: actuator did not act")
            raise RunFailedError("the knock line fired but p2V did not rise: the knock actuator "
                            "did not act (check the actuator and its supply)")
        settled = _settling_time(t, p2v_post, t_det, self.plan.steady.settle_band_fraction)
        self._event("settled", "p2V settled" if settled is not None else "p2V did not settle",
                    settled_s=settled)
        self._set_phase("release")
        rel = self.daq.write_line("knock", False)
        self._k_release = max(rel.hw_index, rel.sample_index)
        if self.gw is not None:
            self.gw.command(knock=False)
        if KNOCK_LINE not in self.buf.names:   # no loop-back: the command is all we know
            self.twin.release(self._k_release / self.daq.rate_hz, self.pcase.q20_lpm / 6e4)
            self._event("released", "knock line released (no loop-back to time it)")
        else:
            self._watch_release = True       # the twin reopens at the loop-back's edge
        # from where the release acts (the hardware's sample, ahead of the reads by the
        # backlog): a loop behind its DAQ still reads release_wait_s of the valve reopened
        t_rel = max(self._now(), self._k_release / self.daq.rate_hz) + w.release_wait_s
        while self._now() < t_rel:
            self._step()
        self._set_phase("finalise")
        # captured in full: it counts, whatever its release did
        self.outcomes.append(KnockOutcome(self.pcase.id, rep, path, k_fire, t_det, settled))
        if self._watch_release:          # no falling edge in all that time
            self._watch_release = False
            v = self._last_line[1] if self._last_line is not None else math.nan
            raise RunFailedError(
                f"the knock line {KNOCK_LINE} still reads {v:.2f} V {w.release_wait_s:g} s "
                f"after the knock's release was written: the knock output is stuck on (a "
                f"welded relay, a shorted driver) or its loop-back is miswired, and the "
                f"directional valve may be held closed (case {self.pcase.id})")
        if rep < self.pcase.repetitions:     # the last is finished when the case is safe
            self._finish_recording()

    def _note(self, text: str) -> None:
        """A line for the operator (terminal) and the live view."""
        note = getattr(self.status, "note", None)
        if note is not None:
            note(text)
        if self.live is not None:
            self.live.event(self._now(), text)

    def _predict(self, p1: float, p2v: float) -> None:
        """The twin ahead of the rig: predict this knock from the measured state; refuse
        it (CaseRefusedError) if a peak plus the margin exceeds the plan's limit, unless
        --force and the operator confirms."""
        from sim.predict import predict

        lim = self.plan.interlocks
        guarded = [(name, limit) for name, limit in (("p2V", lim.p2v_peak_limit_bar),
                                                     ("p1", lim.p1_peak_limit_bar))
                   if limit is not None]
        try:
            pred = predict(self.pcase.case(), self._twin_params, p1, p2v,
                           self.rig.knock_delay_s)
        except Exception as e:   # no operating point at the measured state, a failed solve
            pred, failed = None, f"{type(e).__name__}: {e}"
        else:
            self.prediction = pred
            self._event("prediction", pred.line(), **pred.as_dict())
            self._note(f"{self.pcase.id}: {pred.line()} (twin: {1e3 * pred.wall_s:.1f} ms to "
                       "predict)")
            peaks = {"p2V": pred.p2v_max_bar, "p1": pred.p1_max_bar}
            bad = [n for n, _ in guarded if not math.isfinite(peaks[n])]
            failed = f"predicted {' and '.join(bad)} peak not finite" if bad else ""
        if failed:
            if not guarded:       # informational only: the run does not rest on it
                self._note(f"{self.pcase.id}: the twin could not predict this knock ({failed})")
                return
            limits = " and the ".join(f"{n} limit {v:g} bar" for n, v in guarded)
            # a peak the twin cannot predict is never under the limit
            msg = (f"knock refused: the twin could not predict it ({failed}), so nothing "
                   f"shows it stays under the {limits} (case {self.pcase.id})")
        else:
            m = lim.prediction_margin_bar
            over = [f"{name} limit {limit:g} bar" for name, limit in guarded
                    if peaks[name] + m > limit]
            if not over:
                return
            msg = (f"knock refused: {pred.line()}; with the {m:g} bar margin that exceeds "
                   f"the {' and the '.join(over)} (case {self.pcase.id})")
        if self.force:
            self._confirm_live(f"{msg}. Fire it anyway (--force)?")
            self._event("prediction_override", f"operator fired a refused knock: {msg}")
            return
        self._event("refused", msg, **(pred.as_dict() if pred is not None else {}))
        raise CaseRefusedError(msg, pred)

    def _confirm_stoppable(self, text: str) -> None:
        """A set-up step before the case's DAQ opens, asked on a thread while this one
        watches the stop flag: Ctrl-C, SIGTERM or SIGHUP stop the run at the prompt. On
        this thread ``input()`` went on waiting, the signal only flagged, until the
        technician answered (and a closed terminal's EOF read as a defect)."""
        if self.prompter.auto is not None:              # answered at once
            self.prompter.confirm(text)
            return

        def watch(asking: threading.Thread) -> None:
            if self.stop_flag:
                raise RunAbortedError(*self.stop_flag[0])
            asking.join(0.05)
        failed = self._asked_on_a_thread(text, watch)
        if self.stop_flag:           # a closed terminal: its SIGHUP, not the EOF it made
            raise RunAbortedError(*self.stop_flag[0])
        if failed:
            raise failed[0]

    def _asked_on_a_thread(self, text: str,
                           meanwhile: Callable[[threading.Thread], None]
                           ) -> list[BaseException]:
        """``text`` asked on a thread (its ``input()`` there) while this one calls
        ``meanwhile`` until the answer; what the question raised (declined, no
        terminal), for the caller to raise."""
        failed: list[BaseException] = []

        def ask() -> None:
            try:
                self.prompter.confirm(text)
            except BaseException as e:
                failed.append(e)
        asking = threading.Thread(target=ask, name="operator-prompt", daemon=True)
        asking.start()
        while asking.is_alive():
            meanwhile(asking)
        return failed

    def _confirm_live(self, text: str) -> None:
        """Ask the operator while the loop runs on (reads, interlocks, watchdog, the
        recording), the pump on: a technician's seconds must neither overflow the DAQ's
        buffer (a trip as they answer) nor starve the watchdog relay. The answer is
        recorded from this thread once given."""
        if self.prompter.auto is not None:              # answered at once
            self.prompter.confirm(text, record=self._answer)
            return
        deadline = time.monotonic() + LIVE_ANSWER_TIMEOUT_S

        def run_on(asking: threading.Thread) -> None:
            self._step()
            if time.monotonic() > deadline and asking.is_alive():
                # nobody at the bench: the rig is not left armed, pump on, indefinitely
                self._answer(text, f"(no answer within {LIVE_ANSWER_TIMEOUT_S:g} s)")
                raise PromptDeclinedError(f"no answer within {LIVE_ANSWER_TIMEOUT_S:g} s: "
                                          f"{text} (not fired)")
        failed = self._asked_on_a_thread(text, run_on)
        if self.prompter.log and self.prompter.log[-1][0] == text:
            self._answer(*self.prompter.log[-1])
        if failed:
            raise failed[0]

    def _answer(self, text: str, answer: str) -> None:
        self._event("operator_prompt", text)
        self._event("operator_answer", answer, prompt=text)

    def _check_prediction(self, t: np.ndarray, p2v: np.ndarray, t_det: float) -> None:
        """After the knock: measured against predicted, kept so the margin can be tuned."""
        if self.prediction is None:
            return
        post = t >= t_det
        measured = float(np.max(p2v[post])) if post.any() else float("nan")
        err = measured - self.prediction.p2v_max_bar
        self._event("prediction_check", f"p2V,max measured {measured:.2f} bar vs predicted "
                    f"{self.prediction.p2v_max_bar:.2f} bar ({err:+.2f} bar)",
                    measured_p2v_max_bar=measured,
                    predicted_p2v_max_bar=self.prediction.p2v_max_bar, error_bar=err)
        self._note(f"{self.pcase.id}: measured p2V,max {measured:.1f} bar vs predicted "
                   f"{self.prediction.p2v_max_bar:.1f} bar ({err:+.1f} bar)")

    def _report_faults(self, completed: bool) -> None:
        """Injected faults a test of an interlock must not misread as that interlock's
        pass, each a warning and an event: one that never acted, and, in a case that
        completed, one that acted and tripped nothing (a drift still inside the
        cross-check's tolerance)."""
        if self.daq is None or self._faults_reported:
            return
        self._faults_reported = True
        reports = [("fault_not_fired", f"injected fault {text}")
                   for text in self.daq.faults_not_fired()]
        if completed:
            reports += [("fault_unseen", f"injected fault {text} acted and no interlock "
                         "tripped (the analysis judges what it did to the knocks)")
                        for text in self.daq.faults_acted()]
        for kind, text in reports:
            msg = f"case {self.pcase.id}: {text}"
            self.warnings.append(msg)
            self._event(kind, msg)

def _settling_time(t: np.ndarray, p2v: np.ndarray, t_knock: float, frac: float) -> float | None:
    """Time after the knock of the last sample outside +-frac of the final value."""
    tail = p2v[t >= t[-1] - 0.02]
    p2e = float(np.mean(tail))
    post = t >= t_knock
    out = np.flatnonzero(post & (np.abs(p2v - p2e) > frac * abs(p2e)))
    if out.size == 0:
        return 0.0
    if t[out[-1]] >= t[-1] - 0.02:
        return None
    return float(t[out[-1]] - t_knock)


def _finite(d: dict) -> dict:
    """NaN and inf become None (recordings hold strict JSON)."""
    return {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in d.items()}


def outcome_json(o: KnockOutcome) -> dict:
    d = asdict(o)
    d["recording"] = str(o.recording)
    return json.loads(json.dumps(d))
