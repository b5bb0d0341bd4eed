"""A test case of the Fig.2 bench: the scenario overrides of one simulated or measured run."""

from __future__ import annotations

from dataclasses import asdict, dataclass

# The set-ups the bench is run and the twin is asked at (low, high, unit): what a test
# plan may ask, `prvbench simulate` and a design study take. Outside them a value is a
# typo (1e9 cm3), not a case.
CASE_RANGES = {"volume_cm3": (10.0, 5000.0, "cm3"), "q20_lpm": (0.5, 40.0, "l/min"),
               "p10_bar": (10.0, 300.0, "bar"), "p20_bar": (2.0, 200.0, "bar"),
               "t1_ms": (0.1, 1000.0, "ms")}


@dataclass(frozen=True)
class Case:
    """Scenario overrides on top of the parameter file; ``None`` keeps the file's value.

    volume_cm3  cylinder volume V (paper: 105, 250, 700)
    q20_lpm     flow through the PRV before the knock (paper: 10, also 5)
    p10_bar     relief valve setting, p1 before the knock
    p20_bar     PRV setting, p2V before the knock
    t1_ms       closing time of the directional valve
    p1_constant hold p1 at p10 (Fig.5)
    two_way     two-way PRV with a throttle from V to tank (section 4)
    r_throttle  that throttle's resistance, N s/m5
    """

    volume_cm3: float | None = None
    q20_lpm: float | None = None
    p10_bar: float | None = None
    p20_bar: float | None = None
    t1_ms: float | None = None
    p1_constant: bool = False
    two_way: bool = False
    r_throttle: float | None = None

    def __post_init__(self) -> None:
        for name in ("volume_cm3", "q20_lpm", "p10_bar", "p20_bar", "t1_ms", "r_throttle"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"Case.{name} must be > 0, got {v!r}")

    def label(self) -> str:
        parts = []
        if self.volume_cm3 is not None:
            parts.append(f"V={self.volume_cm3:g} cm3")
        if self.q20_lpm is not None:
            parts.append(f"q20={self.q20_lpm:g} l/min")
        if self.p10_bar is not None:
            parts.append(f"p10={self.p10_bar:g} bar")
        if self.p20_bar is not None:
            parts.append(f"p20={self.p20_bar:g} bar")
        if self.t1_ms is not None:
            parts.append(f"t1={self.t1_ms:g} ms")
        if self.p1_constant:
            parts.append("p1 constant")
        if self.two_way:
            parts.append("two-way PRV + throttle")
        return ", ".join(parts) or "reference case"

    def to_dict(self) -> dict:
        return asdict(self)
