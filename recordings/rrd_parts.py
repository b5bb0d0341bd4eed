"""Worker for a run's .rrd: ``python -m recordings.rrd_parts`` reads a job (JSON) on
stdin, writes its recordings' parts and prints the result (JSON). A process of its own
per batch: rerun-sdk keeps memory per RecordingStream until its process ends, and a
subprocess does not depend on how the caller's ``__main__`` was started."""

from __future__ import annotations

import json
import sys

from recordings.rerun_export import write_parts


def main() -> int:
    json.dump(write_parts(json.load(sys.stdin)), sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
