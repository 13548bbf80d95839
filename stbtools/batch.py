"""Running a stage over many samples: provenance, resume, a per-sample error record, and local
worker processes or a Dask cluster.

An output folder holds ``manifest.json`` (tool version, stage, command line, config) and
``batch-log.jsonl``, one line per finished sample with the hash of its inputs and the files it
wrote, with their sizes and sha256 hashes (what ``stbtools dataset validate`` checks). A sample counts as done when its line says so, its inputs hash the same
and its outputs exist with the sizes recorded; outputs are written atomically, so a killed run
leaves either a complete file or none (its temporaries are removed when the folder is opened
again). Running the same command again resumes; running another config, or other inputs, into the
same folder is refused.

Where the samples run is an :class:`ExecutionConfig`: in this process, in ``workers`` local
processes, or on a Dask cluster (``dask_scheduler``). Only the main process appends to the log,
and every sample's outputs depend on that sample alone, so the outputs are the same bytes however
the batch ran; the returned outcomes are in sample order.
"""

from __future__ import annotations

import contextvars
import ctypes
import datetime
import fcntl
import functools
import hashlib
import json
import logging
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Annotated

from stbtools import __version__
from stbtools.config import Range, check_config
from stbtools.errors import ConfigError, InputError, OutputConflictError, StbError
from stbtools.io.atomic import write_json
from stbtools.io.paths import leaves_folder, name_problem
from stbtools.optional import require

MANIFEST = "manifest.json"
LOG = "batch-log.jsonl"
DEBUG_ENV = "STBTOOLS_DEBUG"  # set by the CLI's --debug; inherited by worker processes


def hash_files(paths: Iterable[Path]) -> str:
    """sha256 over the names and bytes of ``paths``, in order."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(os.fsencode(path.name) + b"\0")
        try:
            if not path.is_file():  # a FIFO or a device would block or never end
                raise InputError("no such file" if not path.exists() else "not a regular file", path)
            with open(path, "rb") as handle:
                while chunk := handle.read(1 << 20):
                    digest.update(chunk)
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    return digest.hexdigest()


# Marks the inputs hash of :func:`hash_inputs`; logs of earlier releases hold :func:`hash_files`.
_INPUTS_HASH = b"stbtools inputs: name and sha256 of each file\0"


def _file_digest(path: Path) -> bytes:
    """The sha256 of one input's bytes; :class:`InputError` as :func:`hash_files` gives."""
    try:
        if not path.is_file():  # a FIFO or a device would block or never end
            raise InputError("no such file" if not path.exists() else "not a regular file", path)
        with open(path, "rb") as handle:
            return hashlib.file_digest(handle, "sha256").digest()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None


def hash_inputs(paths: Iterable[Path], digests: dict[Path, bytes] | None = None) -> str:
    """The hash of a sample's inputs that its log line records: sha256 over each input's name and
    the sha256 of its bytes, in order. ``digests`` keeps each file's digest, so that a file that
    every sample of a batch reads (a COCO file, a template, camera.json) is read and hashed once
    per batch, not once per sample (which grew with the batch for a COCO file of every frame)."""
    digest = hashlib.sha256(_INPUTS_HASH)
    for path in paths:
        file_digest = None if digests is None else digests.get(path)
        if file_digest is None:
            file_digest = _file_digest(path)
            if digests is not None:
                digests[path] = file_digest
        digest.update(os.fsencode(path.name) + b"\0" + file_digest)
    return digest.hexdigest()


def hash_bytes(path: Path) -> str:
    """sha256 of one file's bytes."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


@dataclass(frozen=True)
class Sample:
    """One unit of work: its id, and the files it is made from (hashed for resume)."""

    id: str
    inputs: tuple[Path, ...]


def frame_samples(folder: Path) -> list[Sample]:
    """One batch sample per frame of a frames folder; its inputs are camera.json, colour and depth."""
    from stbtools.io.frames import CAMERA_FILE, frame_files, list_frames  # numpy and cv2: not for `--help`

    return [Sample(i, (folder / CAMERA_FILE, *frame_files(folder, i))) for i in list_frames(folder)]


@dataclass(frozen=True)
class Outcome:
    """What became of a sample: ``status`` is 'done', 'skipped' (done before) or 'failed'."""

    sample: str
    status: str
    outputs: tuple[str, ...] = ()
    message: str = ""


@dataclass(frozen=True)
class ExecutionConfig:
    """Where the samples of a batch run (never part of a stage's config: results do not depend on it)."""

    workers: Annotated[int, Range(1, 1024)] = 1
    """Local worker processes; 1 runs every sample in this process."""
    dask_scheduler: str = ""
    """Address of a Dask scheduler (e.g. tcp://10.0.0.5:8786) to run the samples on instead; its
    workers must see the inputs and the output folder at the same paths. Empty: run locally."""
    threads: Annotated[int, Range(1, 1024)] = 1
    """CPU threads of torch per worker (the learned completion). With 1, the default, results
    are the same bytes however the batch runs; more threads can change the last bits."""

    def __post_init__(self) -> None:
        check_config(self)
        if self.dask_scheduler and not _DASK_ADDRESS.fullmatch(self.dask_scheduler):
            raise ConfigError(
                f"--dask-scheduler {self.dask_scheduler!r} is not a scheduler address like tcp://10.0.0.5:8786"
            )


_DASK_ADDRESS = re.compile(r"(?:(?:tcp|tls|ws|wss|ucx|inproc)://)?[A-Za-z0-9._\-\[\]:]+:\d{1,5}/?")
# A frozen dataclass: the shared default cannot be changed.
_execution: contextvars.ContextVar[ExecutionConfig] = contextvars.ContextVar("execution", default=ExecutionConfig())  # noqa: B039


def torch_threads() -> int:
    """The torch threads of the current execution (see :func:`execution`)."""
    return _execution.get().threads


@contextmanager
def execution(config: ExecutionConfig) -> Iterator[ExecutionConfig]:
    """Run every batch started inside the ``with`` block as ``config`` says (a command sets this
    once from ``--workers``, ``--dask-scheduler`` and ``--threads``; the stage functions need no
    argument for it)."""
    token = _execution.set(config)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(config.threads)
    try:
        yield config
    finally:
        _execution.reset(token)


class OutputFolder:
    """An output folder tied to one stage and config. Opening it creates or checks the manifest.

    ``inputs`` are the stage's sources (files or folders): a folder that is one of them, or holds
    one, is refused, so that nothing a stage reads can be replaced or deleted by it. With
    ``overwrite`` the results of an earlier run of the same stage are deleted first: the files its
    log lists, its ``summaries`` (files written beside the samples, e.g. ``metrics.json``), the log
    and the manifest; nothing else is touched, and a folder of another stage is refused.
    """

    def __init__(
        self,
        root: str | Path,
        stage: str,
        config: dict,
        overwrite: bool = False,
        inputs: Iterable[str | Path] = (),
        summaries: Iterable[str] = (),
    ):
        self.root = Path(root)
        self.stage = stage
        # As the manifest will hold it (tuples become lists), so that a resume compares like with like.
        self.config = json.loads(json.dumps(config))
        self.summaries = tuple(summaries)
        manifest_path = self.root / MANIFEST
        if self.root.exists() and not self.root.is_dir():
            raise OutputConflictError("output exists and is not a folder", self.root)
        inputs = tuple(inputs)
        refuse_inputs_inside(self.root, inputs)
        self._lock = _FolderLock(self.root)
        try:
            try:
                holds_files = any(self.root.iterdir())
            except OSError as exc:
                raise OutputConflictError(f"cannot read the output folder: {exc.strerror or exc}", self.root) from None
            if manifest_path.exists():
                self._check_stage(manifest_path)
                if overwrite:
                    self._clear()
                else:
                    self._check_config(manifest_path)
                    _remove_temporaries(self.root)
            elif holds_files:
                raise OutputConflictError(
                    "output folder is not empty and holds no stbtools manifest; choose an empty folder", self.root
                )
            run = {
                "started": _now(),
                "ended": None,
                "command": [Path(sys.argv[0]).name, *sys.argv[1:]],
                "inputs": [str(Path(source).resolve()) for source in inputs],  # what the report looks up
                **provenance(),
            }
            if manifest_path.exists():
                self.manifest = self._manifest(manifest_path)
                self.manifest["runs"] = [*self.manifest.get("runs", []), run][
                    -20:
                ]  # the latest runs; a resumed batch has several
            else:
                self.manifest = {
                    "tool": "stbtools",
                    "version": __version__,
                    "stage": stage,
                    "config": self.config,
                    "command": run["command"],
                    "runs": [run],
                }
            try:
                write_json(manifest_path, self.manifest)
            except OSError as exc:
                raise OutputConflictError(
                    f"cannot write to the output folder: {exc.strerror or exc}", self.root
                ) from None
        except BaseException:
            self._lock.close()  # a refused folder is not kept locked
            raise
        self.records = self._read_log()

    def __getstate__(self) -> dict:
        # Sent to Dask workers with a stage's closure: the lock stays with the process that holds it.
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def close(self) -> None:
        """Record the end of this run in the manifest (run times are kept out of every output that
        is compared byte for byte) and let other processes write here again."""
        self.manifest["runs"][-1]["ended"] = _now()
        write_json(self.root / MANIFEST, self.manifest)
        if hasattr(self, "_lock"):
            self._lock.close()

    def _manifest(self, path: Path) -> dict:
        try:
            manifest = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise OutputConflictError(
                f"unreadable manifest ({exc}); remove the folder or choose another", path
            ) from None
        if not isinstance(manifest, dict) or not isinstance(manifest.get("config", {}), dict):
            raise OutputConflictError("not an stbtools manifest; remove the folder or choose another", path)
        return manifest

    def _check_stage(self, path: Path) -> None:
        stage = self._manifest(path).get("stage")
        if stage != self.stage:
            raise OutputConflictError(
                f"holds results of stage '{stage}', not '{self.stage}' (even --overwrite replaces only this "
                "stage's results); use another folder",
                self.root,
            )

    def _check_config(self, path: Path) -> None:
        old = self._manifest(path).get("config", {})
        changed = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in self.config.items() if old.get(k) != v]
        if changed:
            raise OutputConflictError(
                f"holds results made with another config ({'; '.join(changed)}); use --overwrite or another folder",
                self.root,
            )

    def _clear(self) -> None:
        """Delete what an earlier run of this stage wrote here (see the class docstring), and the
        folders that this leaves empty."""
        written = {out for record in self._read_log().values() for out in record.get("outputs", ())}
        written |= {*self.summaries, LOG, MANIFEST}
        for name in sorted(written):
            path = self.root / name
            if not leaves_folder(name) and path.is_file():
                path.unlink()
        _remove_temporaries(self.root)
        for folder in sorted((p for p in self.root.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
            if not any(folder.iterdir()):
                folder.rmdir()

    def _read_log(self) -> dict[str, dict]:
        records: dict[str, dict] = {}
        path = self.root / LOG
        try:
            text = path.read_text()
        except FileNotFoundError:
            return records
        if text and not text.endswith("\n"):
            # A line cut short by a killed run: drop it, so that the next append starts a clean line.
            text = text[: text.rfind("\n") + 1]
            os.truncate(path, len(text.encode()))
        for line in text.splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if _well_formed(record):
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
        """Whether ``sample`` is done with these inputs and every output it wrote is there, whole."""
        record = self.records.get(sample)
        if record is None or record["status"] != "done" or record["inputs"] != inputs_hash:
            return False
        sizes = record.get("sizes", {})  # logs written before sizes were recorded: existence only
        for out in record["outputs"]:
            try:
                size = (self.root / out).stat().st_size
            except OSError:
                return False
            if out in sizes and sizes[out] != size:
                return False
        return True

    def record(self, sample: str, inputs_hash: str, outcome: Outcome) -> None:
        for out in outcome.outputs:
            if leaves_folder(out):
                raise InputError(f"sample '{sample}' wrote {out!r}, outside the output folder", self.root)
        entry: dict[str, object] = {
            "sample": sample,
            "status": outcome.status,
            "inputs": inputs_hash,
            "outputs": list(outcome.outputs),
            "message": outcome.message,
        }
        if outcome.status == "done":
            # Sizes make resume's completeness check cheap; hashes let `dataset validate` find changes.
            entry["sizes"] = {out: (self.root / out).stat().st_size for out in outcome.outputs}
            entry["sha256"] = {out: hash_bytes(self.root / out) for out in outcome.outputs}
        self.records[sample] = entry
        # One short append per sample: O_APPEND writes of this size are not interleaved or torn.
        with open(self.root / LOG, "a") as log:
            log.write(json.dumps(entry, sort_keys=True) + "\n")


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# The packages whose versions can change a result; recorded in every manifest.
KEY_PACKAGES = (
    "numpy",
    "scipy",
    "open3d",
    "opencv-contrib-python-headless",
    "torch",
    "trimesh",
    "pymeshlab",
    "pin",
    "coal",
    "pycolmap",
    "usd-core",
)


@functools.cache
def provenance() -> dict:
    """What made a result: the stbtools version, the git commit when running from a checkout
    (with ``dirty`` when it has uncommitted changes), and the versions of :data:`KEY_PACKAGES`."""
    versions = {}
    for name in KEY_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    info: dict = {"version": __version__, "packages": versions}
    checkout = Path(__file__).resolve().parents[1]
    if (checkout / ".git").exists():
        try:
            git = ["git", "-C", str(checkout)]
            commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True)
            status = subprocess.run(
                [*git, "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=5,
                check=True,
            )
            info["git"] = {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}
        except (OSError, subprocess.SubprocessError):
            pass
    return info


def _well_formed(record: object) -> bool:
    """Whether a log line is a record this module wrote (a hand-edited or foreign line is ignored)."""
    return (
        isinstance(record, dict)
        and isinstance(record.get("sample"), str)
        and isinstance(record.get("status"), str)
        and isinstance(record.get("inputs"), str)
        and isinstance(record.get("outputs", []), list)
        and all(isinstance(o, str) for o in record.get("outputs", []))
        and isinstance(record.get("sizes", {}), dict)
    )


def refuse_inputs_inside(root: Path, inputs: Iterable[str | Path]) -> None:
    """:class:`OutputConflictError` when the output folder ``root`` is one of ``inputs`` or holds one."""
    out = root.resolve()
    for source in inputs:
        path = Path(source).resolve()
        if path == out or path.is_relative_to(out):
            what = "is the input" if path == out else f"holds the input {source}"
            raise OutputConflictError(f"the output folder {what}; choose another folder", root)


class _FolderLock:
    """An OS lock on a folder itself (flock on its descriptor: no file is left in it), refusing a
    second stbtools process that would write there. The kernel releases it when the process ends,
    however it ends; forked workers drop their inherited copy (:func:`_init_worker`)."""

    held: set[int] = set()

    def __init__(self, root: Path):
        try:
            root.mkdir(parents=True, exist_ok=True)
            self.fd = os.open(root, os.O_RDONLY)
        except OSError as exc:
            raise OutputConflictError(f"cannot write to the output folder: {exc.strerror or exc}", root) from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            raise OutputConflictError(
                "another stbtools process is writing into this folder; wait for it or choose another", root
            ) from None
        _FolderLock.held.add(self.fd)

    def close(self) -> None:
        if self.fd in _FolderLock.held:
            _FolderLock.held.discard(self.fd)
            os.close(self.fd)


def _remove_temporaries(root: Path) -> None:
    """Delete what :func:`stbtools.io.atomic.atomic_write` leaves when a run is killed mid-write."""
    for tmp in root.rglob(".*.tmp"):
        tmp.unlink(missing_ok=True)


# --- running samples -----------------------------------------------------------------------------


# glibc's mallopt parameters (malloc.h) and the values set by keep_freed_memory.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 64 << 20
_TRIM_THRESHOLD = 256 << 20


@functools.cache
def keep_freed_memory() -> bool:
    """Let this process reuse the memory one sample frees for the next (glibc only; whether it
    was set). By default glibc maps every array above its threshold afresh and returns freed memory
    above 2x that threshold to the system, so each 1280x720 frame's arrays were faulted in and
    zeroed again: 6,000 to 8,000 page faults and 10 to 20 ms of system time per frame of ``segment``
    (bench/README.md). Arrays up to 64 MiB now come from the heap, and up to 256 MiB of freed
    heap is kept rather than given back between samples (segment's peak memory measured the same,
    120 MB). A setting of the whole process: the command line sets it (``stbtools.cli.main``), and
    a program that runs batches of its own may call it."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))


def _run_one(process: Callable[[Sample], Sequence[str]], sample: Sample) -> tuple[str, tuple[str, ...], str]:
    """Run one sample where it is sent. A typed error becomes a failed result (its text keeps the
    path, which pickling the exception would lose); so does any other exception, with its type:
    one bad sample never ends the batch. ``STBTOOLS_DEBUG`` prints the traceback too."""
    start = time.perf_counter()
    try:
        written = tuple(process(sample))
    except StbError as exc:
        return "failed", (), str(exc)
    except Exception as exc:  # noqa: BLE001 - the batch goes on; the failure names the type
        if os.environ.get(DEBUG_ENV):
            traceback.print_exc()
        text = " ".join(str(exc).split())[:300]
        return "failed", (), f"unexpected {type(exc).__name__}" + (f": {text}" if text else "")
    return "done", written, f"{time.perf_counter() - start:.3f} s"


_worker_process: Callable[[Sample], Sequence[str]] | None = None


def _init_worker(
    process: Callable[[Sample], Sequence[str]], counter, cpus: list[int], threads: int, parent: int
) -> None:
    # Forked workers inherit ``process`` (a closure, which pickle cannot send) from the parent.
    global _worker_process
    _worker_process = process
    _die_with(parent)
    for fd in list(_FolderLock.held):  # the parent's folder locks are the parent's alone
        os.close(fd)
    _FolderLock.held.clear()
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)  # a core per worker, not every core per worker
    with counter.get_lock():
        rank = counter.value
        counter.value += 1
    if hasattr(os, "sched_setaffinity") and rank < len(cpus):
        # Open3D's TBB pool sizes itself by the affinity: without this each worker would spread
        # over every core and the workers would fight for them.
        os.sched_setaffinity(0, {cpus[rank]})


def _die_with(parent: int) -> None:
    """End this worker when its parent ends, even by SIGKILL (Linux's PR_SET_PDEATHSIG)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            return
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)


def _run_in_worker(sample: Sample) -> tuple[str, tuple[str, ...], str]:
    assert _worker_process is not None
    return _run_one(_worker_process, sample)


Result = tuple[str, tuple[str, ...], str]


def _local_results(process, samples: Sequence[Sample], workers: int) -> Iterator[tuple[Sample, Result]]:
    if workers == 1 or len(samples) < 2:
        for sample in samples:
            yield sample, _run_one(process, sample)
        return
    context = multiprocessing.get_context("fork")
    workers = min(workers, len(samples))
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    counter = context.Value("i", 0)
    pinned = cpus if workers <= len(cpus) else []
    threads = _execution.get().threads
    with ProcessPoolExecutor(workers, context, _init_worker, (process, counter, pinned, threads, os.getpid())) as pool:
        pending = {pool.submit(_run_in_worker, s): s for s in samples}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    yield pending.pop(future), future.result()
        finally:
            for future in pending:
                future.cancel()


def _run_remote(process: Callable[[Sample], Sequence[str]], sample: Sample, threads: int) -> Result:
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    return _run_one(process, sample)


def _dask_results(process, samples: Sequence[Sample], address: str) -> Iterator[tuple[Sample, Result]]:
    distributed = require("distributed", "dask")
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # an unreachable scheduler is one line from us, not a log dump
    try:
        client = distributed.Client(address, set_as_default=False, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"cannot reach the Dask scheduler at {address}: {' '.join(str(exc).split())[:200]}") from None
    finally:
        quiet.setLevel(level)
    threads = _execution.get().threads
    with client, client.as_current():
        # Sent once to every worker, not once per sample: a stage's closure can hold a model.
        [shared] = client.scatter([process], broadcast=True, hash=False)
        futures = {
            client.submit(
                _run_remote, shared, s, threads, pure=False, key=f"stbtools-{s.id}-{os.getpid()}-{time.time_ns()}"
            ): s
            for s in samples
        }
        try:
            for future in distributed.as_completed(futures):
                yield futures[future], future.result()
        finally:
            client.cancel(list(futures))


def run_batch(
    samples: Sequence[Sample],
    process: Callable[[Sample], Sequence[str]],
    output: OutputFolder,
    on_outcome: Callable[[Outcome], None] | None = None,
    execution: ExecutionConfig | None = None,
) -> list[Outcome]:
    """Run ``process`` on every sample not already done; it returns the output paths it wrote,
    relative to the output folder. A sample raising :class:`StbError` is recorded as failed and the
    batch goes on.

    ``execution`` (default: the one set by :func:`execution`, else in this process) says where the
    samples run; ``process`` must then depend only on its sample and write only its own outputs.
    ``on_outcome`` is called in the main process as each sample finishes (when it has an
    ``expect(n)`` method, that hears the number of samples first: a progress bar's total); the
    returned outcomes are in the order of ``samples``.
    """
    report = on_outcome or (lambda outcome: None)
    if hasattr(report, "expect"):
        report.expect(len(samples))
    execution = execution or _execution.get()
    first: dict[str, Sample] = {}
    for sample in samples:
        if sample.id in first:
            named = " and ".join(str(s.inputs[0]) if s.inputs else s.id for s in (first[sample.id], sample))
            raise InputError(f"two inputs make the sample '{sample.id}': {named}; rename one or move it elsewhere")
        first[sample.id] = sample
    hashes = {}
    outcomes: dict[str, Outcome] = {}
    digests: dict[Path, bytes] = {}  # each input file hashed once, however many samples read it
    for sample in samples:
        try:
            if (problem := name_problem(sample.id)) is not None:
                raise InputError(
                    f"{ascii(sample.id)} cannot name an output: {problem}", sample.inputs[0] if sample.inputs else None
                )
            hashes[sample.id] = hash_inputs(sample.inputs, digests)
            record = output.records.get(sample.id)
            if record is not None and record["status"] == "done" and record["inputs"] != hashes[sample.id]:
                # Logs of earlier releases record hash_files: a sample whose inputs are unchanged
                # keeps that hash, so that such a folder still resumes.
                legacy = hash_files(sample.inputs)
                if legacy == record["inputs"]:
                    hashes[sample.id] = legacy
        except StbError as exc:
            hashes[sample.id] = ""
            outcomes[sample.id] = Outcome(sample.id, "failed", message=str(exc))
    output.check_inputs([s for s in samples if hashes[s.id]], hashes)
    for outcome in outcomes.values():
        report(outcome)
    todo = []
    for sample in samples:
        if sample.id in outcomes:
            continue
        if output.is_done(sample.id, hashes[sample.id]):
            outcomes[sample.id] = Outcome(sample.id, "skipped", tuple(output.records[sample.id]["outputs"]))
            report(outcomes[sample.id])
        else:
            todo.append(sample)
    try:
        if execution.dask_scheduler:
            results = _dask_results(process, todo, execution.dask_scheduler)
        else:
            results = _local_results(process, todo, execution.workers)
        for sample, (status, written, message) in results:
            outcome = Outcome(sample.id, status, written, message)
            output.record(sample.id, hashes[sample.id], outcome)
            outcomes[sample.id] = outcome
            report(outcome)
    finally:
        output.close()
    return [outcomes[s.id] for s in samples]
