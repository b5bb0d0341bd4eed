"""The stop confirmed on the plant, not assumed from the outputs written: after every
case and every stop the pump's feedback must say it stopped, the pressures must read
the circuit relieved, and the knock line's loop-back must read the knock released.
Each is one check of :data:`STOP_CHECKS`, run in that order; a check that finds the
plant unsafe sets the case's ``safe_state_error`` (the outputs are never called safe)
and fails the case, or, after an abort, says it with the abort.

The checks are methods of :class:`SafeStop`, which :class:`bench.loop.CaseRun` is: they
read the case's DAQ, gateway, buffer and events, and ``_read_after_stop`` reads on.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

from bench.case_errors import RunFailedError
from bench.plan_on_rig import KNOCK_LINE, KNOCK_THRESHOLD_V
from bench.relief import (
    pressures_read,
    read_until_relieved,
    relief_limits,
    still_under_pressure,
)
from recordings import RecordingError

# a contactor drops out in tens of ms; its feedback may say "running" this long after
# pump off, plus its message's data timeout (assumed, with margin)
PUMP_DROP_OUT_S = 0.5


class SafeStop:
    """The stop's confirmations of :class:`bench.loop.CaseRun` (its state: ``daq``,
    ``gw``, ``buf``, ``plan``, ``pcase``, ``safe_acts_index``, ``trip``, ``warnings``;
    what they found: ``safe_state_error``, ``pump_stop_seen``, ``relieved``). Each runs
    once a case (``CaseRun._confirm_stop``)."""

    def _pump_stop_seen(self, limit_s: float, read: Callable[[], object],
                        silent_after_s: float | None = None) -> bool | None:
        """With pump off written (after the stop, or before pump on): ``read`` on, a
        chunk a call, until the pump's feedback says stopped (True), says running in a
        frame after PUMP_DROP_OUT_S when ``limit_s`` is up (False), or neither (None;
        at once when no frame came within ``silent_after_s``)."""
        gw, daq = self.gw, self.daq
        t_off = daq.host_time()
        while True:
            seen, waited = gw.pump_running_since(t_off), daq.host_time() - t_off
            if seen is False:
                return True
            if seen is None and silent_after_s is not None and waited > silent_after_s:
                return None
            if waited > limit_s:
                late = gw.pump_running_since(t_off + PUMP_DROP_OUT_S)
                return None if late is None else False
            read()

    def _confirm_pump_stopped(self, after_abort: bool = False) -> None:
        """Pump off is written on both paths; the gateway's pump feedback says whether
        the plant obeyed (welded contactor contacts do not). Still running: the outputs
        are not called safe, the case fails. No feedback: a case fails, an aborted one is
        warned; never "stopped" unread."""
        gw, daq = self.gw, self.daq
        if daq is None or daq.closed or self._pump_on_t is None:
            return
        if gw is None:
            unread = "the rig has no CAN gateway to read the pump's feedback from"
        elif gw.pump_feedback_timeout_s is None:
            unread = f"the CAN database has no {gw.pump_feedback_name} (the pump's feedback)"
        elif gw.bus is None:
            unread = "the CAN bus is closed"
        else:
            unread = None
        if unread is not None:
            self._say_once(f"the pump's stop is not confirmed: {unread}")
            return
        name = gw.pump_feedback_name
        limit = PUMP_DROP_OUT_S + gw.pump_feedback_timeout_s
        why = f"no {name} came within {limit:g} s of pump off"
        fb = gw.state.pump_running
        silent_s = None if fb is None else daq.host_time() - fb.host_t_s
        try:
            if self._pump_feedback_wrong is not None:    # it would confirm any stop
                seen, why = None, f"its feedback is wrong ({self._pump_feedback_wrong})"
            elif after_abort and (silent_s is None or silent_s > gw.pump_feedback_timeout_s):
                # stopping on a silent message: not waited for (a trip on it, often)
                seen, why = None, (f"no {name} came in the case" if silent_s is None else
                                   f"{name} silent for {silent_s:.2f} s")
            else:
                seen = self._pump_stop_seen(limit, self._read_after_stop)
        except BaseException as e:      # a stopping run: a second Ctrl-C, a DAQ gone
            if not after_abort:
                raise
            seen, why = None, f"it could not be read ({type(e).__name__}: {e})"
        if seen is True:
            self.pump_stop_seen = True
            with contextlib.suppress(RecordingError):
                self._event("pump_stopped", f"{name} says stopped after pump off")
            return
        if seen is False:
            self._not_safe(f"the pump still runs: {name} says running {limit:g} s after "
                           "pump off was written (DO line pump, BENCH_Command PumpEnable "
                           "0): welded contactor contacts or a bridged output; isolate the "
                           "pump at its supply", after_abort)
            return
        msg = (f"the pump's stop is not confirmed: {why}; see that the pump has "
               "stopped before touching the bench")
        if not after_abort:
            raise RunFailedError(msg)
        self.warnings.append(f"case {self.pcase.id}: {msg}")

    def _confirm_relieved(self, after_abort: bool = False) -> None:
        """After the stop every pressure the rig reads must fall below the plan's
        ``relieved_bar`` within ``relieve_within_s`` (bench.relief). Still above it: the
        outputs are not called safe and the case fails, an aborted run says it too. Not
        readable (a DAQ that stopped, a transducer that faulted): said, never relieved."""
        daq, lim = self.daq, self.plan.interlocks
        if daq is None or daq.closed or self._pump_on_t is None or \
                self.safe_acts_index is None or self.buf is None:
            return
        faulty = {self.trip.channel} if self.trip is not None and \
            self.trip.cause == "sensor_fault" else set()
        present = pressures_read(self.buf.names)   # a railed wire reads no pressure
        names = [n for n in present if n not in faulty]
        unread = [n for n in present if n in faulty]
        limits = relief_limits(self.rig, names, lim.relieved_bar)
        try:
            relief = None if not names else read_until_relieved(
                self.buf, self._read_after_stop, limits, self.safe_acts_index / daq.rate_hz,
                lim.relieve_within_s)
        except BaseException as e:     # a stopping run: a second Ctrl-C, a DAQ gone
            if not after_abort:
                raise
            relief, unread = None, [f"{', '.join(names)} could not be read "
                                    f"({type(e).__name__}: {e})"]
        why = "; ".join(f"{n}: its transducer faulted" if n in faulty else n
                        for n in unread) or "the rig reads no pressure"
        if unread or relief is None:
            self._say_once(f"case {self.pcase.id}: the circuit's relief after the stop is "
                           f"not read on every pressure ({why}); see that it reads 0 "
                           "before opening it")
        if relief is None:
            return
        if relief.relieved:     # what it was not read on is said with it
            self.relieved = relief.readings() + (f"; not read on {why}" if unread else "")
            with contextlib.suppress(RecordingError):
                self._event("relieved", f"the circuit reads relieved: {self.relieved} "
                            f"{relief.after_s:.2f} s after the safe state",
                            **relief.peak_bar)
            return
        self._not_safe(still_under_pressure(relief, lim.relieved_bar, limits,
                                            pump_said=self.safe_state_error is not None),
                       after_abort, **relief.peak_bar)

    def _confirm_knock_released(self, after_abort: bool = False) -> None:
        """The safe state writes the knock output low; its loop-back says whether the
        output obeyed (a welded relay does not, and holds the directional valve closed).
        Read on a chunk that began after the safe state; still high: the outputs are not
        called safe and the case fails, an aborted run says it too."""
        daq = self.daq
        if daq is None or daq.closed or self.buf is None or KNOCK_LINE not in \
                self.buf.names or self.safe_acts_index is None:
            return
        try:
            # its last sample two chunks after the safe state acted (the hardware's sample
            # when it was written): the write has reached the line (the relief's reading
            # has read that far already, as a rule)
            while self._last_line is None or \
                    self._last_line[0] < self.safe_acts_index + 2 * self.rig.chunk_samples:
                self._read_after_stop()
        except BaseException as e:     # a stopping run: a second Ctrl-C, a DAQ gone
            if not after_abort:
                raise
            self._say_once(f"case {self.pcase.id}: the knock output's release after the "
                           f"stop is not read ({type(e).__name__}: {e})")
            return
        v = self._last_line[1]
        if v <= KNOCK_THRESHOLD_V:
            return
        self._not_safe(f"the knock output is still on: {KNOCK_LINE} reads {v:.2f} V after "
                       "the safe state wrote it low (a welded relay, a shorted driver): the "
                       "directional valve may be held closed; cut the knock actuator's "
                       "supply before opening the circuit", after_abort, knock_line_v=v)

    def _not_safe(self, msg: str, after_abort: bool, **data: float) -> None:
        """What a check found unsafe: added to the case's ``safe_state_error`` (the
        outputs are never called safe), recorded as ``safe_state_failed`` with ``data``;
        the case fails on it, an aborted one goes on stopping."""
        self.safe_state_error = msg if self.safe_state_error is None else \
            f"{self.safe_state_error}; and {msg}"
        with contextlib.suppress(RecordingError):
            self._event("safe_state_failed", msg, **data)
        if not after_abort:
            raise RunFailedError(msg)


# run after every stop, in this order (the pump first: the relief's advice depends on
# what it said); a check is f(case, after_abort)
STOP_CHECKS: tuple[Callable[[SafeStop, bool], None], ...] = (
    SafeStop._confirm_pump_stopped, SafeStop._confirm_relieved,
    SafeStop._confirm_knock_released)


__all__ = ["PUMP_DROP_OUT_S", "STOP_CHECKS", "SafeStop"]
