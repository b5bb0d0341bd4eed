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

from prvbench.files import written_then_renamed
from recordings.rerun_export import write_parts


def main(argv: list[str]) -> int:
    job, result = map(Path, argv)
    out = write_parts(json.loads(job.read_text()))
    with written_then_renamed(result) as part:   # whole or absent: no half a result
        part.write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
