"""Calibrate twin parameters against recordings (``prvbench calibrate``).

For each recording the twin is started from the measured state before the knock and
knocked at the detected knock time plus a per-recording delay (a nuisance parameter:
the actuator's delay varies from knock to knock). The chosen parameters (in log scale)
and the delays are fitted to p2V, p1 and x around the knock with
``scipy.optimize.least_squares``. Intervals come from the Jacobian and the residual,
with the residual variance inflated for its autocorrelation (AR(1) effective sample
size), since neighbouring samples of a transient are not independent.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from prvbench.errors import PrvbenchError
from recordings import RecordingError
from recordings import open as open_recording
from sim import Case, FastSolver, Parameters, prepare
from sim.fit_paper import FIT_BOUNDS
from sim.parameters import write_fitted_values
from sim.simulation import signals_from

DEFAULT_PARAMS = ("fluid.K", "prv.r_d", "prv.Cd2", "prv.V_A", "relief.b")
GRID_HZ = 10000.0   # every sample of a 10 kS/s rig; higher rates are decimated
WINDOW = (-0.005, 0.10)
SCALES = {"p2v_bar": 1.0, "p1_bar": 1.0, "x_mm": 0.01}     # residual units
DEFAULT_DELAY_S = 0.0015
# Model-error floor per signal (rms): the fast solver's accuracy against the Radau
# reference (tests/benchmarks/twin.py). Residuals that small are not information.
MODEL_FLOOR = {"p2v_bar": 0.03, "p1_bar": 0.01, "x_mm": 0.0005}
# ... and it is not white: it is correlated over the transient's time scale, so it
# counts once per MODEL_CORR_S of data, not once per sample.
MODEL_CORR_S = 0.01
# A residual this many times the measurement noise is structure, not noise.
MODEL_ERROR_RATIO = 3.0


class CalibrationError(PrvbenchError, ValueError):
    """Recordings or parameters unusable for calibration (names the file or parameter)."""


@dataclass
class Target:
    path: str
    case: Case
    t: np.ndarray                  # s from the knock, on the DAQ's own sample instants
    meas: dict[str, np.ndarray]
    delay0: float
    rate_hz: float


@dataclass
class CalibrationResult:
    names: tuple[str, ...]
    values: dict[str, float]
    std: dict[str, float]
    ci95: dict[str, float]
    delays_s: dict[str, float]
    rms: float
    nfev: int
    message: str
    inflation: float = 1.0
    residual_by_signal: dict[str, float] = field(default_factory=dict)
    noise_by_signal: dict[str, float] = field(default_factory=dict)
    model_error: str = ""          # non-empty: the twin does not explain the recordings

    @property
    def explained(self) -> bool:
        return not self.model_error


def load_target(path: str) -> Target:
    try:
        rec = open_recording(path)
    except RecordingError as e:
        raise CalibrationError(str(e)) from None
    det = [e for e in rec.events if e.kind == "knock_detected"]
    if not det:
        raise CalibrationError(f"{path}: no knock_detected event: not a bench knock recording")
    tk = float(det[0].data.get("t_knock_s", det[0].t_s))
    md = rec.metadata.get("prvbench.run", {})
    case = md.get("case", {})
    meas = {}
    t = None
    for name in SCALES:
        key = f"daq/{name}"
        if key not in rec.channels:
            raise CalibrationError(f"{path}: no measured channel {key}")
        ch = rec.channels[key]
        # Every D-th sample on the DAQ's clock: interpolating between samples would
        # smooth the measurement and bias damping-like parameters.
        stride = max(1, round(ch.rate_hz / GRID_HZ))
        tr = ch.t_s - tk
        sel = np.flatnonzero((tr >= WINDOW[0]) & (tr <= WINDOW[1]))[::stride]
        t = tr[sel] if t is None else t
        meas[name] = ch.values[sel]
        rate = ch.rate_hz / stride
    pre = t < 0
    c = Case(volume_cm3=case.get("volume_cm3"), q20_lpm=case.get("q20_lpm"),
             p10_bar=float(np.mean(meas["p1_bar"][pre])),
             p20_bar=float(np.mean(meas["p2v_bar"][pre])))
    rec.close()
    return Target(str(path), c, t, meas, float(md.get("knock_delay_s", DEFAULT_DELAY_S)),
                  rate)


def simulate_target(params: Parameters, tg: Target, delay_s: float) -> dict[str, np.ndarray]:
    _, ss, p, u = prepare(tg.case, params)
    s = FastSolver(p, ss.y, u, float(tg.t[0]), tg.rate_hz)
    s.knock(max(delay_s, float(tg.t[0]) + 1e-6))
    out = s.advance(len(tg.t) - 1)
    y = np.vstack([ss.y[None, :], out.y])
    aux = np.vstack([out.aux[:1], out.aux])
    sig = signals_from(y, aux, p)
    return {k: sig[k] for k in SCALES}


def calibrate(paths: list[str], names: tuple[str, ...] = DEFAULT_PARAMS,
              base: Parameters | None = None, max_nfev: int = 60) -> CalibrationResult:
    from sim import load_parameters

    base = base or load_parameters()
    for n in names:
        if n not in base:
            raise CalibrationError(f"--params: {n}: unknown parameter")
    if not paths:
        raise CalibrationError("no recordings given")
    targets = [load_target(p) for p in paths]
    v0 = np.array([base.si(n) for n in names])
    lo = np.array([math.log(FIT_BOUNDS.get(n, (v * 0.3, v * 3))[0] / v) for n, v in
                   zip(names, v0, strict=True)])
    hi = np.array([math.log(FIT_BOUNDS.get(n, (v * 0.3, v * 3))[1] / v) for n, v in
                   zip(names, v0, strict=True)])
    lo = np.minimum(lo, -0.7)
    hi = np.maximum(hi, 0.7)
    nd = len(targets)
    z0 = np.concatenate([np.zeros(len(names)), [tg.delay0 * 1e3 for tg in targets]])
    lb = np.concatenate([lo, np.zeros(nd)])
    ub = np.concatenate([hi, np.full(nd, 10.0)])

    def params_at(z: np.ndarray) -> Parameters:
        vals = v0 * np.exp(z[: len(names)])
        return base.with_values("fitted", **{n.replace(".", "__"): float(v)
                                             for n, v in zip(names, vals, strict=True)})

    def resid(z: np.ndarray) -> np.ndarray:
        try:
            p = params_at(z)
        except Exception:
            return np.full(sum(len(tg.t) for tg in targets) * len(SCALES), 1e3)
        parts = []
        for i, tg in enumerate(targets):
            sim = simulate_target(p, tg, z[len(names) + i] * 1e-3)
            for k, sc in SCALES.items():
                parts.append((sim[k] - tg.meas[k]) / sc)
        r = np.concatenate(parts)
        return np.where(np.isfinite(r), r, 1e3)

    sol = least_squares(resid, z0, bounds=(lb, ub), x_scale="jac", diff_step=1e-4,
                        ftol=1e-12, xtol=1e-10, gtol=1e-10, max_nfev=max_nfev)
    r = sol.fun
    J = sol.jac
    # Covariance of a weighted least-squares fit: each signal weighted by its own
    # variance (residual + model-error floor), inflated for the residual's lag-1
    # autocorrelation (AR(1) effective sample size).
    rows = {k: [] for k in SCALES}
    off = 0
    for tg in targets:
        for k in SCALES:
            rows[k].append(np.arange(off, off + len(tg.t)))
            off += len(tg.t)
    fisher = np.zeros((len(sol.x), len(sol.x)))
    n_corr = max(1.0, MODEL_CORR_S * targets[0].rate_hz)
    infl = []
    by_sig = {}
    for k, parts in rows.items():
        idx = np.concatenate(parts)
        raw = r[idx] * SCALES[k]
        by_sig[k] = float(np.sqrt(np.mean(raw * raw)))
        var = float(np.mean(raw * raw)) + MODEL_FLOOR[k] ** 2 * n_corr
        Jr = J[idx] * SCALES[k]
        fisher += Jr.T @ Jr / var
        rho = []
        for part in parts:
            seg = r[part]
            if seg.std() > 0:
                rho.append(float(np.corrcoef(seg[:-1], seg[1:])[0, 1]))
        rho_k = float(np.clip(np.mean(rho) if rho else 0.0, 0.0, 0.99))
        infl.append((1 + rho_k) / (1 - rho_k))
    inflation = float(max(infl))
    # Measurement noise from the flat pre-knock window (the first 4 ms: before the
    # knock moves anything): a residual far above it is structure the twin lacks.
    noise = {}
    for k in SCALES:
        seg = [tg.meas[k][tg.t < -0.001] for tg in targets]
        noise[k] = float(np.sqrt(np.mean([np.var(s) for s in seg if s.size > 3] or [0.0])))
    worse = [k for k in ("p2v_bar", "p1_bar") if by_sig[k] > MODEL_ERROR_RATIO *
             max(noise[k], MODEL_FLOOR[k])]
    model_error = "" if not worse else (
        "the twin does not explain these recordings: " + "; ".join(
            f"{k} residual {by_sig[k]:.3g} vs noise {noise[k]:.3g}" for k in worse)
        + ": the fitted values absorb model error and their intervals do not bound the "
          "truth")
    try:
        cov = np.linalg.inv(fisher) * inflation
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(fisher) * inflation
    sd_z = np.sqrt(np.clip(np.diag(cov), 0, None))
    vals = v0 * np.exp(sol.x[: len(names)])
    std = vals * sd_z[: len(names)]
    return CalibrationResult(
        names=tuple(names), values=dict(zip(names, vals.tolist(), strict=True)),
        std=dict(zip(names, std.tolist(), strict=True)),
        ci95={nm: 1.96 * sd for nm, sd in zip(names, std.tolist(), strict=True)},
        delays_s={tg.path: float(sol.x[len(names) + i] * 1e-3)
                  for i, tg in enumerate(targets)},
        rms=float(np.sqrt(np.mean(r * r))), nfev=int(sol.nfev), message=str(sol.message),
        inflation=inflation, residual_by_signal=by_sig, noise_by_signal=noise,
        model_error=model_error)


def write_calibrated(path, base: Parameters, res: CalibrationResult, recordings: list[str]
                     ) -> None:
    from pathlib import Path

    Path(path).write_text(Path(base.origin).read_text(encoding="utf-8"), encoding="utf-8")
    unit = {n: base[n].unit for n in res.names}
    f = {n: base[n].file_value / base[n].value if base[n].value else 1.0 for n in res.names}
    write_fitted_values(path, base, res.values, {
        "command": "prvbench calibrate", "date": dt.date.today().isoformat(),
        "recordings": list(recordings), "parameters": list(res.names),
        "ci95": {n.replace(".", "_"): f"+-{res.ci95[n] * f[n]:.4g} {unit[n]}"
                 for n in res.names},
        "rms_residual": res.rms, "nfev": res.nfev})
