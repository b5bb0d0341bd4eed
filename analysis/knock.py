"""One recording, one knock: load, window on the knock, features of measurement and twin,
comparison. Problems (no knock, truncated file, no twin) become messages, not crashes."""

from __future__ import annotations

import contextlib
import datetime as dt
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from analysis.can_path import can_path_of
from analysis.compare import feature_errors, metric_checks, on_twin_clock, signal_metrics
from analysis.conditions import CONDITIONS_METADATA, oil_at_arm, oil_problem, oil_u95
from analysis.feature_specs import (
    COMPARED_SIGNALS,
    KNOCK_WINDOW_S,
    reading_reach,
    tolerance_signal,
    unfailable_tolerances,
)
from analysis.features import knock_features
from analysis.redundancy import STEADY_BEFORE_S, steady_agreement
from analysis.uncertainty import features_u95
from analysis.verdict import UNREADABLE, Judgement, knock_verdict
from prvbench.files import file_hash
from recordings import RecordingError
from recordings import open as open_recording
from recordings.envelope import envelope
from recordings.schemas import (
    CAN_METADATA,
    END_METADATA,
    RUN_METADATA,
    TWIN_PARAMETERS_METADATA,
)

WINDOW = KNOCK_WINDOW_S
SIGNALS = COMPARED_SIGNALS
PLOT_POINTS_PER_S = 4000.0  # 2000 min/max bins per second: 0.5 ms, finer than the figures
NOTABLE_EVENTS = ("interlock_trip", "fault", "abort", "error", "safe_state", "refused",
                  "prediction_override", "fault_not_fired", "fault_unseen", "sensor_warning",
                  "safe_state_failed")


@dataclass
class KnockAnalysis:
    path: str
    case_id: str = ""
    repetition: int = 0
    run_uid: str = ""                  # which run recorded it ('' if the file does not say)
    case: dict = field(default_factory=dict)
    t_knock_s: float = math.nan
    features: dict = field(default_factory=dict)
    twin_features: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    feature_errors: dict = field(default_factory=dict)
    checks: dict = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    traces: dict = field(default_factory=dict)        # name -> (t_rel, values), measured
    twin_traces: dict = field(default_factory=dict)
    twin_parameters: str = ""
    twin_parameters_hash: str = ""
    end: dict | None = None            # metadata prvbench.end: how the recording ended
    planned: dict[str, int] = field(default_factory=dict)   # case id -> repetitions
    tolerances: dict[str, float] = field(default_factory=dict)  # those applied
    recorded_tolerances: dict = field(default_factory=dict)   # the run's plan's
    prediction: dict = field(default_factory=dict)  # the twin's, before the knock
    source: dict = field(default_factory=dict)   # the run: rig, backend, valve, operator
    # DAQ - CAN gateway before the knock, per redundant signal (analysis.redundancy)
    daq_vs_can: dict[str, dict[str, float]] = field(default_factory=dict)
    # the CAN path's counters over the recording (analysis.can_path)
    can_path: dict[str, int] = field(default_factory=dict)
    # the oil's temperature when the knock was armed (analysis.conditions), degC
    oil_temp_degc: float | None = None
    oil_temp_u95_degc: float = 0.0    # that reading's expanded uncertainty, as the rig said
    sha256: str = ""              # the bytes judged (summary.json names them)
    size_bytes: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems and bool(self.features)

    @property
    def judgement(self) -> Judgement:
        return knock_verdict(self.end, self.problems, {**self.feature_errors, **self.checks})

    @property
    def passed(self) -> bool | None:
        flags = [v["passed"] for v in (*self.feature_errors.values(), *self.checks.values())
                 if v.get("passed") is not None]
        return None if not flags else all(flags)


SIMULATION_SOURCE = "the twin alone (a simulated knock): no rig, no measurement of a valve"


def data_source(md: dict, start_time_ns: int = 0, can: dict | None = None) -> dict:
    """What made a recording, from its metadata: the run, the rig and its backend (and
    what its data are: simulated, replayed or measured), the valve, the operator, and
    the CAN database its frames were decoded with (``can``: metadata prvbench.can)."""
    from drivers.backends import BACKENDS, UNKNOWN_SOURCE

    backend = str(md.get("backend") or "")
    entry = BACKENDS.get(backend)
    valve = md.get("valve") if isinstance(md.get("valve"), dict) else {}
    # `prvbench simulate --mcap` names no rig: it is the twin alone, which it says
    # (kind), not a recording of unknown origin
    simulated = entry is None and md.get("kind") == "simulation"
    started = (dt.datetime.fromtimestamp(start_time_ns / 1e9, dt.UTC)
               .isoformat(timespec="seconds") if start_time_ns else None)
    return {"run_uid": str(md.get("run_uid") or ""), "plan": str(md.get("plan") or ""),
            "rig": str(md.get("rig") or ("no rig: `prvbench simulate`" if simulated else "")),
            "backend": backend or None,
            "data_source": entry.data_source if entry else SIMULATION_SOURCE if simulated
            else UNKNOWN_SOURCE,
            "measures_a_valve": bool(entry and entry.measures_a_valve),
            "replay_file": md.get("replay_file"),
            "valve_serial": str(valve.get("serial") or ""),
            "valve_type": str(valve.get("type") or ""),
            "operator": str(md.get("operator") or ""), "started": started,
            "certificates": certificates(md) if entry and entry.measures_a_valve else [],
            "can_database": ({"name": str(can.get("dbc_attachment") or ""),
                              "sha256": str(can.get("dbc_sha256") or "")}
                             if isinstance(can, dict) and can.get("dbc_sha256") else None)}


def _certificates(md: dict) -> list:
    """The recording's calibrations as certificates (drivers.calibration_due), a
    channel's unit from the metadata, else from its name (``..._v``: volts)."""
    from drivers.calibration_due import Certificate

    cals = md.get("calibrations") if isinstance(md.get("calibrations"), dict) else {}
    out = []
    for name, cal in cals.items():
        cal = cal if isinstance(cal, dict) else {}
        unit = str(cal.get("unit") or ("V" if str(name).endswith("_v") else name))
        out.append(Certificate(str(name), unit, str(cal.get("serial") or ""),
                               cal.get("date") or "", cal.get("due") or ""))
    return out


def certificates(md: dict) -> list[dict]:
    """Each transducer's calibration certificate as the recording holds it, with the due
    date the traceability rule applies (drivers.calibration_due)."""
    from drivers.calibration_due import due_date
    from drivers.errors import ConfigError

    out = []
    for c in _certificates(md):
        if not c.is_transducer:
            continue
        try:
            due = due_date(c.date, c.due)
        except ConfigError:           # an unreadable date: a problem of its own already
            due = None
        out.append({"channel": c.channel, "serial": c.serial, "date": str(c.date),
                    "due": due.isoformat() if due else ""})
    return out


def untraceable_signals(md: dict, start_time_ns: int) -> list[str]:
    """On a rig that measures a valve, a problem for each transducer whose certificate
    (the recording's metadata) was not valid on the recording's date: such a knock's
    readings are not traceable, so never a PASS. Simulated and replayed data carry no
    certificate to keep."""
    from drivers.backends import BACKENDS
    from drivers.calibration_due import traceability_problems

    entry = BACKENDS.get(str(md.get("backend") or ""))
    if entry is None or not entry.measures_a_valve:
        return []
    certs = _certificates(md)
    if not certs:
        return ["no calibration certificates recorded: the readings cannot be shown "
                "traceable"]
    if not start_time_ns:
        return ["the recording's date is unknown: its calibrations cannot be shown valid"]
    on = dt.datetime.fromtimestamp(start_time_ns / 1e9, dt.UTC).date()
    return traceability_problems(certs, on)


def clipped_signals(meas: dict, calibrations) -> list[str]:
    """A problem for each measured signal that reaches the end of its readable range in
    the knock window (the recording's calibration and input range, less the rail margin):
    there the ADC clipped it, so its peak and the features from it are the range's end.
    A recording without calibrations (older, or written elsewhere) is not checked."""
    from drivers.calibration import RAIL_MARGIN_V, readable_range

    out: list[str] = []
    cals = calibrations if isinstance(calibrations, dict) else {}
    for name, ch in meas.items():
        cal = cals.get(name)
        if ch is None or not len(ch) or not isinstance(cal, dict):
            continue
        try:
            lo, hi = readable_range(cal["coeffs"], cal["range_v"])
        except (KeyError, TypeError, ValueError, IndexError):
            out.append(f"metadata calibrations.{name} has no usable coeffs and range_v: "
                       f"whether {name} was clipped is unknown")
            continue
        n_hi = int(np.count_nonzero(ch.values > hi))
        n_lo = int(np.count_nonzero(ch.values < lo))
        if n_hi or n_lo:
            end, n, value = ("top", n_hi, hi) if n_hi >= n_lo else ("bottom", n_lo, lo)
            where = cal.get("physical_channel") or "its input"
            out.append(f"{name} clipped: {n} samples of the knock window at the {end} of "
                       f"its readable range ({value:.4g} {ch.unit}; {where} within "
                       f"{RAIL_MARGIN_V:g} V of its range's end): its peak and features "
                       "are the range's end, not the valve's")
    return out


def nonfinite_signals(chans: dict, whose: str = "measured") -> list[str]:
    """A problem for each signal with samples in the knock window that are not finite
    (NaN, inf): no DAQ reads one, so the file was damaged or written by something else,
    and a feature or an error taken over them is no measurement."""
    out = []
    for name, ch in chans.items():
        if ch is None or not len(ch):
            continue
        bad = int(np.count_nonzero(~np.isfinite(ch.values)))
        if bad:
            out.append(f"{whose} {name}: {bad} of {len(ch)} samples in the knock window are "
                       "not finite (NaN or inf): it cannot be judged")
    return out


def unjudged_tolerances(tolerances: dict, calibrations) -> list[str]:
    """A problem for each tolerance no reading of this recording could fail: a time as
    long as the knock window, a signal's as wide as its calibration reads (a recording
    whose plan was edited, or a tolerance given to the report): a knock passed on it
    was never judged, so it is never a PASS."""
    from drivers.calibration import readable_range

    reach = {}
    for name, cal in (calibrations if isinstance(calibrations, dict) else {}).items():
        with contextlib.suppress(KeyError, TypeError, ValueError, IndexError):
            reach[name] = reading_reach(name, *readable_range(cal["coeffs"], cal["range_v"]),
                                        str(cal.get("unit", "")),
                                        "the recording's calibration over its input range")
    return [f"tolerance {line}: the knock is not judged on it"
            for line in unfailable_tolerances(tolerances, reach)]


def missing_signals(chans: dict, tolerances: dict, whose: str = "measured") -> list[str]:
    """A problem for each signal the plan's tolerances are judged on that the knock window
    lacks (no channel, no samples, or not on p2V's sample clock): a tolerance that cannot
    be evaluated is not met, so a recording without the spool's LVDT is never a PASS on
    its pressures alone."""
    needs: dict[str, list[str]] = {}
    for name in tolerances:
        needs.setdefault(tolerance_signal(name), []).append(name)
    ref = chans.get("p2v_bar")
    out = []
    for sig, names in needs.items():
        ch = chans.get(sig)
        if ch is None or not len(ch):
            why = f"no {whose} {sig} in the knock window"
        elif ref is not None and len(ch) != len(ref):
            why = (f"{whose} {sig} has {len(ch)} samples in the knock window, p2v_bar "
                   f"{len(ref)}: not on one sample clock")
        else:
            continue
        out.append(f"{why}: the plan's tolerance{'s' if len(names) > 1 else ''} "
                   f"{', '.join(names)} cannot be judged")
    return out


def noise_bursts(events, t_knock_s: float, window: tuple[float, float] = WINDOW
                 ) -> list[str]:
    """A problem for each noise burst the bench recorded (events ``sensor_warning``, from
    its start to its end or the recording's) that overlaps the knock window: the bench
    saw the data there were not the valve's, so the features are not either."""
    out: list[str] = []
    open_: dict = {}
    spans: list = []
    for e in events:
        if e.kind != "sensor_warning":
            continue
        ch = e.data.get("channel", "?")
        if e.data.get("phase", "start") == "start":
            open_[ch] = e
        elif ch in open_:
            spans.append((open_.pop(ch), e.t_s))
    spans += [(e, float("inf")) for e in open_.values()]
    lo, hi = t_knock_s + window[0], t_knock_s + window[1]
    for start, end in spans:
        if start.t_s <= hi and end >= lo:
            out.append(f"{start.message} from t = {1e3 * (start.t_s - t_knock_s):+.1f} ms: a "
                       f"noise burst on {start.data.get('channel', '?')} in the knock window "
                       "(the bench recorded it): the features there are not the valve's")
    return out


def window_gap(meas, t_knock_s: float, window: tuple[float, float] = WINDOW,
               why: str = "the final pressure and the settling time cannot be measured on "
                          "it") -> str | None:
    """Where the measurement does not cover ``window`` around the knock (a capture
    shorter than the window, a recording cut short), or None: the final pressure and the
    settling time are defined on the whole window, and on less they are other quantities."""
    if meas is None or not len(meas):
        return f"no samples in the knock window ({1e3 * window[0]:+.0f} .. " \
               f"{1e3 * window[1]:+.0f} ms)"
    slack = 2.0 / meas.rate_hz
    t0, t1 = float(meas.t_s[0]) - t_knock_s, float(meas.t_s[-1]) - t_knock_s
    if t0 <= window[0] + slack and t1 >= window[1] - slack:
        return None
    return (f"the recording covers t = {1e3 * t0:+.1f} .. {1e3 * t1:+.1f} ms around the knock, "
            f"not the knock window ({1e3 * window[0]:+.0f} .. {1e3 * window[1]:+.0f} ms): "
            f"{why}")


def twin_gaps(twin, meas, t_knock_s: float) -> str | None:
    """What of the measured knock window the twin's trace of a signal does not cover (it
    stopped, fell behind or lost samples), or None: judged on part of the knock, a
    comparison could PASS what the rest would fail."""
    if twin is None or meas is None or not len(meas):
        return None
    m0, m1 = float(meas.t_s[0]), float(meas.t_s[-1])
    if not len(twin):
        return f"no twin samples of {meas.name} in the knock window"
    slack = 2.0 / twin.rate_hz
    ts, idx = twin.t_s, twin.index
    missing = [(m0, float(ts[0]))] if ts[0] > m0 + slack else []
    missing += [(float(ts[i]), float(ts[i + 1])) for i in np.flatnonzero(np.diff(idx) > 1)]
    if ts[-1] < m1 - slack:
        missing.append((float(ts[-1]), m1))
    if not missing:
        return None
    lost = sum(b - a for a, b in missing)
    return (f"the twin's {meas.name} misses {1e3 * lost:.1f} ms of the {1e3 * (m1 - m0):.1f} "
            f"ms knock window (first from t = {1e3 * (missing[0][0] - t_knock_s):+.1f} ms): "
            "the comparison would judge part of the knock")


def _samples(ch):
    """A channel with samples in the knock window, or None (absent, or none there)."""
    return ch if ch is not None and len(ch) else None


def _overlap_mm(twin_md: dict) -> float:
    """The PRV overlap l0 (mm) that defines relief mode: from the twin parameters the
    recording carries, else the shipped parameter file."""
    for p in twin_md.get("parameters", []) or []:
        if p.get("name") == "prv.l0":
            from sim.units import UNITS

            return float(p["value"]) * UNITS[p["unit"]][1] * 1e3
    from sim import load_parameters

    return load_parameters().si("prv.l0") * 1e3


def _content_hash(parameters) -> str:
    """Short hash of the twin parameters' content (names, values, units), so a report
    names a parameter set without an install path."""
    import hashlib
    import json

    if not parameters:
        return ""
    text = json.dumps([[p.get("name"), p.get("value"), p.get("unit")] for p in parameters])
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _decimate(t: np.ndarray, y: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """A plot trace: a min/max envelope of PLOT_POINTS_PER_S (peaks exact), float32, so
    a report of thousands of knocks holds ~20 kB per trace pair, not the samples."""
    te, ye = envelope(np.asarray(t, np.float64), np.asarray(y), PLOT_POINTS_PER_S)
    return te.astype(np.float32), ye.astype(np.float32)


def _daq_vs_can(rec, t_knock_s: float, win: dict, can_rows: list[dict], cals
                ) -> dict[str, dict[str, float]]:
    """DAQ against the gateway's redundant readings before the knock (steady state),
    both from the knock window already read (``win``, ``can_rows``), with the drift
    tolerance the interlock used (from ``cals``, the recorded calibrations)."""
    from drivers.health import drift_tolerance_of

    can = rec.redundant_readings(SIGNALS, can_rows)
    daq = {s: (ch.t_s, ch.values) for s in SIGNALS
           if s in can and (ch := win.get(f"daq/{s}")) is not None}
    tolerances = {}
    for s in daq:
        cal = cals.get(s) if isinstance(cals, dict) else None
        with contextlib.suppress(TypeError, ValueError, KeyError):   # a foreign file: none
            tolerances[s] = drift_tolerance_of(cal["coeffs"], tuple(cal["range_v"]))
    return steady_agreement(daq, can, t_knock_s, tolerances)


def analyse(path: str | Path, tolerances: dict[str, float] | None = None,
            settle_band: float = 0.05) -> KnockAnalysis:
    """Analyse one recording; never raises for a bad file (see ``problems``)."""
    a = KnockAnalysis(str(path))
    with contextlib.suppress(OSError):   # an unreadable file: said by open_recording
        a.sha256, a.size_bytes = file_hash(path), Path(path).stat().st_size
    try:
        rec = open_recording(path)
    except RecordingError as e:
        a.problems.append(f"{UNREADABLE}: {e}")
        return a
    try:
        md = rec.metadata.get(RUN_METADATA, {})
        a.case_id = str(md.get("case_id", md.get("case_label", Path(path).stem)))
        a.repetition = int(md.get("repetition", 0) or 0)
        a.run_uid = str(md.get("run_uid", "") or "")
        a.source = data_source(md, rec.start_time_ns, rec.metadata.get(CAN_METADATA))
        a.case = md.get("case", {}) if isinstance(md.get("case"), dict) else {}
        tol = dict(md.get("tolerances", {}) or {})
        a.recorded_tolerances = dict(tol)
        tol.update(tolerances or {})
        a.tolerances = tol
        tw = rec.metadata.get(TWIN_PARAMETERS_METADATA, {})
        a.twin_parameters = Path(str(tw.get("origin", ""))).name
        a.twin_parameters_hash = _content_hash(tw.get("parameters"))
        meta = rec.metadata
        end = meta.get(END_METADATA)
        a.end = end if isinstance(end, dict) else None
        a.can_path = can_path_of(meta)
        measured = meta.get(CONDITIONS_METADATA)
        a.oil_temp_degc = oil_at_arm(measured)
        a.oil_temp_u95_degc = oil_u95(measured)
        if problem := oil_problem(md.get("conditions"), measured):
            a.problems.append(problem)
        planned = md.get("planned_cases")
        if isinstance(planned, dict):
            a.planned = {str(k): int(v) for k, v in planned.items()}
        a.events = [{"kind": e.kind, "t_s": e.t_s, "message": e.message, "data": e.data}
                    for e in rec.events if e.kind in NOTABLE_EVENTS]
        for e in rec.events:      # the predictive interlock: predicted, then measured
            if e.kind in ("prediction", "prediction_check", "refused"):
                a.prediction.update(e.data)
        det = [e for e in rec.events if e.kind == "knock_detected"] or \
            [e for e in rec.events if e.kind == "knock_fired" and md.get("kind") == "simulation"]
        if not det:
            a.problems.append("no knock in this recording (no knock_detected event): "
                              "features and comparison skipped")
            return a
        tk = float(det[0].data.get("t_knock_s", det[0].t_s))
        a.t_knock_s = tk
        # the samples after the bench's stop (pump off, dump open) are the shutdown's,
        # not the knock's: a capture that ended before the window is measured as short
        stop = min((e.t_s for e in rec.events if e.kind == "safe_state" and e.t_s > tk),
                   default=math.inf)
        win, can_rows = rec.read_window_with_can(
            tk + WINDOW[0], min(tk + WINDOW[1], stop),
            (tk + STEADY_BEFORE_S[0], tk + STEADY_BEFORE_S[1]))
        meas = {s: _samples(win.get(f"daq/{s}")) for s in SIGNALS}
        if meas["p2v_bar"] is None or meas["p1_bar"] is None:
            a.problems.append("no measured p1/p2V channels in the knock window")
            return a
        if len(meas["p1_bar"]) != len(meas["p2v_bar"]):
            a.problems.append(f"measured p1_bar has {len(meas['p1_bar'])} samples in the "
                              f"knock window, p2v_bar {len(meas['p2v_bar'])}: not on one "
                              "sample clock, the features cannot be computed")
            return a
        if gap := window_gap(meas["p2v_bar"], tk):
            a.problems.append(gap)
        a.problems += nonfinite_signals(meas) + missing_signals(meas, tol)
        a.problems += noise_bursts(rec.events, tk)
        # a clipped signal's peak is the range's end, not the valve's: never a PASS
        a.problems += clipped_signals(meas, md.get("calibrations"))
        a.problems += unjudged_tolerances(tol, md.get("calibrations"))
        a.problems += untraceable_signals(md, rec.start_time_ns)
        a.daq_vs_can = _daq_vs_can(rec, tk, win, can_rows, md.get("calibrations"))
        rate = meas["p2v_bar"].rate_hz
        t = meas["p2v_bar"].t_s - tk
        l0 = _overlap_mm(rec.metadata.get(TWIN_PARAMETERS_METADATA, {}))
        p20 = a.case.get("p20_bar")
        x = meas["x_mm"].values if meas["x_mm"] is not None and len(meas["x_mm"]) == len(t) \
            else None
        with np.errstate(invalid="ignore"):     # NaN samples: a problem above already
            a.features = knock_features(t, meas["p1_bar"].values, meas["p2v_bar"].values, x,
                                        x_after_s=(meas["x_mm"].offset_s -
                                                   meas["p2v_bar"].offset_s)
                                        if x is not None else 0.0,
                                        rate_hz=rate, l0_mm=l0, p20_bar=p20,
                                        settle_band=settle_band)
        for s, ch in meas.items():
            if ch is not None:
                a.traces[s] = _decimate(ch.t_s - tk, ch.values, rate)
        twin_channels = {s: win.get(f"twin/{s}") for s in SIGNALS}
        twin = {s: _samples(ch) for s, ch in twin_channels.items()}
        if twin["p2v_bar"] is None:
            a.problems.append("no twin signals in this recording: comparison skipped")
            return a
        a.problems += nonfinite_signals(twin, "twin") + missing_signals(twin, tol, "twin")
        if twin["p1_bar"] is None or len(twin["p1_bar"]) != len(twin["p2v_bar"]):
            a.problems.append("the twin's p1_bar is missing or not on its p2v_bar's sample "
                              "clock: the twin's features cannot be computed")
            return a
        # the twin's signals are written together: the first one with a gap says it (a
        # channel present with no samples here is all gap)
        if gap := next(filter(None, (twin_gaps(twin_channels[s], meas[s], tk)
                                     for s in SIGNALS)), None):
            a.problems.append(gap)
        tw_rate = twin["p2v_bar"].rate_hz
        tt = twin["p2v_bar"].t_s - tk
        tx = twin["x_mm"].values if twin["x_mm"] is not None and \
            len(twin["x_mm"]) == len(tt) else None
        with np.errstate(invalid="ignore"):
            a.twin_features = knock_features(tt, twin["p1_bar"].values,
                                             twin["p2v_bar"].values, tx, rate_hz=tw_rate,
                                             l0_mm=l0, p20_bar=p20, settle_band=settle_band)
        for s, ch in twin.items():
            if ch is None or meas[s] is None:
                continue
            tm = meas[s].t_s - tk
            tw_t = ch.t_s - tk
            inside = (tw_t >= tm[0]) & (tw_t <= tm[-1])
            m_on = on_twin_clock(tm, meas[s].values, tw_t[inside])
            a.metrics[s] = signal_metrics(m_on, ch.values[inside])
            a.twin_traces[s] = _decimate(tw_t, ch.values, tw_rate)
        a.feature_errors = feature_errors(a.features, a.twin_features, tol,
                                          features_u95(a.features, md, rate))
        a.checks = metric_checks(a.metrics, tol)
    except RecordingError as e:
        a.problems.append(f"{UNREADABLE}: {e}")
    except Exception as e:   # a file no check above foresaw: one knock's FAIL, not a crash
        a.problems.append(f"the analysis could not judge this recording ({type(e).__name__}: "
                          f"{e}); please report it with the file")
    finally:
        rec.close()
    return a


def by_valve(ks: list[KnockAnalysis]) -> dict[str, list[KnockAnalysis]]:
    """A case's knocks per valve measured (its catalogue serial: ``sim:A-1`` for a
    simulated one; "not named" for a run that named none), in the order first met."""
    from analysis.catalogue.store import catalogue_serial

    out: dict[str, list[KnockAnalysis]] = {}
    for k in ks:
        src = k.source or {}
        serial = catalogue_serial(src.get("valve_serial") or "", src.get("backend"))
        out.setdefault(serial or "not named", []).append(k)
    return out
