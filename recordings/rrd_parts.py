"""Worker for a run's .rrd: ``python -m recordings.rrd_parts JOB RESULT`` reads a job
(JSON) from the file JOB, writes its recordings' parts and the result (JSON) to the file
RESULT. A process of its own per batch: rerun-sdk keeps memory per RecordingStream until
its process ends, and a subprocess does not depend on how the caller's ``__main__`` was
started. Files, not pipes: the caller may be busy elsewhere while it runs
(:class:`recordings.rerun_export.RunRrdWriter`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from recordings.rerun_export import write_parts


def main(argv: list[str]) -> int:
    job, result = map(Path, argv)
    out = write_parts(json.loads(job.read_text()))
    partial = result.with_name(result.name + ".partial")
    partial.write_text(json.dumps(out))
    partial.replace(result)      # whole or absent: a killed worker leaves no half result
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
