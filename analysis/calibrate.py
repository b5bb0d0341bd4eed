"""Calibrate twin parameters against recordings (``prvbench calibrate``).

For each recording the twin starts from a fitted pre-knock state (p10, p20: the
pre-knock mean is only where the fit starts, since its noise moves parameters such as
``relief.b``) and is knocked at the detected knock plus a fitted per-recording delay
(the actuator's delay varies from knock to knock). The twin's signals pass through a
model of each transducer before they meet the measurement: its datasheet response
(bandwidth fitted within the datasheet's tolerance) and the gain and offset left after
its calibration certificate (fitted within the certificate's uncertainty, which enters
as a prior). The chosen parameters (in log scale) and these nuisances are fitted by
``scipy.optimize.least_squares`` with an analytic block structure in the Jacobian
(a recording's own nuisances move only its rows; the transducer terms need no new
simulation).

Intervals come from a sandwich covariance with a Newey-West (Bartlett) estimate of the
residuals' long-run variance, per recording and signal: whatever the twin leaves
unexplained (model error) is correlated over the transient's time scale, and it widens
the intervals by as much as the residuals show, instead of a fixed floor. The white
noise level (from the residuals' first differences) and the model error above it are
reported per signal; model error well above the noise is flagged.
"""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from analysis.conditions import CONDITIONS_METADATA, oil_at_arm
from prvbench.errors import PrvbenchError
from recordings import RecordingError
from recordings import open as open_recording
from recordings.schemas import END_METADATA, RUN_METADATA
from sim import Case, FastSolver, Parameters, prepare
from sim.fit_paper import FIT_BOUNDS
from sim.fluid import in_oil
from sim.parameters import write_fitted_values
from sim.simulation import signals_from
from sim.solvers.fast import PRECISE
from sim.units import from_si

DEFAULT_PARAMS = ("fluid.K", "prv.r_d", "prv.Cd2", "prv.V_A", "relief.b")
GRID_HZ = 10000.0   # every sample of a 10 kS/s rig; higher rates are decimated
WINDOW = (-0.005, 0.10)
SIGNALS = ("p2v_bar", "p1_bar", "x_mm")
SCALES = {"p2v_bar": 1.0, "p1_bar": 1.0, "x_mm": 0.01}     # first-pass residual units
DEFAULT_DELAY_S = 0.0015
# Finite-difference steps: log parameters, delay (ms), pre-knock pressures (bar), and
# the transducer terms (relative gain, offset in the signal's unit, log bandwidth).
STEP = {"param": 1e-4, "delay": 1e-3, "state": 1e-3, "gain": 1e-4, "offset": 1e-3,
        "bandwidth": 1e-3}
# A residual this many times the white measurement noise is structure, not noise.
MODEL_ERROR_RATIO = 3.0
# A transducer term beyond this many sigmas of its datasheet is named in the warning.
PRIOR_SIGMA_LIMIT = 3.0
# Autocorrelation below which the residual counts as decorrelated; the Newey-West lag
# is a few times the lag where that happens.
ACF_DECORRELATED = 0.1
HAC_LAG_FACTOR = 3


class CalibrationError(PrvbenchError, ValueError):
    """Recordings or parameters unusable for calibration (names the file or parameter)."""


@dataclass(frozen=True)
class Transducer:
    """A channel's datasheet as the recording states it, in the signal's unit."""

    key: str                  # signal and serial: one transducer across recordings
    gain_u95: float = 0.0
    offset_u95: float = 0.0
    bandwidth_hz: float = 0.0
    order: int = 1
    damping: float = 0.7
    bandwidth_u95: float = 0.0

    def terms(self) -> list[tuple[str, float]]:
        """The nuisance terms this transducer adds, each with its prior's sigma."""
        out = []
        if self.gain_u95 > 0:
            out.append(("gain", self.gain_u95 / 2))
        if self.offset_u95 > 0:
            out.append(("offset", self.offset_u95 / 2))
        if self.bandwidth_hz > 0 and self.bandwidth_u95 > 0:
            out.append(("bandwidth", math.log1p(self.bandwidth_u95) / 2))
        return out


@dataclass
class Target:
    path: str
    case: Case
    t: np.ndarray                  # s from the knock, on the DAQ's own sample instants
    meas: dict[str, np.ndarray]
    delay0: float
    rate_hz: float
    transducers: dict[str, Transducer] = field(default_factory=dict)
    # each signal's samples were taken this much after ``t`` (a multiplexed ADC's scan)
    offsets_s: dict[str, float] = field(default_factory=dict)
    # the oil the knock was fired in (metadata prvbench.conditions; None: not recorded,
    # taken as the parameter file's): each candidate is simulated in it, so the fitted
    # values are the file's, at its reference temperature
    oil_temp_degc: float | None = None
    # the fitted samples' digest: one knock, however many files hold it (a copy, a
    # converted recording), is fitted once
    samples_sha256: str = ""
    # the valve measured, as the catalogue files it (``sim:R900-0001`` when simulated;
    # "": the recording does not name it): a fitted twin is that valve's
    valve: str = ""
    backend: str = ""              # the rig's (metadata prvbench.run), for a --valve


@dataclass
class CalibrationResult:
    names: tuple[str, ...]
    values: dict[str, float]
    std: dict[str, float]
    ci95: dict[str, float]
    delays_s: dict[str, float]
    rms: float                     # residual rms in units of the white noise
    nfev: int
    message: str
    inflation: float = 1.0         # largest interval / white-noise-only interval
    residual_by_signal: dict[str, float] = field(default_factory=dict)
    noise_by_signal: dict[str, float] = field(default_factory=dict)
    model_error_by_signal: dict[str, float] = field(default_factory=dict)
    pre_knock: dict[str, dict[str, float]] = field(default_factory=dict)  # p10/p20, +-95 %
    transducers: dict[str, dict[str, float]] = field(default_factory=dict)
    model_error: str = ""          # non-empty: the twin does not explain the recordings
    # the valves the recordings measured (catalogue serials, sorted; "" for one not
    # named and given no --valve)
    valves: tuple[str, ...] = ()

    @property
    def explained(self) -> bool:
        return not self.model_error


def _transducers(md: dict, path: str) -> dict[str, Transducer]:
    """The datasheets of the calibrated signals (ideal when the recording has none)."""
    from analysis.uncertainty import datasheet

    cals = md.get("calibrations", {})
    out = {}
    for name in SIGNALS:
        cal = cals.get(name, {})
        try:
            t = datasheet(md, name)       # one reading of a datasheet (the report's too)
            out[name] = Transducer(
                key=f"{name} {cal.get('serial', '') or path}", gain_u95=t["gain_u95"],
                offset_u95=t["offset_u95"], bandwidth_hz=t["bandwidth_hz"],
                order=t["order"], damping=t["damping"], bandwidth_u95=t["bandwidth_u95"])
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{path}: metadata transducers.{name}: {e}") from None
    return out


def load_target(path: str) -> Target:
    try:
        rec = open_recording(path)
    except RecordingError as e:
        raise CalibrationError(str(e)) from None
    try:
        return _target(rec, path)
    finally:
        rec.close()


def _target(rec, path: str) -> Target:
    from analysis.knock import (
        clipped_signals,
        noise_bursts,
        nonfinite_signals,
        untraceable_signals,
        window_gap,
    )
    from analysis.verdict import END_VERDICT, Verdict

    det = [e for e in rec.events if e.kind == "knock_detected"]
    if not det:
        raise CalibrationError(f"{path}: no knock_detected event: not a bench knock recording")
    tk = float(det[0].data.get("t_knock_s", det[0].t_s))
    md = rec.metadata.get(RUN_METADATA, {})
    # only whole, unclipped knocks: a fit to a cut-off or clipped trace would bend the
    # parameters to the range's end or to half a transient
    end = rec.metadata.get(END_METADATA)
    status = end.get("status") if isinstance(end, dict) else None
    if status is None or END_VERDICT.get(status, Verdict.INCOMPLETE) is not None:
        how = "has no end record" if status is None else \
            f"ended early ({status}: {end.get('cause') or status})"
        raise CalibrationError(f"{path}: the recording {how}: calibrate on whole knocks only")
    case = md.get("case", {})
    missing = [f"daq/{name}" for name in SIGNALS if f"daq/{name}" not in rec.channels]
    if missing:
        raise CalibrationError(f"{path}: no measured channel {missing[0]}")
    win = rec.read_window(tk + WINDOW[0], tk + WINDOW[1])
    chans = {name: win.get(f"daq/{name}") for name in SIGNALS}
    gap = window_gap(chans["p2v_bar"], tk, WINDOW, "the fit needs all of it")
    empty = [f"no measured {n} in the knock window" for n, ch in chans.items()
             if ch is None or not len(ch)]
    # ... and measured traceably, through no noise burst the bench saw: a fit takes a
    # burst's noise or an uncalibrated transducer's error into the valve's parameters
    bad = ([gap] if gap else []) + empty + nonfinite_signals(chans) + \
        clipped_signals(chans, md.get("calibrations")) + \
        untraceable_signals(md, rec.start_time_ns) + noise_bursts(rec.events, tk, WINDOW)
    if bad:
        raise CalibrationError(f"{path}: {bad[0]}")
    meas = {}
    t = None
    for name in SIGNALS:
        ch = chans[name]
        # Every D-th sample on the DAQ's clock: interpolating between samples would
        # smooth the measurement and bias damping-like parameters.
        stride = max(1, round(ch.rate_hz / GRID_HZ))
        tr = ch.index / ch.rate_hz - tk     # the sample clock's ticks (offsets below)
        sel = np.flatnonzero((tr >= WINDOW[0]) & (tr <= WINDOW[1]))[::stride]
        t = tr[sel] if t is None else t
        meas[name] = np.asarray(ch.values[sel], dtype=float)
        rate = ch.rate_hz / stride
    offsets = {name: chans[name].offset_s for name in SIGNALS if chans[name].offset_s}
    pre = t < 0
    c = Case(volume_cm3=case.get("volume_cm3"), q20_lpm=case.get("q20_lpm"),
             p10_bar=float(np.mean(meas["p1_bar"][pre])),
             p20_bar=float(np.mean(meas["p2v_bar"][pre])))
    digest = hashlib.sha256(b"".join(meas[n].tobytes() for n in SIGNALS)).hexdigest()
    return Target(str(path), c, t, meas, float(md.get("knock_delay_s", DEFAULT_DELAY_S)),
                  rate, _transducers(md, str(path)), offsets,
                  oil_at_arm(rec.metadata.get(CONDITIONS_METADATA)), digest,
                  valve_measured(md), str(md.get("backend") or ""))


def calibrated_valves(params: Parameters | None) -> list[str]:
    """The valves a parameter file ``prvbench calibrate`` wrote was fitted to (its
    ``[fit] valves``, catalogue serials); [] for any other (the shipped twin, the paper
    fit, a calibration from before files named their valves): a valve type's twin."""
    fit = (params.meta.get("fit") if params is not None else None) or {}
    if fit.get("command") != "prvbench calibrate":
        return []
    return [v for v in fit.get("valves", []) if isinstance(v, str) and v]


def valve_measured(md: dict) -> str:
    """The valve a recording measured (its metadata prvbench.run), as the catalogue
    files it: ``sim:R900-0001`` when simulated; "": none named."""
    from analysis.catalogue.store import catalogue_serial

    named = md.get("valve") if isinstance(md.get("valve"), dict) else {}
    return catalogue_serial(str(named.get("serial") or ""), md.get("backend"))


def _valves(targets: list[Target], valve: str, base: Parameters) -> tuple[str, ...]:
    """The valve each knock measured, ``valve`` (``--valve``, as the catalogue names it
    on the knock's rig: a simulated valve's serial in its backend's name space) for a
    recording that names none. Refused, before the fit: a ``valve`` a recording
    contradicts, and a ``base`` calibrated on another valve than theirs (its values not
    refitted would be that valve's, filed as this one's)."""
    from analysis.catalogue.store import catalogue_serial

    out = []
    for tg in targets:
        named = catalogue_serial(valve, tg.backend) if valve else ""
        if named and tg.valve and tg.valve != named:
            raise CalibrationError(f"--valve {valve}: {tg.path} measured valve {tg.valve}; a "
                                   "calibration is of the valve its recordings measured "
                                   "(leave out --valve)")
        out.append(tg.valve or named)
    if of := calibrated_valves(base):
        other = next(((tg, v) for tg, v in zip(targets, out, strict=True)
                      if v and v not in of), None)
        if other is not None:
            raise CalibrationError(
                f"--base {base.origin}: a twin calibrated on valve {', '.join(of)}; "
                f"{other[0].path} measured valve {other[1]}: the values not fitted now "
                "would be the other valve's; start from the shipped twin (no --base) or "
                "this valve's own calibration")
    return tuple(sorted(set(out)))


def _each_knock_once(targets: list[Target]) -> None:
    """A knock fitted twice counts as two independent measurements: the intervals
    shrink by sqrt(2) with no new information. Refused, naming both files."""
    import os

    first: dict[str, Target] = {}
    for tg in targets:
        was = first.setdefault(tg.samples_sha256, tg)
        if was is tg:
            continue
        try:
            same = os.path.samefile(was.path, tg.path)
        except OSError:
            same = False
        how = "given twice" if same else f"the same knock as {was.path} (a copy: the same " \
            "samples)"
        raise CalibrationError(f"{tg.path}: {how}; give each knock once (a knock fitted "
                               "twice would narrow the intervals with no new information)")


def simulate_target(params: Parameters, tg: Target, delay_s: float,
                    case: Case | None = None) -> dict[str, np.ndarray]:
    """The twin's true signals on the target's samples (no transducer applied): each
    signal at the moment its samples were taken (``tg.offsets_s`` after the sample
    clock's tick; linear between the twin's samples, one simulated past the last), in the
    oil the knock was fired in."""
    if tg.oil_temp_degc is not None:
        params = in_oil(params, tg.oil_temp_degc)
    _, ss, p, u = prepare(case or tg.case, params)
    s = FastSolver(p, ss.y, u, float(tg.t[0]), tg.rate_hz, **PRECISE)
    s.knock(max(delay_s, float(tg.t[0]) + 1e-6))
    n = len(tg.t)
    out = s.advance(n if tg.offsets_s else n - 1)
    y = np.vstack([ss.y[None, :], out.y])
    aux = np.vstack([out.aux[:1], out.aux])
    sig = signals_from(y, aux, p)
    if not tg.offsets_s:
        return {k: sig[k] for k in SIGNALS}
    grid = np.arange(n + 1, dtype=float)
    return {k: sig[k][:n] if not tg.offsets_s.get(k) else
            np.interp(grid[:n] + tg.offsets_s[k] * tg.rate_hz, grid, sig[k]) for k in SIGNALS}


def through_transducer(x: np.ndarray, tr: Transducer, rate_hz: float, gain: float = 0.0,
                       offset: float = 0.0, log_bw: float = 0.0) -> np.ndarray:
    """What the transducer reads for the true signal ``x``: its response (the same
    discretisation as the simulated rig's, started settled), then gain and offset."""
    if tr.bandwidth_hz > 0:
        from drivers.transducer_response import respond

        b, a, zi = _response(tr.bandwidth_hz * math.exp(log_bw), tr.order, tr.damping,
                             rate_hz)
        x, _ = respond(b, a, x, zi * x[0])
    return x * (1.0 + gain) + offset


@functools.lru_cache(maxsize=256)
def _response(bandwidth_hz: float, order: int, damping: float, rate_hz: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The discrete response and its settled state, kept: a fit asks for the same few
    thousands of times (scipy's bilinear took 2/3 of a calibration's time)."""
    from drivers.config import TransducerSpec
    from drivers.transducer_response import settled_state, transducer_filter

    sheet = TransducerSpec(bandwidth_hz=bandwidth_hz, order=order, damping=damping)
    b, a = transducer_filter(sheet, rate_hz)
    return b, a, settled_state(b, a)


class _Problem:
    """The parameter vector's layout, the model and its block-structured Jacobian."""

    def __init__(self, targets: list[Target], names: tuple[str, ...], base: Parameters,
                 hold_transducers: bool = False):
        self.targets, self.names, self.base = targets, names, base
        self.v0 = np.array([base.si(n) for n in names])
        self.ng = len(names)
        self.local0 = self.ng                       # per target: delay_ms, dp10, dp20
        self.sensor0 = self.ng + 3 * len(targets)
        terms: dict[tuple[str, str], float] = {}
        for tg in [] if hold_transducers else targets:
            for tr in tg.transducers.values():
                for term, sigma in tr.terms():
                    terms.setdefault((tr.key, term), sigma)
        self.sensor_terms = list(terms)
        self.prior_sigma = np.array(list(terms.values()))
        self.size = self.sensor0 + len(self.sensor_terms)
        self.weights = dict(SCALES)
        self.nfev = 0
        # (z, the twin's signals per recording) of the last residual: the Jacobian at the
        # same z starts from them (they do not depend on the weights)
        self._cache: tuple[np.ndarray, list[dict[str, np.ndarray]]] | None = None

    # -- layout ---------------------------------------------------------------------
    def start(self) -> np.ndarray:
        z = np.zeros(self.size)
        for i, tg in enumerate(self.targets):
            z[self.local0 + 3 * i] = tg.delay0 * 1e3
        return z

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.full(self.size, -np.inf), np.full(self.size, np.inf)
        for j, (n, v) in enumerate(zip(self.names, self.v0, strict=True)):
            b = FIT_BOUNDS.get(n, (v * 0.3, v * 3))
            lo[j] = min(math.log(b[0] / v), -0.7)
            hi[j] = max(math.log(b[1] / v), 0.7)
        for i in range(len(self.targets)):
            lo[self.local0 + 3 * i], hi[self.local0 + 3 * i] = 0.0, 10.0
            for m in (1, 2):
                lo[self.local0 + 3 * i + m], hi[self.local0 + 3 * i + m] = -5.0, 5.0
        for j, sigma in enumerate(self.prior_sigma):
            lo[self.sensor0 + j], hi[self.sensor0 + j] = -6 * sigma, 6 * sigma
        return lo, hi

    def kind(self, col: int) -> str:
        if col < self.ng:
            return "param"
        if col < self.sensor0:
            return ("delay", "state", "state")[(col - self.local0) % 3]
        return self.sensor_terms[col - self.sensor0][1]

    def params_at(self, z: np.ndarray) -> Parameters:
        vals = self.v0 * np.exp(z[: self.ng])
        return self.base.with_values("fitted", **{n.replace(".", "__"): float(v)
                                                  for n, v in zip(self.names, vals,
                                                                  strict=True)})

    # -- model ----------------------------------------------------------------------
    def raw(self, z: np.ndarray, i: int, params: Parameters) -> dict[str, np.ndarray]:
        tg = self.targets[i]
        d, dp10, dp20 = z[self.local0 + 3 * i: self.local0 + 3 * i + 3]
        case = Case(volume_cm3=tg.case.volume_cm3, q20_lpm=tg.case.q20_lpm,
                    p10_bar=tg.case.p10_bar + dp10, p20_bar=tg.case.p20_bar + dp20)
        self.nfev += 1
        return simulate_target(params, tg, d * 1e-3, case)

    def rows(self, z: np.ndarray, i: int, raw: dict[str, np.ndarray]) -> np.ndarray:
        tg = self.targets[i]
        s = dict(zip(self.sensor_terms, z[self.sensor0:], strict=True))
        parts = []
        for k in SIGNALS:
            tr = tg.transducers.get(k) or Transducer(key=k)
            m = through_transducer(raw[k], tr, tg.rate_hz, s.get((tr.key, "gain"), 0.0),
                                   s.get((tr.key, "offset"), 0.0),
                                   s.get((tr.key, "bandwidth"), 0.0))
            parts.append((m - tg.meas[k]) / self.weights[k])
        r = np.concatenate(parts)
        return np.where(np.isfinite(r), r, 1e3)

    def priors(self, z: np.ndarray) -> np.ndarray:
        return z[self.sensor0:] / self.prior_sigma

    def residual(self, z: np.ndarray) -> np.ndarray:
        try:
            p = self.params_at(z)
        except Exception:
            return np.full(self.n_rows(), 1e3)
        raws = [self.raw(z, i, p) for i in range(len(self.targets))]
        self._cache = (z.copy(), raws)
        return np.concatenate([self.rows(z, i, r) for i, r in enumerate(raws)]
                              + [self.priors(z)])

    def n_rows(self) -> int:
        return sum(len(tg.t) for tg in self.targets) * len(SIGNALS) + len(self.sensor_terms)

    def segments(self) -> list[tuple[int, str, slice]]:
        """(target, signal, rows) of every recording's signal."""
        out, off = [], 0
        for i, tg in enumerate(self.targets):
            for k in SIGNALS:
                out.append((i, k, slice(off, off + len(tg.t))))
                off += len(tg.t)
        return out

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        """Forward differences, by block: a global parameter re-simulates every
        recording, a recording's delay or pre-knock state only its own, a transducer
        term re-filters the cached simulation."""
        if self._cache is None or not np.array_equal(self._cache[0], z):
            self.residual(z)
        raws = self._cache[1]
        p = self.params_at(z)
        base = [self.rows(z, i, r) for i, r in enumerate(raws)]
        offs = np.cumsum([0] + [len(b) for b in base])
        nd = offs[-1]
        J = np.zeros((self.n_rows(), self.size))
        for col in range(self.size):
            kind = self.kind(col)
            h = STEP[kind] * max(1.0, abs(z[col]))
            zc = z.copy()
            zc[col] += h
            if kind == "param":
                try:
                    pc = self.params_at(zc)
                except Exception:
                    continue
                for i in range(len(self.targets)):
                    J[offs[i]:offs[i + 1], col] = (self.rows(zc, i, self.raw(zc, i, pc))
                                                   - base[i]) / h
            elif col < self.sensor0:
                i = (col - self.local0) // 3
                J[offs[i]:offs[i + 1], col] = (self.rows(zc, i, self.raw(zc, i, p))
                                               - base[i]) / h
            else:
                for i in range(len(self.targets)):
                    J[offs[i]:offs[i + 1], col] = (self.rows(zc, i, raws[i]) - base[i]) / h
                J[nd + col - self.sensor0, col] = 1.0 / self.prior_sigma[col - self.sensor0]
        return J


def _first_difference_noise(r: np.ndarray) -> float:
    """White-noise rms of a residual from its first differences (a smooth model error
    hardly differences; white noise doubles its variance)."""
    d = np.diff(r)
    return float(np.sqrt(np.mean(d * d) / 2)) if d.size else 0.0


def _hac_lag(r: np.ndarray) -> int:
    """Newey-West lag: a few times the lag at which the residual decorrelates."""
    n = r.size
    x = r - r.mean()
    var = float(x @ x)
    if n < 8 or var <= 0:
        return 0
    max_lag = n // 3
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[: max_lag + 1] / var
    below = np.flatnonzero(acf < ACF_DECORRELATED)
    first = int(below[0]) if below.size else max_lag
    return int(min(max_lag, HAC_LAG_FACTOR * max(first, 1)))


def _long_run_meat(G: np.ndarray, lag: int) -> np.ndarray:
    """Newey-West estimate of sum_t,s g_t g_s^T with Bartlett weights up to ``lag``."""
    S = G.T @ G
    for k in range(1, lag + 1):
        C = G[k:].T @ G[:-k]
        S += (1.0 - k / (lag + 1)) * (C + C.T)
    return S


def check_names(names: tuple[str, ...], base: Parameters) -> None:
    """Each parameter to fit named once and known to ``base``: a name given twice was
    fitted as two free parameters of one value (a singular problem, filed as a fit of
    both); a misspelt one is named with the closest."""
    from prvbench.schema import closest

    if not names:
        raise CalibrationError("--params: no parameter to fit")
    seen: set[str] = set()
    for n in names:
        if not n.strip():
            raise CalibrationError(f"--params: an empty name in {','.join(names)!r} (a comma "
                                   "too many?)")
        if n in seen:
            raise CalibrationError(f"--params: {n}: given twice")
        seen.add(n)
        if n not in base:
            near = closest(n, list(base))
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise CalibrationError(f"--params: {n}: unknown parameter{hint}")


def calibrate(paths: list[str], names: tuple[str, ...] = DEFAULT_PARAMS,
              base: Parameters | None = None, max_nfev: int = 60,
              progress: Callable[[str], None] | None = None,
              valve: str = "") -> CalibrationResult:
    """Fit ``names`` to the recordings ``paths``; ``progress`` hears what stage it is at
    (a fit of many recordings takes tens of seconds); ``valve``: the serial of the valve
    they measured where they name none (``--valve``)."""
    from sim import load_parameters

    base = base or load_parameters()
    check_names(names, base)
    if not paths:
        raise CalibrationError("no recordings given")
    targets = [load_target(p) for p in paths]
    _each_knock_once(targets)
    valves = _valves(targets, valve, base)
    say = progress or (lambda _msg: None)
    res, bent = _fit(targets, tuple(names), base, max_nfev, say)
    if res.model_error and bent:
        # The twin lacks something and the fit bent the transducers beyond their
        # certificates to cover it: hold them at their datasheets instead, so model
        # error is not reported as a faulty sensor.
        say("the twin does not explain the recordings: refitting with the transducers "
            "held at their datasheets")
        res, _ = _fit(targets, tuple(names), base, max_nfev, say, held_because=bent)
    res.valves = valves
    return res


def _fit(targets: list[Target], names: tuple[str, ...], base: Parameters, max_nfev: int,
         say: Callable[[str], None], held_because: list[str] | None = None
         ) -> tuple[CalibrationResult, list[str]]:
    """One calibration; also the transducer terms found beyond their datasheets.
    ``held_because``: what a free fit did to the transducers, which are then held."""
    prob = _Problem(targets, names, base, hold_transducers=held_because is not None)
    lb, ub = prob.bounds()
    z = prob.start()
    opts = dict(bounds=(lb, ub), x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10,
                max_nfev=max_nfev)
    # Pass 1 in fixed units; pass 2 weights each signal by its own white-noise level
    # (the efficient weighting, and the units the covariance below is stated in).
    say(f"{len(targets)} recording(s), {prob.ng} parameter(s) + {prob.size - prob.ng} "
        f"nuisance terms: first pass")
    sol = least_squares(prob.residual, z, jac=prob.jacobian, **opts)
    noise = {}
    for k in SIGNALS:
        segs = [sol.fun[sl] * SCALES[k] for _, kk, sl in prob.segments() if kk == k]
        noise[k] = float(np.sqrt(np.mean([_first_difference_noise(s) ** 2 for s in segs])))
        prob.weights[k] = max(noise[k], 1e-9 * SCALES[k])
    say(f"second pass, weighted by each signal's noise ({prob.nfev} simulations so far)")
    sol = least_squares(prob.residual, sol.x, jac=prob.jacobian, **opts)
    r, J = sol.fun, sol.jac          # evaluated by prob.jacobian at sol.x
    nd = r.size - len(prob.sensor_terms)
    # Sandwich covariance: bread from the Jacobian in white-noise units (and the
    # priors), meat from each recording's signal's long-run residual variance, so the
    # model error the residuals show widens the intervals (and white noise alone gives
    # the textbook covariance).
    Jp = J[nd:]
    bread = J[:nd].T @ J[:nd] + Jp.T @ Jp
    meat = Jp.T @ Jp
    by_sig, model_err = {}, {}
    for k in SIGNALS:
        raw_all = []
        for _, kk, sl in prob.segments():
            if kk != k:
                continue
            meat += _long_run_meat(J[sl] * r[sl, None], _hac_lag(r[sl]))
            raw_all.append(r[sl] * prob.weights[k])
        raw = np.concatenate(raw_all)
        by_sig[k] = float(np.sqrt(np.mean(raw * raw)))
        model_err[k] = float(np.sqrt(max(by_sig[k] ** 2 - noise[k] ** 2, 0.0)))
    try:
        binv = np.linalg.inv(bread)
    except np.linalg.LinAlgError:
        binv = np.linalg.pinv(bread)
    cov = binv @ meat @ binv
    var_naive = np.clip(np.diag(binv), 1e-300, None)
    sd_z = np.sqrt(np.clip(np.diag(cov), 0, None))
    inflation = float(np.sqrt(np.max(np.diag(cov)[: prob.ng] / var_naive[: prob.ng])))
    worse = [k for k in ("p2v_bar", "p1_bar") if by_sig[k] > MODEL_ERROR_RATIO * noise[k]]
    # a transducer term far outside its certificate is the fit bending the sensor to
    # cover what the twin lacks
    bent = [f"{key} {term} at {z_prior:+.1f} sigma of its datasheet"
            for (key, term), z_prior in zip(prob.sensor_terms, prob.priors(sol.x),
                                            strict=True)
            if abs(z_prior) > PRIOR_SIGMA_LIMIT]
    model_error = "" if not worse else (
        "the twin does not explain these recordings: " + "; ".join(
            f"{k} residual {by_sig[k]:.3g} vs noise {noise[k]:.3g} (model error "
            f"{model_err[k]:.3g})" for k in worse)
        + ("; a free fit put " + "; ".join(held_because) + ", so the transducers are "
           "held at their datasheets" if held_because else "")
        + ": the fitted values absorb model error; their intervals are widened by the "
          "residuals' correlation but may not bound the truth")
    vals = prob.v0 * np.exp(sol.x[: prob.ng])
    std = vals * sd_z[: prob.ng]
    pre = {}
    for i, tg in enumerate(targets):
        j = prob.local0 + 3 * i
        pre[tg.path] = {"p10_bar": tg.case.p10_bar + float(sol.x[j + 1]),
                        "p10_ci95_bar": 1.96 * float(sd_z[j + 1]),
                        "p20_bar": tg.case.p20_bar + float(sol.x[j + 2]),
                        "p20_ci95_bar": 1.96 * float(sd_z[j + 2])}
    sensors: dict[str, dict[str, float]] = {}
    for j, (key, term) in enumerate(prob.sensor_terms):
        c = prob.sensor0 + j
        sensors.setdefault(key, {})[term] = float(sol.x[c])
        sensors[key][f"{term}_ci95"] = 1.96 * float(sd_z[c])
    return CalibrationResult(
        names=tuple(names), values=dict(zip(names, vals.tolist(), strict=True)),
        std=dict(zip(names, std.tolist(), strict=True)),
        ci95={nm: 1.96 * sd for nm, sd in zip(names, std.tolist(), strict=True)},
        delays_s={tg.path: float(sol.x[prob.local0 + 3 * i] * 1e-3)
                  for i, tg in enumerate(targets)},
        rms=float(np.sqrt(np.mean(r[:nd] * r[:nd]))), nfev=prob.nfev,
        message=str(sol.message), inflation=inflation, residual_by_signal=by_sig,
        noise_by_signal=noise, model_error_by_signal=model_err, pre_knock=pre,
        transducers=sensors, model_error=model_error), bent


def write_calibrated(path, base: Parameters, res: CalibrationResult, recordings: list[str]
                     ) -> None:
    """The base file with the fitted values and a ``[fit]`` table naming the recordings
    and the valve(s) they measured: ``prvbench run --params`` refuses the file for
    another valve (``bench.run.check_twin_for_valve``)."""
    from pathlib import Path

    Path(path).write_text(Path(base.origin).read_text(encoding="utf-8"), encoding="utf-8")
    unit = {n: base[n].unit for n in res.names}
    write_fitted_values(path, base, res.values, {
        "command": "prvbench calibrate", "date": dt.date.today().isoformat(),
        "recordings": list(recordings), "parameters": list(res.names),
        "valves": list(res.valves),
        "ci95": {n.replace(".", "_"): f"+-{from_si(res.ci95[n], unit[n]):.4g} {unit[n]}"
                 for n in res.names},
        "rms_residual": res.rms, "nfev": res.nfev})
