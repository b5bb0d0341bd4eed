"""``bench.run``: a whole test plan on a rig, for the CLI, automation and notebooks.

Returns where everything went and how it ended; never leaves an output energised.
Exit codes (the CLI's): 0 done, 2 bad plan/config, 3 interlock trip, 4 procedure
failure, 130 SIGINT, 143 SIGTERM.
"""

from __future__ import annotations

import gc
import json
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

from bench.interlocks import InterlockTripError
from bench.loop import CaseRun, KnockOutcome, RunAbortedError, RunFailedError, outcome_json
from bench.plan import Plan, load_plan
from bench.prompts import PromptDeclinedError, Prompter
from drivers.config import RigConfig, load_rig_config
from sim import Parameters

SWITCH_INTERVAL_S = 0.0001
EXIT = {"done": 0, "interlock": 3, "failed": 4, "SIGINT": 130, "SIGTERM": 143}


@dataclass
class RunResult:
    outcome: str                    # done | interlock | failed | SIGINT | SIGTERM
    message: str
    out_dir: Path
    recordings: list[Path] = field(default_factory=list)
    knocks: list[KnockOutcome] = field(default_factory=list)
    rrd: Path | None = None
    report: Path | None = None
    trip: dict | None = None

    @property
    def exit_code(self) -> int:
        return EXIT[self.outcome]


class _Signals:
    """SIGINT/SIGTERM set a flag the loop checks every chunk (main thread only)."""

    def __init__(self, flag: list):
        self.flag = flag
        self.old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if not self.flag:
            self.flag.append((f"stopped by {name}", EXIT[name]))

    def __exit__(self, *exc):
        for sig, h in self.old.items():
            signal.signal(sig, h)


def run(plan: Plan | str | Path = "fig4", rig: RigConfig | str | Path = "sim",
        out_dir: str | Path = "prvbench-out", *, speed: str | None = None,
        yes: bool = False, live=None, params: Parameters | None = None,
        status=None, report: bool = True, rrd: bool = True) -> RunResult:
    plan = plan if isinstance(plan, Plan) else load_plan(plan)
    rig = rig if isinstance(rig, RigConfig) else load_rig_config(rig)
    if speed is not None:
        if speed not in ("realtime", "max"):
            raise ValueError(f"speed must be 'realtime' or 'max', got {speed!r}")
        if rig.backend != "sim":
            raise ValueError("--speed applies to the simulated rig only")
        rig = rig.with_sim(speed=speed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    auto = "yes (auto: --yes)" if yes else ("yes (auto: simulated rig)"
                                            if rig.backend == "sim" else None)
    result = RunResult("done", "", out)
    # The consumers (recorder, twin, CAN reader) are Python threads: with the default
    # 5 ms GIL switch interval a busy consumer can hold the loop for half a chunk.
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # A full (generation 2) garbage collection pauses every thread for tens of ms: freeze
    # what exists after set-up and keep full collections out of the acquisition.
    old_gc = gc.get_threshold()
    gc.collect()
    gc.freeze()
    gc.set_threshold(old_gc[0], old_gc[1], 1_000_000)
    try:
        _run_cases(plan, rig, out, auto, params, live, status, result)
    finally:
        sys.setswitchinterval(old_switch)
        gc.set_threshold(*old_gc)
        gc.unfreeze()
        gc.collect()
    if result.outcome == "done":
        result.message = f"{len(result.knocks)} knocks in {len(plan.cases)} cases"
    (out / "run.json").write_text(json.dumps({
        "outcome": result.outcome, "message": result.message, "plan": plan.name,
        "rig": rig.name, "recordings": [str(p) for p in result.recordings],
        "knocks": [outcome_json(o) for o in result.knocks], "trip": result.trip}, indent=2))
    if rrd and result.recordings:
        result.rrd = write_run_rrd(result.recordings, out / f"{plan.name}.rrd")
    if report and result.recordings:
        try:
            from analysis.report import write_report

            result.report = write_report(result.recordings, out / "report", plan=plan)
        except ImportError:
            result.report = None
    return result


def _run_cases(plan: Plan, rig: RigConfig, out: Path, auto: str | None,
               params: Parameters | None, live, status, result: RunResult) -> None:
    flag: list = []
    with _Signals(flag):
        for k, pcase in enumerate(plan.cases, 1):
            runner = CaseRun(rig, plan, pcase, out, Prompter(auto), stop_flag=flag,
                             params=params, live=live, status=status, case_no=k,
                             n_cases=len(plan.cases))
            try:
                result.knocks += runner.run()
            except InterlockTripError as e:
                result.outcome, result.message = "interlock", str(e)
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
            except RunAbortedError as e:
                result.outcome = "SIGINT" if e.code == 130 else "SIGTERM"
                result.message = str(e)
            except (RunFailedError, PromptDeclinedError) as e:
                result.outcome, result.message = "failed", str(e)
            finally:
                result.knocks += [o for o in runner.outcomes if o not in result.knocks]
                # only this run's files: an output folder may hold older runs
                result.recordings += [p for p in runner.recordings
                                      if p not in result.recordings]
            if result.outcome != "done":
                break


def write_run_rrd(recordings: list[Path], out: Path) -> Path:
    """One .rrd per recording, merged into one file for the whole run."""
    from recordings import open as open_recording
    from recordings.rerun_export import rerun_cli, to_rrd

    parts = []
    for p in recordings:
        try:
            parts.append(to_rrd(open_recording(p), p.with_suffix(".rrd")))
        except Exception:  # a damaged recording is reported by analysis, not here
            continue
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    with open(out, "wb") as fh:
        r = subprocess.run([rerun_cli(), "rrd", "merge", *map(str, parts)], stdout=fh,
                           stderr=subprocess.PIPE, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"rerun rrd merge failed: {r.stderr.decode(errors='replace')}")
    return out


__all__ = ["RunResult", "run", "write_run_rrd"]
