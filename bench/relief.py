"""The circuit relieved after a stop, as its pressure transducers read it.

Pump off and dump open written, and the pump's feedback saying its motor stopped, do
not show the circuit without pressure: a dump valve that did not open (a burnt
solenoid, a stuck spool) with a pump that still delivers (welded contacts, a rig
without the pump's feedback) keeps the working pressure in the lines a technician
opens next. After every stop the bench reads on until each pressure it reads is below
the plan's ``interlocks.relieved_bar``, for at most ``interlocks.relieve_within_s``
after the safe state; never "safe" while one is above it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bench.interlocks import PRESSURE_LIMITS
from bench.plan import Plan
from drivers.config import RigConfig
from drivers.daq import Chunk
from drivers.errors import ConfigError


@dataclass(frozen=True)
class Relief:
    relieved: bool
    peak_bar: dict[str, float]   # each pressure's highest reading in the last chunk read
    after_s: float               # when that chunk ended, after the safe state

    def readings(self) -> str:
        """``p1_bar 0.31 bar, p2v_bar 0.12 bar``."""
        return ", ".join(f"{name} {_bar(v)}" for name, v in self.peak_bar.items())


def _bar(v: float) -> str:
    return f"{v:.2f} bar" if math.isfinite(v) else f"{v} (not a number)"


def pressures_read(names: list[str] | tuple[str, ...]) -> list[str]:
    """The pressures the relief is read on: the interlocks' channels among ``names``."""
    return [n for n, _ in PRESSURE_LIMITS if n in names]


def relief_limits(rig: RigConfig, names: list[str], relieved_bar: float) -> dict[str, float]:
    """What each pressure must read below: ``relieved_bar`` less the reading's expanded
    uncertainty there (a guard band, as for the oil and the flow): a reading within its
    transducer's uncertainty of the limit does not show the circuit below it."""
    return {n: relieved_bar - rig.reading_u95(n, relieved_bar, "daq") for n in names}


def read_until_relieved(chunk: Chunk, read: Callable[[], Chunk], limits_bar: dict[str, float],
                        from_s: float, within_s: float) -> Relief:
    """From ``chunk`` (the last read) on, a chunk a ``read()``, until every pressure reads
    below its limit (``limits_bar``) through a whole chunk read after ``from_s`` (the
    safe state, sample clock), or until ``within_s`` after it. A reading that is not a
    number never reads relieved."""
    while True:
        after = float(chunk.t_s[-1]) - from_s if chunk.n else -math.inf
        peak = {n: float(np.max(chunk[n])) if chunk.n else math.nan for n in limits_bar}
        fresh = chunk.n > 0 and float(chunk.t_s[0]) >= from_s
        if fresh and all(peak[n] < lim for n, lim in limits_bar.items()):
            return Relief(True, peak, after)
        if after >= within_s:
            return Relief(False, peak, after)
        chunk = read()


def still_under_pressure(relief: Relief, relieved_bar: float,
                         limits_bar: dict[str, float], pump_said: bool = False) -> str:
    """Why a circuit is not called relieved (the run's safe-state error); ``pump_said``:
    after the pump's own error, which already says to isolate it."""
    below = ", ".join(f"{n} {lim:.2f}" for n, lim in limits_bar.items())
    return (f"the circuit is still under pressure: {relief.readings()} "
            f"{relief.after_s:.2f} s after the safe state (relieved: below {relieved_bar:g} "
            f"bar less each reading's U95, {below} bar): the dump valve did not open, or "
            "the pump still delivers; do not open the circuit: " + (
                "" if pump_said else "isolate the pump at its supply and ") +
            "relieve it by the dump valve's manual override")


def relief_on_rig(plan: Plan, rig: RigConfig) -> str | None:
    """What a stop's relief asks of this rig's readings, for a technician (`plan check
    --rig`); None: the rig reads no pressure."""
    lim = plan.interlocks
    names = pressures_read([c.name for c in rig.channels])
    if not names:
        return None
    below = " and ".join(f"{n} below {v:.2f} bar"
                         for n, v in relief_limits(rig, names, lim.relieved_bar).items())
    return (f"relief on this rig: after every stop the circuit reads relieved with {below} "
            f"({lim.relieved_bar:g} bar less each reading's U95) within "
            f"{lim.relieve_within_s:g} s")


def check_relief_readable(plan: Plan, rig: RigConfig) -> None:
    """Refuse a plan whose ``relieved_bar`` no pressure reading could show: one whose
    uncertainty there is as large would never read the circuit relieved."""
    lim = plan.interlocks.relieved_bar
    names = [c.name for c in rig.channels]
    for name, below in relief_limits(rig, pressures_read(names), lim).items():
        if below <= 0:
            raise ConfigError(
                f"{rig.origin}: daq.channels {name} [transducer]: the reading's uncertainty "
                f"({lim - below:.3g} bar at {lim:g} bar) is no smaller than the plan's "
                f"interlocks.relieved_bar ({lim:g} bar, {plan.origin}): no reading could "
                "show the circuit relieved after a stop; raise relieved_bar or read the "
                "pressure better")


__all__ = ["Relief", "check_relief_readable", "pressures_read", "read_until_relieved",
           "relief_limits", "relief_on_rig", "still_under_pressure"]
