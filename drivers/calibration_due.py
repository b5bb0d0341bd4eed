"""Whether a transducer's calibration was valid when it measured: traceability.

A reading is only as good as its certificate: a PASS measured with a transducer past its
recalibration date is not a PASS a lab can sign. A certificate states its date and, often,
when it is due; where it states no due date the usual annual interval is assumed
(``INTERVAL_DAYS``). One definition for the bench (refused before any prompt on a rig
that measures a valve), ``prvbench devices`` and the analysis of a recording (its
metadata carries each channel's certificate; the knock's date is the recording's).

Channels in volts (a loopback of the knock line) are voltages, not transducers: no
certificate is asked of them.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass

from drivers.errors import ConfigError

INTERVAL_DAYS = 365   # assumed: annual recalibration where a certificate gives no due date


def parse_date(value: object, field: str) -> dt.date | None:
    """A certificate's date (TOML date or ISO text ``YYYY-MM-DD``); "" is none."""
    if isinstance(value, dt.datetime):
        return value.date()
    if isinstance(value, dt.date):
        return value
    text = str(value or "").strip()
    if not text:
        return None
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise ConfigError(f"{field}: {text!r} is not a date (YYYY-MM-DD)") from None


def due_date(date: object, due: object) -> dt.date | None:
    """When the certificate expires: its ``due``, else ``date`` + INTERVAL_DAYS, else
    None (no certificate date at all)."""
    d, u = parse_date(date, "date"), parse_date(due, "due")
    if u is not None:
        return u
    return None if d is None else d + dt.timedelta(days=INTERVAL_DAYS)


def check_dates(date: object, due: object) -> None:
    """ConfigError when either is not a date, or ``due`` is not after ``date``."""
    d, u = parse_date(date, "date"), parse_date(due, "due")
    if d is not None and u is not None and u <= d:
        raise ConfigError(f"due: {u.isoformat()} is not after the certificate's date "
                          f"{d.isoformat()}")


@dataclass(frozen=True)
class Certificate:
    channel: str
    unit: str
    serial: str
    date: object
    due: object = ""

    @property
    def is_transducer(self) -> bool:
        return self.unit.strip().lower() != "v"


def today() -> dt.date:
    """The bench's date (a function so the tests can hold the clock)."""
    return dt.date.today()


def traceability_problems(certificates: Iterable[Certificate], on: dt.date) -> list[str]:
    """What makes the transducers' readings on ``on`` untraceable, one line each: no
    certificate date, a date after ``on`` (a certificate not yet issued), or past due."""
    out = []
    for c in certificates:
        if not c.is_transducer:
            continue
        who = f"{c.channel} ({c.serial})" if c.serial else c.channel
        try:
            issued, due = parse_date(c.date, "date"), due_date(c.date, c.due)
        except ConfigError as e:
            out.append(f"{who}: calibration {e}")
            continue
        if issued is None and due is None:
            out.append(f"{who}: its calibration has no date (the certificate's `date`, and "
                       "`due` if it states one): its readings cannot be shown traceable")
        elif issued is not None and issued > on:
            out.append(f"{who}: its calibration is dated {issued.isoformat()}, after "
                       f"{on.isoformat()}: the certificate's date is wrong")
        elif due is not None and due < on:
            how = "" if parse_date(c.due, "due") else \
                f" ({INTERVAL_DAYS} days after its certificate's date, none being stated)"
            out.append(f"{who}: its calibration was due {due.isoformat()}{how}, before "
                       f"{on.isoformat()}: its readings are not traceable; recalibrate it "
                       "and enter the new certificate")
    return out


__all__ = ["INTERVAL_DAYS", "Certificate", "check_dates", "due_date", "parse_date", "today",
           "traceability_problems"]
