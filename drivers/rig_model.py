"""The simulated Fig.2 rig: the twin's fast solver with the rig's own "true" physics,
transducers with real non-idealities, the knock actuator, the pump, and faults.

What is modelled and what is not:
  * Transient physics: the twin's circuit with the rig's own "true" parameters: the
    nominal file perturbed by a seeded relative spread (unknown deviations), and, with
    ``sim.world = "rig"`` (the default), effects the twin does not have at all, each of a
    plausible magnitude (:data:`RIG_WORLD`): spool friction (Coulomb and viscous),
    entrained air, the oil's temperature (ISO VG 46 viscosity, taken again each time the
    oil has moved OIL_STEP_DEGC while the knock line is quiet, so the damping orifice and
    the pipes drift with it; the oil warms while the pump runs,
    ``sim.oil_warming_degc_per_min``, up to the cooler's thermostat,
    ``sim.oil_cooler_degc``, and goes on from case to case; the gateway reports it), and
    valve-to-valve scatter of the notch geometry and the spring rate, seeded by the
    valve's serial (``sim.valve_serial``). ``world = "twin"`` leaves them out: a rig whose
    structure matches the twin's, for calibration tests.
  * Transducers: first- or second-order dynamics (a pressure transducer's resonance,
    an LVDT's demodulation filter), gain and offset error, white noise, the ADC's
    range clipping and quantisation at the declared product's resolution (USB-6009:
    13 bits over +-10 V in RSE); the voltages pass through the same calibration path as
    a real rig's.
  * The knock actuator: the knock line starts the directional valve's closing after a
    seeded delay and jitter.
  * Pump start and stop are *not* simulated by the twin (a start from an empty circuit
    cavitates, outside the fast solver's envelope): the transducers follow a first-order
    rise to the solved operating point (tau 20 ms) and a first-order decay on stop;
    the twin runs from the operating point once the rise has settled.
"""

from __future__ import annotations

import heapq
import itertools
import math
import zlib
from dataclasses import dataclass, replace

import numpy as np

from drivers.config import FaultConfig, RigConfig
from drivers.daq import DO_HIGH_V
from drivers.errors import ConfigError
from drivers.fault_kinds import FAULT_KINDS, Wire
from drivers.transducer_response import respond, settled_state, transducer_filter
from sim import Case, FastSolver, ParameterError, Parameters, load_parameters, prepare
from sim.simulation import signals_from
from sim.solvers.fast import PRECISE

PERTURBED = ("fluid.K", "prv.m", "prv.r_d", "prv.Cd2", "prv.V_A", "relief.b", "prv.theta2")
RISE_TAU_S = 0.02
RISE_SETTLE_S = 10 * RISE_TAU_S   # then the twin takes over (residual rise < 1e-4)
STOP_TAU_S = 0.1
REOPEN_RAMP_S = 0.05
MAX_TWIN_RATE = 20_000.0
OIL_STEP_DEGC = 0.5    # the valve's physics are taken again once the oil moved this much
QUIET_S = 0.25         # ... and the knock line has been low this long (no transient)


def adc_bits(config: RigConfig, ch) -> int:
    """The ADC resolution of a channel: ``sim.adc_bits`` if set, else the product's."""
    if config.sim.adc_bits is not None:
        return config.sim.adc_bits
    if config.product is None:
        return 16
    from drivers.products import PRODUCTS, resolution_bits

    return resolution_bits(PRODUCTS[config.product], ch.terminal)


_INSTANCES = itertools.count()
# What the rig has that the twin leaves out, with plausible magnitudes (sim.world = "rig").
RIG_WORLD = {
    "prv.F_coulomb": 1.0,          # N: a 10 mm spool in clean oil, 0.5-3 N
    "prv.b_friction": 7.5,         # N s/m at 40 C: clearance film mu pi d L / h, 30 mm, 5 um
    "fluid.air_fraction": 0.002,   # well-deaerated hydraulic oil, 0.1-1 %
}
SCATTER = {"prv.a": 0.03, "prv.b": 0.03, "prv.c": 0.02}   # valve to valve, relative sd


def true_world(params: Parameters, config: RigConfig,
               oil_temp_degc: float | None = None) -> Parameters:
    """The rig's true parameters: seeded deviations, then (world "rig") the effects the
    twin does not have, the valve's own scatter and the oil's temperature (``oil_temp_degc``,
    default the run's starting ``sim.oil_temp_degc``)."""
    sim = config.sim
    p = perturbed_parameters(params, sim.seed, sim.perturbation, sim.perturbed)
    if sim.true_parameters:      # a named true value replaces the seeded deviation
        p = p.with_values("rig-true", **{
            k.replace(".", "__"): params.si(k) * f for k, f in sim.true_parameters.items()})
    if sim.world == "rig":       # scatter and temperature act on top, as on a real valve
        p = _rig_effects(p, sim, sim.oil_temp_degc if oil_temp_degc is None
                         else oil_temp_degc)
    return p


def _rig_effects(p: Parameters, sim, oil_temp_degc: float) -> Parameters:
    from sim.fluid import in_oil

    rng = np.random.default_rng(zlib.crc32(sim.valve_serial.encode()))
    vals = {name: value for name, value in RIG_WORLD.items()}
    for name, sd in SCATTER.items():
        vals[name] = p.si(name) * (1.0 + sd * float(np.clip(rng.standard_normal(), -3, 3)))
    p = p.with_values("rig-true", **{k.replace(".", "__"): v for k, v in vals.items()})
    return in_oil(p, oil_temp_degc, "rig-true")


def perturbed_parameters(params: Parameters, seed: int, spread: float,
                         names: tuple[str, ...] = PERTURBED) -> Parameters:
    """The rig's "true" parameters: nominal x (1 + spread N(0,1)), seeded, clipped to 3 sigma."""
    rng = np.random.default_rng(seed)
    vals = {}
    for name in names or PERTURBED:
        f = 1.0 + spread * float(np.clip(rng.standard_normal(), -3, 3))
        vals[name.replace(".", "__")] = params.si(name) * f
    return params.with_values("rig-true", **vals)


@dataclass
class KnockRecord:
    """When the knock line rose (sample index) and when the valve really started closing."""

    line_index: int           # the first sample of the knock line that reads it high
    valve_t_s: float | None   # None when the actuator did not fire (fault)
    line_t_s: float = math.nan   # when the line really rose (s; between two samples)


class RigModel:
    """Produces the rig's transducer voltages sample by sample on its own clock."""

    def __init__(self, config: RigConfig, case: Case | None = None,
                 oil_temp_degc: float | None = None):
        self.config = config
        self.case = case or Case()
        self.rate = config.rate_hz
        self.nominal = load_parameters()    # the shipped design, never the twin's --params
        if config.sim.q20_error_lpm:      # the flow regulator set off the case's q20
            from sim.units import LPM

            q20 = self.case.q20_lpm           # None: the parameter file's
            if q20 is None:
                q20 = self.nominal.si("prv.q20") / LPM
            self.case = replace(self.case, q20_lpm=q20 + config.sim.q20_error_lpm)
        # the oil's temperature goes on from case to case (the backend hands it over);
        # the valve's physics follow it (_follow_oil), the gateway reports it
        self.oil_temp_degc = config.sim.oil_temp_degc if oil_temp_degc is None \
            else oil_temp_degc
        if config.sim.world == "twin":      # the twin's own oil, as its world is the twin's
            from sim.fluid import REFERENCE_DEGC

            self.oil_temp_degc = REFERENCE_DEGC
        self._prepare(self.oil_temp_degc)
        self.decim = max(1, math.ceil(self.rate / MAX_TWIN_RATE - 1e-9))
        self.twin_rate = self.rate / self.decim
        # noise and actuator jitter independent per case (and per repetition: the draws
        # go on), so two recordings never share a noise draw
        case_key = zlib.crc32(repr(self.case).encode())
        # and per run: a rerun of a case is not the same draw (unless sim.noise_run
        # pins it)
        k = next(_INSTANCES) if config.sim.noise_run is None else config.sim.noise_run
        self._rng = np.random.default_rng([config.sim.seed, 1000, case_key, k])
        self._knock_rng = np.random.default_rng([config.sim.seed, 2000, case_key, k])
        self.draw_key = (config.sim.seed, case_key, k)   # for other parts' own streams
        self.mode = "idle"
        self._line_index = -(2 ** 62)      # the knock line's last change (sample)
        self._mode_index = 0
        self._from_values: dict[str, float] = {}
        self.dump = False
        self.knock_line = False
        self.knocks: list[KnockRecord] = []
        self._solver: FastSolver | None = None
        self._run_index = 0
        self._prev: tuple[float, dict[str, float]] | None = None
        self.last_true: dict[str, float] = self._idle_values()
        self.chunk_true: dict[str, np.ndarray] = {}
        nch = len(config.channels)
        self._zi = [None] * nch
        self._filters = [transducer_filter(c.sensor, self.rate) for c in config.channels]
        # each transducer fault's own state and noise draws, by its index
        self._fault_state: dict[int, tuple[dict[str, float], np.random.Generator]] = {}
        self.faults_fired: set[int] = set()
        # welded contacts from before the case: the motor runs whatever the outputs say
        self.pump_on = self.fault_active("pump_welded", 0.0) is not None
        self._pending: list[tuple[int, int, str, bool, float]] = []
        # each channel's conversion after the sample clock, in samples (a multiplexed
        # ADC's scan: drivers.daq.DAQBackend.sample_offsets_s; set by the backend)
        self.shift = {c.name: 0.0 for c in config.channels}
        self._seq = 0
        self._lsb = [(c.max_v - c.min_v) / 2 ** adc_bits(config, c) for c in config.channels]

    def _prepare(self, oil_temp_degc: float) -> None:
        """The rig's true parameters and operating point in oil at ``oil_temp_degc``."""
        self._params_oil_degc = oil_temp_degc
        try:
            self.true_params = true_world(self.nominal, self.config, oil_temp_degc)
            self.derived, self.steady, self._p, self._u = prepare(self.case,
                                                                  self.true_params)
        except ParameterError as e:     # cold oil: the PRV's losses leave no operating point
            raise ConfigError(f"{self.config.origin}: sim.oil_temp_degc: the simulated valve "
                              f"cannot be modelled in oil at {oil_temp_degc:.1f} C ({e}); "
                              "start the simulated rig's oil warmer (about 20 C or more "
                              "for the shipped valve)") from None
        first = signals_from(self.steady.y[None, :], np.zeros((1, 4)), self._p)
        self.op_point = {k: float(v[0]) for k, v in first.items()}
        self.op_point["q2_lpm"] = self.derived.q20 * 6e4

    def _follow_oil(self, k0: int) -> None:
        """The valve's physics follow the oil: once it has moved OIL_STEP_DEGC since the
        parameters were taken, they are taken again and the plant restarts from its new
        operating point, only while the knock line has been low for QUIET_S (never
        inside a knock's transient; a step of hundredths of a bar in the pipe losses)."""
        if self.mode != "running" or self.knock_line or \
                abs(self.oil_temp_degc - self._params_oil_degc) < OIL_STEP_DEGC or \
                (k0 - self._line_index) / self.rate < QUIET_S:
            return          # (a world-twin rig's oil never moves: _warm_oil)
        self._prepare(self.oil_temp_degc)
        self._start_twin(k0)

    # -- inputs: scheduled at the sample where they take effect ------------------------
    def schedule(self, line: str, state: bool, index: int, at: float | None = None) -> None:
        """An output change that reaches the rig at sample ``index`` (DO latency applied
        by the caller); applied in sample order while producing. ``at``: when it really
        happens, in samples (between two; the knock line's loop-back and the valve take
        it), else ``index``."""
        self._seq += 1
        heapq.heappush(self._pending, (int(index), self._seq, line, bool(state),
                                       float(index if at is None else at)))

    def line_index(self, at: float) -> int:
        """The first sample of the knock line's input that sees a change at ``at``
        (samples): its conversion comes ``shift`` after the sample clock."""
        name = next((c.name for c in self.config.channels if c.signal == "knock_line_v"),
                    None)
        return math.ceil(at - (self.shift.get(name, 0.0) if name else 0.0) - 1e-9)

    def _apply_due(self, index: int) -> None:
        while self._pending and self._pending[0][0] <= index:
            _, _, line, state, at = heapq.heappop(self._pending)
            if line == "knock":     # a change due before this sample acts now
                self.set_knock_line(state, index, at)
            else:
                {"pump": self.set_pump, "dump": self.set_dump}[line](state, index)

    def _next_event(self, after: int) -> int | None:
        return self._pending[0][0] if self._pending and self._pending[0][0] > after else None

    def set_pump(self, on: bool, index: int) -> None:
        if on and not self.pump_on and not self.dump:
            self._enter("starting", index)
        elif not on and self.pump_on:
            if self.fault_active("pump_welded", index / self.rate):
                return       # welded contacts: the motor runs on whatever is written
            self._enter("stopping", index)
        self.pump_on = bool(on)

    def set_dump(self, on: bool, index: int) -> None:
        if on and self.fault_active("dump_stuck", index / self.rate):
            return           # its solenoid does not pull: the dump stays closed
        if on and not self.dump and self.mode in ("starting", "running"):
            self._enter("stopping", index)
        self.dump = bool(on)
        if not on and self.pump_on and self.mode in ("idle", "stopping"):
            self._enter("starting", index)

    def set_knock_line(self, high: bool, index: int, at: float | None = None) -> None:
        if not high and self.knock_line and self.fault_active("knock_stuck_on",
                                                               index / self.rate):
            return           # its relay's contacts welded: the line stays high
        t_line = (index if at is None else at) / self.rate    # the edge, between samples
        if high and not self.knock_line and self.mode == "starting":
            # Knocked before the scripted rise had fully settled: hand over to the twin
            # now (the residual rise is below the bench's steady band), so the knock acts.
            self._enter("running", index)
            self._start_twin(index)
        if high and not self.knock_line:
            fired = not self.fault_active("knock_no_fire", index / self.rate)
            t_valve = None
            if fired:
                sim = self.config.sim
                delay = sim.knock_delay_s + sim.knock_jitter_s * float(
                    np.clip(self._knock_rng.standard_normal(), -3, 3))
                t_valve = t_line + max(delay, 0.0)
                if self._solver is not None:
                    self._solver.knock(max(self._twin_time(t_valve), self._solver.t))
            self.knocks.append(KnockRecord(index, t_valve, t_line))
        elif not high and self.knock_line and self._solver is not None:
            self._solver.set_valve(self.derived.q20, max(self._twin_time(t_line),
                                                         self._solver.t), t_ramp=REOPEN_RAMP_S)
        if bool(high) != self.knock_line:
            self._line_index = index
        self.knock_line = bool(high)

    def _twin_time(self, t_s: float) -> float:
        return t_s - self._run_index / self.rate

    def _enter(self, mode: str, index: int) -> None:
        self._from_values = dict(self.last_true)
        self.mode = mode
        self._mode_index = index
        if mode != "running":
            self._solver = None
            self._prev = None

    def fault_active(self, kind: str, t_s: float, channel: str = "") -> FaultConfig | None:
        for i, f in enumerate(self.config.sim.faults):
            if f.kind == kind and (not channel or f.channel == channel) and f.active(t_s):
                self.faults_fired.add(i)
                return f
        return None

    def faults_acted(self) -> list[FaultConfig]:
        """Configured faults that acted at least once in this case."""
        return [f for i, f in enumerate(self.config.sim.faults) if i in self.faults_fired]

    def faults_not_fired(self) -> list[FaultConfig]:
        """Configured faults that never acted (their start lay after the case ended, or
        the condition they act on never came)."""
        return [f for i, f in enumerate(self.config.sim.faults) if i not in self.faults_fired]

    # -- true signals -----------------------------------------------------------------
    def _idle_values(self) -> dict[str, float]:
        v = {k: 0.0 for k in self.op_point}
        v["x_mm"] = self.op_point["x_mm"]
        return v

    def _true(self, k0: int, n: int, keys: set[tuple[str, float]]
              ) -> dict[tuple[str, float], np.ndarray]:
        """Each (signal, shift) of ``keys`` at samples k0 .. k0+n-1, each taken ``shift``
        samples after its sample clock tick (a multiplexed ADC's scan; 0: at the tick)."""
        idx = k0 + np.arange(n)
        if self.mode == "starting" and (k0 - self._mode_index) / self.rate >= RISE_SETTLE_S:
            self._enter("running", k0)
            self._start_twin(k0)
        if self.mode == "stopping" and (k0 - self._mode_index) / self.rate >= 8 * STOP_TAU_S:
            self._enter("idle", k0)
        if self.mode == "running":
            return self._twin_signals(idx, keys)
        idle = self._idle_values()
        out = {}
        for key in keys:
            name, shift = key
            dt = (idx + shift - self._mode_index) / self.rate
            if self.mode == "idle":
                out[key] = np.full(n, idle.get(name, 0.0))
            elif self.mode == "starting":
                a = self._from_values.get(name, 0.0)
                b = self.op_point.get(name, 0.0)
                out[key] = b + (a - b) * np.exp(-np.maximum(dt, 0.0) / RISE_TAU_S)
            else:  # stopping
                a = self._from_values.get(name, 0.0)
                b = idle.get(name, 0.0)
                out[key] = b + (a - b) * np.exp(-np.maximum(dt, 0.0) / STOP_TAU_S)
        return out

    def _start_twin(self, k0: int) -> None:
        self._run_index = k0
        self._solver = FastSolver(self._p, self.steady.y, self._u, 0.0, self.twin_rate,
                                  **PRECISE)   # tighter than the twin
        self._prev = (0.0, dict(self.op_point))
        if self.knock_line:  # valve already closed: start it closed
            self._solver.set_valve(0.0, 0.0)

    def _twin_signals(self, idx: np.ndarray, keys: set[tuple[str, float]]
                      ) -> dict[tuple[str, float], np.ndarray]:
        """The twin's signals at fractional twin indices: one sample ahead of the latest
        sample clock tick when a channel is converted after it (the solver runs ahead)."""
        base = (idx - self._run_index) / self.decim          # fractional twin index
        need = math.ceil(base[-1] + max(sh for _, sh in keys) / self.decim - 1e-9)
        s = self._solver
        new = s.advance(max(0, need - s.k))
        sig = signals_from(new.y, new.aux, self._p) if len(new) else {}
        j0, prev = self._prev
        js = np.concatenate([[j0], new.index.astype(float)])
        out = {}
        for key in keys:
            name, shift = key
            f = base + shift / self.decim
            vals = np.concatenate([[prev.get(name, 0.0)], sig[name]]) if len(new) else \
                np.array([prev.get(name, 0.0)])
            out[key] = np.interp(f, js, vals) if len(js) > 1 else np.full(len(f), vals[0])
        if len(new):
            self._prev = (float(new.index[-1]), {k: float(v[-1]) for k, v in sig.items()})
            self._prev[1]["q2_lpm"] = float(sig["q2_lpm"][-1])
        return out

    # -- transducers --------------------------------------------------------------------
    def produce(self, k0: int, n: int, out: np.ndarray) -> None:
        """Volts of samples k0 .. k0+n-1 for every configured channel into out (nch, n)."""
        chans = self.config.channels
        # at the sample clock (the gateway's own readings), and each channel at its own
        # conversion time in the scan
        keys = {(n, 0.0) for n in ("p1_bar", "p2v_bar", "p3_bar", "x_mm", "x_rv_mm",
                                   "q2_lpm")}
        keys |= {(c.signal, self.shift[c.name]) for c in chans if c.signal != "knock_line_v"}
        parts: list[dict[tuple[str, float], np.ndarray]] = []
        line = np.zeros(n)
        self._follow_oil(k0)
        a, end = k0, k0 + n
        while a < end:   # segments between output changes, each applied at its sample
            self._apply_due(a)
            nxt = self._next_event(a)
            b = end if nxt is None else min(nxt, end)
            seg = self._true(a, b - a, keys)
            parts.append(seg)
            line[a - k0:b - k0] = DO_HIGH_V if self.knock_line else 0.0
            self.last_true = {k: float(v[-1]) for (k, sh), v in seg.items() if sh == 0.0}
            a = b
        true = parts[0] if len(parts) == 1 else {
            k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        # the gateway samples its own values from these (its own ADC, at the tick)
        self.chunk_true = {k: v for (k, sh), v in true.items() if sh == 0.0}
        for i, ch in enumerate(chans):
            if ch.signal == "knock_line_v":
                v = line.copy()
            else:
                x = true[(ch.signal, self.shift[ch.name])]
                if ch.sensor.bandwidth_hz > 0:
                    b, a = self._filters[i]
                    if self._zi[i] is None:
                        self._zi[i] = settled_state(b, a) * x[0]
                    x, self._zi[i] = respond(b, a, x, self._zi[i])
                v = ch.calibration.to_volts(x) * (1 + ch.sensor.gain_error) + ch.sensor.offset_v
            if ch.sensor.noise_v > 0:
                v = v + self._rng.normal(0.0, ch.sensor.noise_v, n)
            v = self._apply_faults(ch, v, k0, n)
            np.clip(v, ch.min_v, ch.max_v, out=v)
            lsb = self._lsb[i]
            out[i, :n] = np.round(v / lsb) * lsb
        self._warm_oil(n / self.rate)

    def _warm_oil(self, dt_s: float) -> None:
        """The tank's oil over ``dt_s``: the pump's flow throttled to tank (the relief valve,
        the PRV) warms it at ``sim.oil_warming_degc_per_min`` while the pump runs against
        the closed dump valve, until the cooler's thermostat (``sim.oil_cooler_degc``)
        takes the heat; oil hotter than that is cooled towards it at the same rate."""
        sim = self.config.sim
        if sim.world == "twin":
            return
        rate = sim.oil_warming_degc_per_min / 60.0 * dt_s
        t, hold = self.oil_temp_degc, sim.oil_cooler_degc
        if t > hold:
            self.oil_temp_degc = max(hold, t - rate)
        elif self.mode in ("starting", "running"):     # dump open: no pressure, no heat
            self.oil_temp_degc = min(hold, t + rate)

    def _apply_faults(self, ch, v: np.ndarray, k0: int, n: int) -> np.ndarray:
        faults = [(i, f) for i, f in enumerate(self.config.sim.faults)
                  if f.channel == ch.name and FAULT_KINDS[f.kind].distort is not None]
        if not faults:
            return v
        t = (k0 + np.arange(n)) / self.rate
        v = np.array(v, dtype=float)
        for i, f in faults:
            act = (t >= f.start_s) & (t < f.end_s)
            if not act.any():
                continue
            self.faults_fired.add(i)
            if i not in self._fault_state:     # its own draws: the other noise unchanged
                self._fault_state[i] = ({}, np.random.default_rng(
                    [self.draw_key[0], 3000, *self.draw_key[1:], i]))
            held, rng = self._fault_state[i]
            FAULT_KINDS[f.kind].distort(Wire(v, act, t, ch.max_v, rng, held), f)
        return v
