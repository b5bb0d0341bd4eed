"""How the bench's CAN path fared while each recording was open (metadata
``prvbench.can_path``: the gateway reader's counters over the recording): frames lost by
the alive counters, receive-buffer overruns, undecodable frames, error frames. The
verdict rests on the DAQ's samples, not on CAN; a CAN path that lost or garbled frames
is a warning, since the interlocks then saw the gateway's readings and heartbeat less
often than it sent them.
"""

from __future__ import annotations

# counter -> how the warning names it, in the order it lists them
TROUBLE: dict[str, str] = {
    "frames_lost": "frames lost (alive-counter gaps)",
    "rx_overflows": "receive-buffer overruns",
    "decode_errors": "undecodable or out-of-range frames",
    "unknown_ids": "frames of ids the DBC does not know",
    "wrong_dlc": "frames of the wrong length",
    "stale_frames": "repeated frames (alive counter frozen)",
    "error_frames": "error frames",
    "receive_errors": "receive errors",
    "send_failures": "failed sends",
}


def can_path_of(metadata: dict) -> dict[str, int]:
    """The counters a recording keeps ({} for a recording without a CAN path, or one
    from before they were kept)."""
    from recordings.schemas import CAN_PATH_METADATA

    raw = metadata.get(CAN_PATH_METADATA)
    if not isinstance(raw, dict):
        return {}
    out = {}
    for k, v in raw.items():
        try:
            out[str(k)] = int(v)
        except (TypeError, ValueError):
            continue
    return out


def summed(counts: list[dict[str, int]]) -> dict[str, int]:
    """Counters over several recordings (a case, a run); ``consecutive_*`` left out."""
    out: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            if not k.startswith("consecutive_"):
                out[k] = out.get(k, 0) + v
    return out


def troubles(c: dict[str, int]) -> dict[str, int]:
    """The counters of ``c`` that say something went wrong (TROUBLE), those above 0."""
    return {k: c[k] for k in TROUBLE if c.get(k, 0) > 0}


def trouble_text(bad: dict[str, int], received: int | None = None) -> str:
    """``47 frames lost (alive-counter gaps), 7 receive-buffer overruns``; with
    ``received``, the frames lost as a share of those sent."""
    parts = []
    for k, n in bad.items():
        part = f"{n:,} {TROUBLE[k]}"
        if k == "frames_lost" and received is not None and received + n > 0:
            part += f" ({100 * n / (received + n):.2g} % of those sent)"
        parts.append(part)
    return ", ".join(parts)


def can_path_warning(c: dict[str, int]) -> str:
    """One sentence naming what went wrong on the CAN path, '' if nothing did."""
    bad = troubles(c)
    if not bad:
        return ""
    arrived = c.get("frames", 0)
    return ("CAN path: " + trouble_text(bad, arrived) + f" in {arrived:,} frames received: "
            "the interlocks saw the gateway's readings and heartbeat less often than it sent "
            "them (the verdict rests on the DAQ's samples, which this does not touch)")


def can_path_line(c: dict[str, int]) -> str:
    """``1,661 frames received, 0 lost, 0 undecodable, 0 error frames``."""
    if not c:
        return ""
    return (f"{c.get('frames', 0):,} frames received, {c.get('frames_lost', 0):,} lost, "
            f"{c.get('decode_errors', 0) + c.get('unknown_ids', 0) + c.get('wrong_dlc', 0):,}"
            f" undecodable, {c.get('error_frames', 0):,} error frames")


__all__ = ["TROUBLE", "can_path_line", "can_path_of", "can_path_warning", "summed",
           "trouble_text", "troubles"]
