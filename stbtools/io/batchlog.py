"""``batch-log.jsonl``, the record of every sample a stage finished: one JSON line per sample
(its id, status, the hash of its inputs, the files it wrote with their sizes and sha256, and how
long its parts took). One reader for every use: resuming a batch, ``dataset validate`` and
``report``. Timings live here and in no result file, so that results are the same bytes however
a batch runs.

The log is appended one short line at a time (O_APPEND writes of that size are neither
interleaved nor torn), so a killed run can leave at most its last line cut short; the reader
says how many bytes that is, for the next append to start a clean line.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from stbtools.errors import InputError
from stbtools.io.atomic import read_regular_file
from stbtools.io.paths import leaves_folder

LOG = "batch-log.jsonl"


@dataclass(frozen=True)
class LogRecord:
    """One finished sample. ``status`` is 'done' or 'failed'; ``outputs`` are paths relative to
    the output folder; ``sizes`` (bytes) and ``sha256`` are set for a done sample; ``timings``
    are seconds by name: ``sample_s`` the whole sample, and what its stage records
    (:func:`stbtools.batch.note_timing`, e.g. ``plan evaluate``'s ``<condition>/<target>/plan_s``)."""

    sample: str
    status: str
    inputs: str
    outputs: tuple[str, ...] = ()
    message: str = ""
    sizes: Mapping[str, int] = field(default_factory=dict)
    sha256: Mapping[str, str] = field(default_factory=dict)
    timings: Mapping[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        entry: dict[str, object] = {
            "sample": self.sample,
            "status": self.status,
            "inputs": self.inputs,
            "outputs": list(self.outputs),
            "message": self.message,
        }
        if self.status == "done":
            entry["sizes"] = dict(self.sizes)
            entry["sha256"] = dict(self.sha256)
        if self.timings:
            entry["timings"] = dict(self.timings)
        return entry


@dataclass(frozen=True)
class BatchLog:
    """A log as read: its well-formed ``records`` in file order, a ``(line, why)`` for every line
    that is not one, and ``torn``, the bytes of a last line cut short (0 when the log ends a line)."""

    records: tuple[LogRecord, ...] = ()
    problems: tuple[tuple[int, str], ...] = ()
    torn: int = 0

    def latest(self) -> dict[str, LogRecord]:
        """The last record of each sample (a rerun's line supersedes the earlier ones)."""
        return {record.sample: record for record in self.records}

    def written(self) -> set[str]:
        """Every output any line lists: the files stbtools wrote here."""
        return {out for record in self.records for out in record.outputs}


def _record(value: object) -> LogRecord | str:
    """The record a parsed line holds, or why it is none."""
    if not isinstance(value, dict):
        return "is not a batch record"
    sample, status, inputs = value.get("sample"), value.get("status"), value.get("inputs")
    outputs, message = value.get("outputs", []), value.get("message", "")
    sizes, digests, timings = value.get("sizes", {}), value.get("sha256", {}), value.get("timings", {})
    if not (isinstance(sample, str) and isinstance(status, str) and isinstance(inputs, str)):
        return "is not a batch record (no sample, status and inputs)"
    if not isinstance(outputs, list) or not all(isinstance(o, str) for o in outputs):
        return "is not a batch record (no list of outputs)"
    if (outside := next((o for o in outputs if not o or leaves_folder(o)), None)) is not None:
        return f"lists {outside!r}, outside the folder"
    if not isinstance(message, str):
        return "is not a batch record (a message that is not text)"
    if not (isinstance(sizes, dict) and all(isinstance(v, int) and not isinstance(v, bool) for v in sizes.values())):
        return "is not a batch record (sizes that are not byte counts)"
    if not (isinstance(digests, dict) and all(isinstance(v, str) for v in digests.values())):
        return "is not a batch record (sha256 that are not text)"
    if not (isinstance(timings, dict) and all(_seconds(v) for v in timings.values())):
        return "is not a batch record (timings that are not seconds)"
    return LogRecord(sample, status, inputs, tuple(outputs), message, sizes, digests, timings)


def _seconds(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value >= 0


def read_batch_log(path: str | Path) -> BatchLog:
    """The log at ``path``; :class:`InputError` when it is missing, not a regular file, or not
    UTF-8. Lines that are not records are kept as problems, never raised."""
    path = Path(path)
    try:
        text = read_regular_file(path).decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path) from None
    torn = 0
    if text and not text.endswith("\n"):
        torn = len(text[text.rfind("\n") + 1 :].encode())
        text = text[: text.rfind("\n") + 1]
    records, problems = [], []
    for number, line in enumerate(text.splitlines(), 1):
        try:
            parsed = _record(json.loads(line))
        except (json.JSONDecodeError, RecursionError):
            parsed = "is not JSON (a killed run?)"
        if isinstance(parsed, str):
            problems.append((number, parsed))
        else:
            records.append(parsed)
    if torn:
        problems.append((len(text.splitlines()) + 1, "is cut short (a killed run)"))
    return BatchLog(tuple(records), tuple(problems), torn)


def append_batch_log(path: str | Path, record: LogRecord) -> None:
    """Append ``record`` as one line (keys sorted, so equal records give equal bytes)."""
    with open(path, "a") as log:
        log.write(json.dumps(record.to_dict(), sort_keys=True) + "\n")
