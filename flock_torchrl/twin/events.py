"""The event log of the fleet, the links and the twin: one JSON object per line.

Every event has `t` (seconds since the log started, monotonic clock), `source` and `kind`
(e.g. `stale`, `recovered`, `malformed_packet`, `failsafe_hold`), plus its own fields. Events
also go to Python's `logging` at INFO, and `counts` keeps how many of each kind were logged.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, TextIO

logger = logging.getLogger("flock_torchrl.twin")


class EventLog:
    def __init__(self, source: str, path: str | Path | None = None):
        self.source = source
        self.start = time.monotonic()
        self.counts: Counter[str] = Counter()
        self._file: TextIO | None = None
        self._lock = threading.Lock()
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._file = open(path, "a", buffering=1)

    def log(self, kind: str, **fields: Any) -> None:
        record = {"t": round(time.monotonic() - self.start, 4), "source": self.source,
                  "kind": kind, **fields}
        line = json.dumps(record, default=str)
        with self._lock:
            self.counts[kind] += 1
            if self._file is not None:
                self._file.write(line + "\n")
        logger.info(line)

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """The events of a log file, in order."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
