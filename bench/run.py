"""``bench.run``: a whole test plan on a rig, for the CLI, automation and notebooks.

Returns where everything went, how it ended and its verdict (``analysis.verdict``:
PASS only when every planned knock ran to completion and met its tolerances). A trip,
a failure, an operator abort or a signal drives the outputs to the rig's safe state;
what that state holds on the hardware is the wiring's job (README, "Wiring the rig
safely").

Exit codes (the CLI's): 0 PASS, 1 every knock ran but the verdict is not PASS, 2 bad
plan/config/output, 3 interlock trip, 4 procedure failure or operator abort, 129 SIGHUP,
130 SIGINT, 143 SIGTERM.
"""

from __future__ import annotations

import gc
import json
import shutil
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from analysis.run_record import RUN_RECORD, RUNNING
from analysis.verdict import Judgement, Verdict, judge, run_end
from bench.exit_codes import EXIT, EXIT_NOT_PASS
from bench.interlocks import InterlockTripError
from bench.loop import (
    CaseRefusedError,
    CaseRun,
    KnockOutcome,
    RunAbortedError,
    RunFailedError,
    end_status,
    outcome_json,
)
from bench.plan import Plan, load_plan
from bench.plan_on_rig import check_plan_on_rig
from bench.prompts import PromptDeclinedError, Prompter
from drivers.backends import BACKENDS
from drivers.config import RigConfig, load_rig_config
from drivers.errors import ConfigError
from drivers.rig_lock import holding
from prvbench.errors import OutputError, PrvbenchError, StopSignal
from prvbench.files import written_then_renamed
from sim import Parameters, load_parameters

SWITCH_INTERVAL_S = 0.0001
ERROR_LOG = "error.txt"
STOP_SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP")
RUN_FILES = (RUN_RECORD, "*.mcap", "*.rrd", "report", ERROR_LOG)


@dataclass
class RunResult:
    outcome: str     # done | interlock | refused | failed | error | SIGINT | SIGTERM | SIGHUP
    message: str
    out_dir: Path
    recordings: list[Path] = field(default_factory=list)
    knocks: list[KnockOutcome] = field(default_factory=list)
    rrd: Path | None = None
    report: Path | None = None
    trip: dict | None = None
    end_status: str = "complete"    # analysis.verdict.END_VERDICT key
    verdict: Judgement = field(default_factory=lambda: Judgement(Verdict.INCOMPLETE,
                                                                 "not judged yet"))
    cases: dict[str, Judgement] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    run_uid: str = ""
    valve: tuple[str, str] = ("", "")
    refused: dict[str, str] = field(default_factory=dict)   # case -> why
    catalogue: str | None = None      # where the run was catalogued (None: not)
    catalogue_valve: str = ""         # the valve's serial there (sim:... when simulated)
    safe_state_error: str | None = None   # the outputs could not be written safe (why)
    pump_stop_seen: bool = False   # the last case's stop confirmed by the pump's feedback
    relieved: str | None = None    # ... and the circuit's pressures read after it
    stopped_after: str | None = None  # the signal that cut the run's end short (its name)

    @property
    def exit_code(self) -> int:
        if self.stopped_after is not None:
            return EXIT[self.stopped_after]
        if self.outcome == "done":
            return EXIT["done"] if self.verdict.passed else EXIT_NOT_PASS
        return EXIT[self.outcome]


def _signal_of(exit_code: int) -> str:
    """The stop signal's name (STOP_SIGNALS) that ``exit_code`` is the exit of."""
    return next(k for k in STOP_SIGNALS if EXIT[k] == exit_code)


class _Signals:
    """SIGINT/SIGTERM/SIGHUP set a flag the loop checks every chunk (main thread only):
    a closed terminal or SSH session stops the run safely, like Ctrl-C. Held over the
    run's end as well: from :meth:`cut_short` on (the verdict and run.json written), a
    stop signal raises :class:`StopSignal` at once, cutting the report and the .rrd short
    (each leaves nothing half-made), and one that came after the last chunk, which no
    loop read, does so there. Before, a Ctrl-C in the last case's wrap-up was ignored
    (exit 0), and a SIGTERM in the end phase killed the process outright: no cleanup,
    the .rrd's worker left running and its parts folder behind."""

    def __init__(self, flag: list):
        self.flag = flag
        self.old = {}
        self._raise_for: RunResult | None = None     # the run, once cut_short
        self._wanted: tuple[str, ...] = ()              # what its end was to make

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for name in STOP_SIGNALS:
                sig = getattr(signal, name, None)
                if sig is not None:
                    self.old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self._raise_for is not None:
            stopped, self._raise_for = self._stopped(name), None   # once: cleanup runs on
            raise stopped
        if not self.flag:
            self.flag.append((f"stopped by {name}", EXIT[name]))

    def _stopped(self, name: str) -> StopSignal:
        result = self._raise_for
        out = result.out_dir
        made = {"the report": result.report, "the run's .rrd": result.rrd}
        missing = [what for what in self._wanted if made[what] is None]
        how = {"the report": f"prvbench report {out} -o {out / 'report'}",
               "the run's .rrd": f"prvbench replay {out}/RECORDING.mcap makes a knock's"}
        text = f"stopped by {name} after the run's knocks: {out / 'run.json'} holds their verdict"
        if missing:
            text += (f"; not made: {' and '.join(missing)} ("
                     + "; ".join(how[m] for m in missing) + ")")
        return StopSignal(text, EXIT[name])

    def cut_short(self, result: RunResult, wanted: tuple[str, ...] = ()) -> None:
        """From here a stop signal ends the run at once; one that arrived after the last
        chunk of a run that went on to its end (no loop read it) does so now. ``wanted``:
        what the end was to make ("the report", "the run's .rrd"), named if not made."""
        self._raise_for, self._wanted = result, wanted
        if self.flag and result.outcome not in STOP_SIGNALS:
            stopped = self._stopped(_signal_of(self.flag[0][1]))
            self._raise_for = None
            raise stopped

    def hold(self) -> None:
        """Back to setting the flag only: the cleanup that follows is not cut short."""
        self._raise_for = None

    def __exit__(self, *exc):
        for sig, h in self.old.items():
            signal.signal(sig, h)


class PreflightError(PrvbenchError):
    """The rig cannot run (backend missing, wrong device, task refused): found before
    any operator prompt or output."""


def preflight(rig: RigConfig) -> str:
    """The configured backend's own probe (on hardware: the runtime, the device's product
    type against ``daq.product`` and the tasks verified by DAQmx) and, on a rig that
    measures a valve, every transducer's certificate valid today, before any prompt."""
    from drivers.devices import check_daq

    c = check_daq(rig)
    if not c.ok:
        raise PreflightError(f"{rig.origin}: the rig is not ready: {c.detail}")
    require_traceable(rig)
    return c.detail


def require_traceable(rig: RigConfig) -> None:
    """PreflightError unless every transducer's certificate is valid today (on a rig that
    measures a valve; no hardware needed: the rig file and the date)."""
    from drivers.devices import check_calibrations

    cal = check_calibrations(rig)
    if not cal.ok:
        raise PreflightError(f"{rig.origin}: daq.channels: the rig is not ready: "
                             f"{cal.detail}")


def prepare_output(out: Path, overwrite: bool) -> Path:
    """The run's folder: refused if it holds an earlier run, unless ``overwrite`` (which
    removes that run's files: run.json, recordings, .rrd files, report/)."""
    earlier = [p for pat in RUN_FILES for p in out.glob(pat)] if out.is_dir() else []
    if earlier and not overwrite:
        n = sum(1 for p in earlier if p.suffix == ".mcap")
        raise OutputError(f"{out}: holds an earlier run ({n} recordings"
                          f"{', run.json' if (out / 'run.json').exists() else ''}); choose "
                          "another --out or give --overwrite to replace it")
    for p in earlier:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    from prvbench.files import ensure_writable_dir

    return ensure_writable_dir(out)


def run_valve(rig: RigConfig, serial: str) -> str:
    """The serial of the valve a run tests: the one named, else the simulated rig's own
    (a real rig's valve is not guessed)."""
    return serial or ("" if BACKENDS[rig.backend].physical else rig.sim.valve_serial)


def check_twin_in_conditions(plan: Plan, params: Parameters | None = None) -> None:
    """The twin alongside runs in the oil measured at arm; a plan's oil condition it
    cannot be set up in (at either edge of the band: its viscous losses leaving the PRV
    no operating point, cold) would stop every knock at arm, after the oil was brought
    there. Refused before any hardware or prompt, naming the edge and the case."""
    cond = plan.conditions
    if cond.oil_temp_degc is None:
        return
    from sim import ParameterError, SteadyStateError, load_parameters, prepare
    from sim.fluid import in_oil

    params = params or load_parameters()
    for t in cond.oil_edges_degc():
        for case in plan.cases:
            try:
                prepare(case.case(), in_oil(params, t))
            except (ParameterError, SteadyStateError) as e:
                raise ConfigError(
                    f"{plan.origin}: conditions.oil_temp_degc: the twin ({params.origin}) "
                    f"cannot be set up in oil at {t:g} C, an edge of the plan's band "
                    f"({cond.oil_temp_degc:g} +- {cond.oil_temp_band_degc:g} C), for case "
                    f"{case.id}: {e}; every knock armed there would stop: ask for oil the "
                    "twin can model") from None


def check_twin_for_valve(params: Parameters | None, serial: str, rig: RigConfig) -> None:
    """A twin ``prvbench calibrate`` fitted to one valve's recordings judges that valve
    only: another valve held to it would pass or fail on valve A's orifices and springs
    while the report says "twin". Refused, naming both, before any hardware or prompt.
    The shipped and the paper-fitted twins, and calibrations from before the file named
    its valves, are a valve type's and taken for any valve."""
    from analysis.calibrate import calibrated_valves

    named = calibrated_valves(params)
    if not named:
        return
    from analysis.catalogue import catalogue_serial

    this = catalogue_serial(serial, rig.backend)
    if this in named:
        return
    which = f"valve {this}" if this else "a valve it does not name (give --valve)"
    raise ConfigError(
        f"{params.origin}: a twin calibrated on valve {', '.join(named)}; this run tests "
        f"{which}: give that valve's own calibration, or leave out --params for the "
        "shipped twin")


def run(plan: Plan | str | Path = "fig4", rig: RigConfig | str | Path = "sim",
        out_dir: str | Path = "prvbench-out", *, speed: str | None = None,
        yes: bool = False, live=None, params: Parameters | None = None,
        status=None, report: bool = True, rrd: bool = True, rrd_per_knock: bool = False,
        overwrite: bool = False, check: bool = True,
        valve: tuple[str, str | None] | None = None,
        catalogue: str | bool | None = None, force: bool = False,
        outlook: list[str] | None = None) -> RunResult:
    """Run ``plan`` on ``rig`` into ``out_dir``; ``check``: check the plan against the rig
    (what it measures, the limits it can read) and run the rig's preflight first (the CLI
    does both itself, before its first prompt). ``valve``: (serial, type)
    of the valve under test (type default: the plan's). ``catalogue``: its URL (None:
    PRVBENCH_CATALOGUE or the user's data folder; False: none). The recordings' sample
    codec is the rig's (``[recording] sample_codec``, ``rig.with_sample_codec``).
    ``outlook``: the plan outlook's warnings as the caller already said them (None: made
    here); the run keeps them among its warnings (run.json)."""
    plan = plan if isinstance(plan, Plan) else load_plan(plan)
    rig = rig if isinstance(rig, RigConfig) else load_rig_config(rig)
    if speed is not None:
        if speed not in ("realtime", "max"):
            raise ConfigError(f"speed must be 'realtime' or 'max', got {speed!r}")
        if BACKENDS[rig.backend].physical:
            raise ConfigError(f"{rig.origin}: --speed applies to the simulated rig only "
                              f"(this rig's backend is {rig.backend})")
        rig = rig.with_sim(speed=speed)
    # one run at a time on real hardware: its DAQ device and CAN bus held from before
    # the preflight touches them to the run's end (drivers.rig_lock)
    with holding(rig, out_dir):
        if check:            # the CLI checked the plan on the rig itself, before its first output
            check_plan_on_rig(plan, rig)
            preflight(rig)   # before the output folder: a rig that cannot run leaves nothing
        serial, vtype = valve or ("", None)
        vtype = vtype or plan.valve_type
        if serial and not BACKENDS[rig.backend].physical:
            rig = rig.with_sim(valve_serial=serial)   # the simulated valve is this one
        serial = run_valve(rig, serial)
        check_twin_for_valve(params, serial, rig)   # before the folder is touched
        check_twin_in_conditions(plan, params)
        if outlook is None:
            from bench.plan_outlook import outlook_warnings

            outlook = outlook_warnings(plan, params, rig.knock_delay_s, rig)
        out = prepare_output(Path(out_dir), overwrite)
        auto = "yes (auto: --yes)" if yes else (
            None if BACKENDS[rig.backend].physical else "yes (auto: simulated rig)")
        from analysis.catalogue import catalogue_serial, new_run_uid

        result = RunResult("done", "", out, run_uid=new_run_uid(), valve=(serial, vtype),
                           catalogue_valve=catalogue_serial(serial, rig.backend),
                           warnings=list(outlook))
        started = time.time()
        # before the first knock: a run killed (or without power) from here on leaves a
        # record that says it never ended, never a folder of recordings that reads PASS
        _write_run_record(plan, rig, result, started, ended=False)
        opened = _catalogue_start(catalogue, plan, rig, result, started, params)
        cat, run_id = opened if opened is not None else (None, 0)
        # The consumers (recorder, twin, CAN reader) are Python threads: with the default
        # 5 ms GIL switch interval a busy consumer can hold the loop for half a chunk.
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        # A full (generation 2) garbage collection pauses every thread for tens of ms: freeze
        # what exists after set-up and keep full collections out of the acquisition. No
        # explicit collection before or after: in a process with a large heap (a report or a
        # test session before this run) each took ~0.13 s, a third of a one-knock run; what
        # garbage the freeze holds is collected as usual once it is thawed.
        old_gc = gc.get_threshold()
        gc.freeze()
        gc.set_threshold(old_gc[0], old_gc[1], 1_000_000)
        flag: list = []
        with _Signals(flag) as signals:
            try:
                _run_cases(plan, rig, out, auto, params, live, status, result, flag, force,
                           started)
            finally:
                sys.setswitchinterval(old_switch)
                gc.set_threshold(*old_gc)
                gc.unfreeze()
            _end_run(plan, rig, out, result, signals, cat, run_id, started, report=report,
                     rrd=rrd, rrd_per_knock=rrd_per_knock, serial=serial)
        return result


def _end_run(plan: Plan, rig: RigConfig, out: Path, result: RunResult, signals: _Signals,
             cat, run_id: int, started: float, *, report: bool, rrd: bool,
             rrd_per_knock: bool, serial: str) -> None:
    """The verdict, run.json and the catalogue's entry (a stop signal waits for them),
    then the report and the run's .rrd (a stop signal cuts them short)."""
    try:
        if result.outcome == "done":
            result.message = f"{len(result.knocks)} knocks in {len(plan.cases)} cases"
            if result.refused:        # the run went on, but it is not PASS: exit 3
                result.outcome = "refused"
                result.message += "; refused: " + "; ".join(result.refused.values())
        # the .rrd's worker starts first and writes while the verdict and the report are
        # made (the operator waits for all three)
        rrd_writer = _or_warn(result, "the run's .rrd", start_run_rrd, plan,
                              result.recordings, out / f"{plan.name}.rrd",
                              per_knock=rrd_per_knock) if rrd and result.recordings else None
        try:
            knocks = _judge(plan, result)
            _or_warn(result, "run.json", _write_run_record, plan, rig, result, started)
            if cat is not None:
                _catalogue_finish(cat, run_id, result, knocks, started)
            try:
                signals.cut_short(result, tuple(
                    what for what, asked in (("the report", report and result.recordings),
                                             ("the run's .rrd", rrd_writer is not None))
                    if asked))
                _report_and_rrd(plan, out, result, cat, report=report, serial=serial,
                                rrd_writer=rrd_writer)
            except StopSignal as e:      # the record says so, and the exit is the signal's
                signals.hold()           # (a report worker's StopSignal left it raising)
                result.stopped_after = _signal_of(e.exit_code)
                _or_warn(result, "run.json", _write_run_record, plan, rig, result, started)
                raise
        finally:
            signals.hold()
            if rrd_writer is not None:
                rrd_writer.close()
    finally:
        if cat is not None:
            cat.close()


def _report_and_rrd(plan: Plan, out: Path, result: RunResult, cat, *, report: bool,
                    serial: str, rrd_writer) -> None:
    if report and result.recordings:
        from analysis.report import write_report

        result.report = _or_warn(
            result, "the report", write_report, result.recordings, out / "report",
            plan=plan, end=run_end(result.end_status, result.message),
            history=(cat, result.catalogue_valve, result.run_uid)
            if cat is not None and serial else None)
    if rrd_writer is not None:
        result.rrd = _or_warn(result, "the run's .rrd", finish_run_rrd, plan,
                              rrd_writer)


def _or_warn(result: RunResult, what: str, write, *args, **kwargs):
    """An output of a finished run written, or a warning saying why not (a full disk):
    the verdict and the recordings already taken still reach the operator."""
    try:
        return write(*args, **kwargs)
    except (OSError, PrvbenchError) as e:
        result.warnings.append(f"{what} not written: {e}")
        return None


def _judge(plan: Plan, result: RunResult) -> list:
    """The run's verdict from its recordings (tolerances included, report or not)."""
    from analysis.knock import analyse

    knocks = [analyse(p, plan.tolerances) for p in result.recordings]
    ran = {str(o.recording): o for o in result.knocks}
    for a in knocks:     # a recording that cannot be read is still the knock it recorded
        if not a.case_id and (o := ran.get(a.path)) is not None:
            a.case_id, a.repetition, a.run_uid = o.case_id, o.repetition, result.run_uid
    from analysis.can_path import can_path_warning, summed

    troubled = [a.can_path for a in knocks if can_path_warning(a.can_path)]
    if troubled:     # not the verdict's business, but the technician's
        result.warnings.append(f"{can_path_warning(summed(troubled))} (in {len(troubled)} "
                               f"of {len(knocks)} recordings; the report lists each)")
    result.verdict, result.cases = judge(knocks, {c.id: c.repetitions for c in plan.cases},
                                         run_end(result.end_status, result.message),
                                         result.refused)
    return knocks


def _catalogue_start(url, plan: Plan, rig: RigConfig, result: RunResult, started: float,
                     params: Parameters | None = None):
    """The run enters the catalogue as "running" before its first knock (a killed run
    stays listed as incomplete), with the twin parameter set it is judged against (the
    drift charts start a new baseline with a new one). A catalogue that cannot be reached
    never stops a run: it is a warning, and `prvbench catalogue ingest` adds the run
    later."""
    if url is False:
        return None
    import getpass

    from analysis.catalogue import Catalogue, RunInfo
    from prvbench import version

    try:
        cat = Catalogue(url or None)
        run_id = cat.start_run(RunInfo(
            result.run_uid, plan.name, rig.name, getpass.getuser(), result.catalogue_valve,
            result.valve[1], version(), started, out_dir=str(result.out_dir),
            knocks_planned=plan.knocks()))
        twin = params or load_parameters()
        cat.set_twin_parameters(run_id, twin.origin, twin.to_table())
    except Exception as e:   # the catalogue is a copy: the files are the run
        result.warnings.append(f"catalogue not written ({type(e).__name__}: {e}); add the "
                               f"run later with `prvbench catalogue ingest {result.out_dir}`")
        return None
    result.catalogue = cat.display_url
    return cat, run_id


def _catalogue_finish(cat, run_id: int, result: RunResult, knocks: list,
                      started: float) -> None:
    from analysis.catalogue import RunInfo

    try:
        for a in knocks:
            cat.add_knock(run_id, a, started, result.catalogue_valve)
        v = result.verdict
        cat.finish_run(run_id, RunInfo(result.run_uid, ended=time.time(),
                                       verdict=v.verdict.value, cause=v.cause,
                                       knocks_done=v.done, knocks_planned=v.planned))
    except Exception as e:   # see _catalogue_start
        result.warnings.append(f"catalogue not completed ({type(e).__name__}: {e}); add "
                               f"the run with `prvbench catalogue ingest {result.out_dir}`")
        result.catalogue = None


def _write_run_record(plan: Plan, rig: RigConfig, result: RunResult, started: float,
                      ended: bool = True) -> None:
    """run.json, written whole or not at all (a full disk leaves no half a record that a
    report would then fail to read). ``ended=False``: the record of a run still going
    (analysis.run_record.NOT_ENDED), written at its start and after each case; one that
    cannot be written then stops the run before its next knock (OutputError)."""
    path = result.out_dir / RUN_RECORD
    try:
        with written_then_renamed(path) as part:
            part.write_text(_run_record_text(plan, rig, result, started, ended))
    except OSError as e:
        if ended:
            raise
        raise OutputError(f"{path}: the run's record cannot be written ({e.strerror or e}): "
                          "no knock is fired without it") from e


def _run_record_text(plan: Plan, rig: RigConfig, result: RunResult, started: float,
                     ended: bool = True) -> str:
    known = {
        "run_uid": result.run_uid,
        "valve": {"serial": result.valve[0], "type": result.valve[1]},
        "plan": plan.name, "plan_file": plan.origin,
        "planned": {c.id: c.repetitions for c in plan.cases}, "tolerances": plan.tolerances,
        "rig": rig.name, "backend": rig.backend, "started": started,
        "recordings": [str(p) for p in result.recordings],
        "knocks": [outcome_json(o) for o in result.knocks]}
    if not ended:      # no verdict, no end: what reads it says how it ended is not known
        return json.dumps({**known, "outcome": RUNNING, "end": None}, indent=2)
    return json.dumps({
        **known,
        "verdict": result.verdict.as_dict(),
        "cases": {cid: j.as_dict() for cid, j in result.cases.items()},
        "outcome": result.outcome, "message": result.message,
        "end": {"status": result.end_status, "cause": result.message},
        "exit_code": result.exit_code, "ended": time.time(), "trip": result.trip,
        "warnings": result.warnings, "refused": result.refused,
        "safe_state_error": result.safe_state_error,
        # how the last case's stop was confirmed on the plant: the pump's feedback, and
        # the pressures that read the circuit relieved (None: not read so)
        "pump_stop_seen": result.pump_stop_seen, "relieved": result.relieved,
        "stopped_after_knocks": result.stopped_after}, indent=2)


def _run_cases(plan: Plan, rig: RigConfig, out: Path, auto: str | None,
               params: Parameters | None, live, status, result: RunResult, flag: list,
               force: bool, started: float) -> None:
    plant: dict = {}          # the rig's state from case to case (the oil's temperature)
    for k, pcase in enumerate(plan.cases, 1):
        runner = CaseRun(rig, plan, pcase, out, Prompter(auto), stop_flag=flag,
                         params=params, live=live, status=status, case_no=k,
                         n_cases=len(plan.cases), run_uid=result.run_uid,
                         valve=result.valve, force=force, plant=plant)
        try:
            result.knocks += runner.run()
        except CaseRefusedError as e:     # outputs are safe; the next case runs
            result.refused[pcase.id] = str(e)
        except InterlockTripError as e:
            result.outcome, result.message = "interlock", end_status(e)[1]
            result.trip = {"cause": e.trip.cause, "channel": e.trip.channel,
                           "sample_index": e.trip.sample_index,
                           "safe_state_index": runner.safe_index,
                           "detected_index": e.trip.detected_index,
                           # outputs safe, counted from the chunk that showed the fault
                           "latency_chunks": None if runner.safe_index is None else
                           (runner.safe_index - e.trip.detected_index) / rig.chunk_samples,
                           # ... and from the fault's first sample (includes any hold
                           # time a check needs, e.g. 50 ms for a stuck sensor)
                           "onset_latency_chunks": None if runner.safe_index is None else
                           (runner.safe_index - e.trip.sample_index) / rig.chunk_samples}
            result.end_status = "interlock"
        except RunAbortedError as e:
            result.outcome = {v: k for k, v in EXIT.items()}.get(e.code, "SIGTERM")
            result.end_status, result.message = end_status(e)
        except (RunFailedError, PromptDeclinedError) as e:
            result.outcome = "failed"
            result.end_status, result.message = end_status(e)
        except PrvbenchError as e:   # the run cannot go on: a recording that cannot
            # be written (a full disk), ...; the outputs are safe, what was taken is kept
            result.outcome, result.end_status = "failed", "failed"
            result.message = f"case {pcase.id}: {e}"
        except Exception as e:   # a defect, or a library's error no check foresaw: the
            # loop put the outputs in the safe state and closed the recording; the run
            # still ends with its record and verdict, and the traceback is kept
            result.outcome, result.end_status = "error", "failed"
            result.message = (f"internal error in case {pcase.id}: {type(e).__name__}: "
                              f"{e} (a defect, not the valve: {_keep_traceback(e, out)})")
        finally:
            result.safe_state_error = result.safe_state_error or runner.safe_state_error
            result.pump_stop_seen = runner.pump_stop_seen
            result.relieved = runner.relieved
            result.knocks += [o for o in runner.outcomes if o not in result.knocks]
            result.recordings += [p for p in runner.recordings
                                  if p not in result.recordings]
            # each said once a run, however many cases say it
            result.warnings += [w for w in runner.warnings if w not in result.warnings]
        if result.outcome != "done":
            _say_outputs(status, result)
            break
        if k < len(plan.cases):   # the knocks so far, kept by a record of a run going on
            try:
                _write_run_record(plan, rig, result, started, ended=False)
            except OutputError as e:     # the outputs are safe between cases
                result.outcome, result.end_status, result.message = "failed", "failed", str(e)
                _say_outputs(status, result)
                break


SAFE_STATE_SAID = "outputs are in the safe state (knock released, dump open, pump off)"


def outputs_line(result: RunResult) -> str:
    """What a stopped run's outputs are: safe, or why they could not be written."""
    if result.safe_state_error:         # never claimed safe when it could not be written
        return (f"the outputs could NOT be put in the safe state: {result.safe_state_error}; "
                "check the bench before touching it")
    if not (result.pump_stop_seen or result.relieved):   # written, and nothing read back
        return (f"{SAFE_STATE_SAID} as written; nothing read back confirms it (the warnings "
                "say why): check the bench before touching it")
    return SAFE_STATE_SAID + ("; the pump's feedback says it stopped"
                              if result.pump_stop_seen else "") + (
        f"; the circuit reads relieved ({result.relieved})" if result.relieved else "")


def _say_outputs(status, result: RunResult) -> None:
    """The outputs' state as soon as the run stops, on the status's own line: its
    recordings, .rrd and report take seconds more, and the technician who pressed
    Ctrl-C (or saw a trip) waits for this line first."""
    note = getattr(status, "note", None)
    if note is not None:
        note(f"{outputs_line(result)}; finishing the run's record")


def _keep_traceback(e: BaseException, out: Path) -> str:
    """Where a defect's traceback went: OUT/error.txt, or stderr if that cannot be
    written (the disk that stopped the run may be full)."""
    text = "".join(traceback.format_exception(e))
    log = out / ERROR_LOG
    try:
        log.write_text(text)
        return f"traceback in {log}"
    except OSError as err:
        print(text, file=sys.stderr, end="")
        return f"traceback above; {log} not written: {err.strerror}"


def start_run_rrd(plan: Plan, recordings: list[Path], out: Path, per_knock: bool = False):
    """The run's .rrd begun (:class:`recordings.rerun_export.RunRrdWriter`): each knock's
    capture window as a named recording, written by a worker while the caller goes on."""
    from recordings.rerun_export import RunRrdWriter

    window = (-plan.windows.pre_trigger_s, plan.windows.post_trigger_s)
    return RunRrdWriter(recordings, out, run_name=plan.name, per_knock=per_knock,
                        window=window, cases=[c.id for c in plan.cases])


def finish_run_rrd(plan: Plan, writer) -> Path | None:
    """The run's .rrd finished: its knocks and the Fig.4 / Fig.6 overlay of the plan's
    cases (the report's cross-case figures)."""
    from recordings.rerun_export import OverlayFigure
    from sim.paper import cross_case_figures

    cases = {c.id: {"volume_cm3": c.volume_cm3, "q20_lpm": c.q20_lpm} for c in plan.cases}
    return writer.finish([OverlayFigure(f.name, f.title, labels)
                          for f, labels in cross_case_figures(cases)])


def write_run_rrd(plan: Plan, recordings: list[Path], out: Path,
                  per_knock: bool = False) -> Path | None:
    """The run's .rrd, begun and finished here."""
    with start_run_rrd(plan, recordings, out, per_knock) as writer:
        return finish_run_rrd(plan, writer)


__all__ = ["PreflightError", "RunResult", "finish_run_rrd", "preflight", "prepare_output",
           "run", "start_run_rrd", "write_run_rrd"]
