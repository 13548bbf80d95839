"""Running a stage over many samples: provenance, resume, and a per-sample error record.

An output folder holds ``manifest.json`` (tool version, stage, command line, config) and
``batch-log.jsonl``, one line per finished sample with the hash of its inputs and the files it
wrote. A sample counts as done when its line says so, its inputs hash the same and its outputs
exist; outputs are written atomically, so "exists" means "complete". Running the same command
again resumes; running another config, or other inputs, into the same folder is refused.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from stbtools import __version__
from stbtools.errors import InputError, OutputConflictError, StbError
from stbtools.io.atomic import write_json

MANIFEST = "manifest.json"
LOG = "batch-log.jsonl"


def hash_files(paths: Iterable[Path]) -> str:
    """sha256 over the names and bytes of ``paths``, in order."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.name.encode() + b"\0")
        try:
            digest.update(path.read_bytes())
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    return digest.hexdigest()


@dataclass(frozen=True)
class Sample:
    """One unit of work: its id, and the files it is made from (hashed for resume)."""

    id: str
    inputs: tuple[Path, ...]


@dataclass(frozen=True)
class Outcome:
    """What became of a sample: ``status`` is 'done', 'skipped' (done before) or 'failed'."""

    sample: str
    status: str
    outputs: tuple[str, ...] = ()
    message: str = ""


class OutputFolder:
    """An output folder tied to one stage and config. Opening it creates or checks the manifest."""

    def __init__(self, root: str | Path, stage: str, config: dict, overwrite: bool = False):
        self.root = Path(root)
        self.stage = stage
        self.config = config
        manifest_path = self.root / MANIFEST
        if self.root.exists() and not self.root.is_dir():
            raise OutputConflictError("output exists and is not a folder", self.root)
        if overwrite and manifest_path.exists():
            for entry in self.root.iterdir():  # a manifest says a previous run wrote all of this
                if entry.is_dir():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
        if manifest_path.exists():
            self._check_manifest(manifest_path)
        elif self.root.exists() and any(self.root.iterdir()):
            raise OutputConflictError(
                "output folder is not empty and holds no stbtools manifest; choose an empty folder", self.root
            )
        else:
            write_json(manifest_path, {
                "tool": "stbtools", "version": __version__, "stage": stage, "config": config,
                "command": [Path(sys.argv[0]).name, *sys.argv[1:]],
            })  # fmt: skip
        self.records = self._read_log()

    def _check_manifest(self, path: Path) -> None:
        try:
            manifest = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise OutputConflictError(f"unreadable manifest ({exc}); use --overwrite to start again", path) from None
        if manifest.get("stage") != self.stage:
            raise OutputConflictError(
                f"holds results of stage '{manifest.get('stage')}', not '{self.stage}'; use another folder", self.root
            )
        old = manifest.get("config", {})
        changed = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in self.config.items() if old.get(k) != v]
        if changed:
            raise OutputConflictError(
                f"holds results made with another config ({'; '.join(changed)}); use --overwrite or another folder",
                self.root,
            )

    def _read_log(self) -> dict[str, dict]:
        records: dict[str, dict] = {}
        try:
            lines = (self.root / LOG).read_text().splitlines()
        except FileNotFoundError:
            return records
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a killed run
            records[record["sample"]] = record
        return records

    def check_inputs(self, samples: Sequence[Sample], hashes: dict[str, str]) -> None:
        """Refuse to mix results of other inputs into this folder."""
        done = {k: r for k, r in self.records.items() if r["status"] == "done"}
        for sample in samples:
            if sample.id in done and done[sample.id]["inputs"] != hashes[sample.id]:
                raise OutputConflictError(
                    f"holds a result for '{sample.id}' made from other inputs; use --overwrite or another folder",
                    self.root,
                )
        if done and not any(s.id in done for s in samples):
            raise OutputConflictError("holds results of other inputs; use --overwrite or another folder", self.root)

    def is_done(self, sample: str, inputs_hash: str) -> bool:
        record = self.records.get(sample)
        return (
            record is not None
            and record["status"] == "done"
            and record["inputs"] == inputs_hash
            and all((self.root / out).exists() for out in record["outputs"])
        )

    def record(self, sample: str, inputs_hash: str, outcome: Outcome) -> None:
        entry = {"sample": sample, "status": outcome.status, "inputs": inputs_hash,
                 "outputs": list(outcome.outputs), "message": outcome.message}  # fmt: skip
        self.records[sample] = entry
        # One short append per sample: O_APPEND writes of this size are not interleaved or torn.
        with open(self.root / LOG, "a") as log:
            log.write(json.dumps(entry, sort_keys=True) + "\n")


def run_batch(
    samples: Sequence[Sample],
    process: Callable[[Sample], Sequence[str]],
    output: OutputFolder,
    on_outcome: Callable[[Outcome], None] = lambda outcome: None,
) -> list[Outcome]:
    """Run ``process`` on every sample not already done; it returns the output paths it wrote,
    relative to the output folder. A sample raising :class:`StbError` is recorded as failed and the
    batch goes on."""
    hashes = {}
    outcomes: list[Outcome] = []
    for sample in samples:
        try:
            hashes[sample.id] = hash_files(sample.inputs)
        except StbError as exc:
            hashes[sample.id] = ""
            outcomes.append(Outcome(sample.id, "failed", message=str(exc)))
    output.check_inputs([s for s in samples if hashes[s.id]], hashes)
    failed_early = {o.sample for o in outcomes}
    for outcome in outcomes:
        on_outcome(outcome)
    for sample in samples:
        if sample.id in failed_early:
            continue
        if output.is_done(sample.id, hashes[sample.id]):
            outcome = Outcome(sample.id, "skipped", tuple(output.records[sample.id]["outputs"]))
        else:
            start = time.perf_counter()
            try:
                written = tuple(process(sample))
                outcome = Outcome(sample.id, "done", written, f"{time.perf_counter() - start:.3f} s")
            except StbError as exc:
                outcome = Outcome(sample.id, "failed", message=str(exc))
            output.record(sample.id, hashes[sample.id], outcome)
        outcomes.append(outcome)
        on_outcome(outcome)
    return outcomes
