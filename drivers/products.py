"""What each supported DAQ product can do, from NI's specifications, checked when a rig
config loads (as NI-DAQmx would refuse the task at start) and by the simulated rig.

A config that asks for more than its declared ``[daq] product`` can do (aggregate or
per-channel rate, a terminal mode or range the device lacks, more channels than it
has) is a :class:`ConfigError` naming the key and the limit, before any hardware or
operator step.

| product   | AI (SE/DIFF) | max rate (S/s)              | bits          | DO timing        |
| USB-6009  | 8 / 4        | 48 k aggregate, multiplexed | 13 RSE, 14 DIFF | software       |
| USB-6001  | 8 / 4        | 20 k aggregate, multiplexed | 14            | software         |
| USB-6211  | 16 / 8       | 250 k aggregate             | 16            | software         |
| PCIe-6321 | 16 / 8       | 250 k aggregate             | 16            | hardware (1 MHz) |
| PCIe-6356 | - / 8        | 1.25 M per channel, simult. | 16            | hardware (10 MHz)|
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.errors import ConfigError


@dataclass(frozen=True)
class Product:
    name: str
    ai_se: int                       # single-ended inputs (RSE/NRSE)
    ai_diff: int                     # differential inputs
    aggregate_hz: float              # all channels together (multiplexed ADC)
    per_channel_hz: float            # one channel alone
    simultaneous: bool               # one ADC per channel: per-channel limit only
    bits: dict[str, int]             # resolution by terminal mode
    ranges_v: dict[str, tuple[float, ...]]   # +-V ranges by terminal mode
    hardware_timed_do: bool
    do_latency_s: float              # typical software-timed DO write latency
    fifo_samples: int                # onboard AI FIFO

    def max_rate_hz(self, n_channels: int) -> float:
        if self.simultaneous:
            return self.per_channel_hz
        return min(self.per_channel_hz, self.aggregate_hz / max(1, n_channels))


PRODUCTS: dict[str, Product] = {p.name: p for p in (
    Product("USB-6009", 8, 4, 48_000.0, 48_000.0, False, {"RSE": 13, "DIFF": 14},
            {"RSE": (10.0,), "DIFF": (20.0, 10.0, 5.0, 4.0, 2.5, 2.0, 1.25, 1.0)},
            False, 0.002, 512),
    Product("USB-6001", 8, 4, 20_000.0, 20_000.0, False, {"RSE": 14, "DIFF": 14},
            {"RSE": (10.0,), "DIFF": (10.0,)}, False, 0.002, 2047),
    Product("USB-6211", 16, 8, 250_000.0, 250_000.0, False,
            {"RSE": 16, "NRSE": 16, "DIFF": 16},
            {m: (10.0, 5.0, 1.0, 0.2) for m in ("RSE", "NRSE", "DIFF")}, False, 0.001, 4095),
    Product("PCIe-6321", 16, 8, 250_000.0, 250_000.0, False,
            {"RSE": 16, "NRSE": 16, "DIFF": 16},
            {m: (10.0, 5.0, 1.0, 0.2) for m in ("RSE", "NRSE", "DIFF")}, True, 1e-6, 4095),
    Product("PCIe-6356", 0, 8, 10_000_000.0, 1_250_000.0, True, {"DIFF": 16},
            {"DIFF": (10.0, 5.0, 2.0, 1.0)}, True, 1e-7, 4095),
)}


def product(name: str, origin: str) -> Product:
    try:
        return PRODUCTS[name]
    except KeyError:
        from prvbench.schema import unknown_key

        raise ConfigError(f"{origin}: daq.product: {name!r} is not in the capability table; "
                          f"{unknown_key(name, tuple(PRODUCTS))}") from None


def check_rig(origin: str, prod: Product, rate_hz: float, channels) -> None:
    """Refuse what ``prod`` cannot do; every message names the key and the limit."""
    n = len(channels)
    diff = sum(1 for c in channels if c.terminal == "DIFF")
    se = n - diff                 # each differential pair takes two single-ended lines
    if diff > prod.ai_diff or (se > 0 and se > prod.ai_se - 2 * diff):
        raise ConfigError(f"{origin}: daq.channels: {n} channels ({diff} differential) exceed "
                          f"the {prod.name}'s inputs ({prod.ai_se} single-ended or "
                          f"{prod.ai_diff} differential)")
    limit = prod.max_rate_hz(n)
    if rate_hz > limit + 1e-9:
        how = (f"{prod.per_channel_hz:g} S/s per channel" if prod.simultaneous else
               f"{prod.aggregate_hz:g} S/s aggregate (one multiplexed ADC), so at most "
               f"{limit:g} S/s per channel for {n} channels")
        raise ConfigError(f"{origin}: daq.rate_hz: {n} channels x {rate_hz:g} S/s = "
                          f"{n * rate_hz:g} S/s exceeds the {prod.name}: {how}")
    for i, c in enumerate(channels):
        where = f"{origin}: daq.channels[{i}]"
        term = "RSE" if c.terminal == "DEFAULT" else c.terminal
        if term not in prod.ranges_v:
            raise ConfigError(f"{where}.terminal: the {prod.name} has no {c.terminal} mode "
                              f"(it has {', '.join(prod.ranges_v)})")
        if not any(abs(-c.min_v - r) < 1e-9 and abs(c.max_v - r) < 1e-9
                   for r in prod.ranges_v[term]):
            ranges = ", ".join(f"+-{r:g} V" for r in prod.ranges_v[term])
            raise ConfigError(f"{where}.min_v/max_v: {c.min_v:g} .. {c.max_v:g} V is not a "
                              f"{prod.name} {term} range ({ranges})")


# NI-DAQmx's default convert clock on a multiplexed device: as fast as the ADC allows
# plus this much settling between channels, when the sample period leaves room; else the
# conversions spread evenly over it (round-robin). ("How Is the AI Convert Clock Rate
# Determined in NI-DAQmx?", NI; assumed for the USB-600x, whose convert clock is not
# exposed.) A task can read the rate it got (ai_conv_rate): the nidaqmx backend does.
CONVERT_SETTLING_S = 10e-6


def convert_interval_s(prod: Product, rate_hz: float, n_channels: int) -> float:
    """Time from one channel's conversion to the next within a scan (0 on a device with
    an ADC per channel): channel k of the scan list is sampled k of these after the sample
    clock's tick, so its samples are that much later than their index says."""
    if prod.simultaneous or n_channels <= 1:
        return 0.0
    return min(1.0 / prod.aggregate_hz + CONVERT_SETTLING_S, 1.0 / (rate_hz * n_channels))


def scan_offsets_s(names, interval_s: float) -> dict[str, float]:
    """Each channel of the scan list ``names`` (in order) -> its conversion after the
    sample clock, ``interval_s`` apart."""
    return {n: k * interval_s for k, n in enumerate(names)}


def resolution_bits(prod: Product, terminal: str) -> int:
    return prod.bits.get("RSE" if terminal == "DEFAULT" else terminal, max(prod.bits.values()))


__all__ = ["CONVERT_SETTLING_S", "PRODUCTS", "Product", "check_rig", "convert_interval_s",
           "product", "resolution_bits", "scan_offsets_s"]
