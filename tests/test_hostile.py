"""Hostile input and misuse, by family: nothing lost, nothing written outside OUT, everything
escaped, no traceback. Every case is built here from valid fixtures; no binary junk is committed."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import tum_sequence
from typer.testing import CliRunner

from stbtools.batch import OutputFolder, Sample, folder_lock, run_batch
from stbtools.cli.main import app
from stbtools.errors import InputError, OutputConflictError
from stbtools.io.atomic import TEMP_PREFIX, write_bytes
from stbtools.io.clouds import CompletionPair, write_pair
from stbtools.io.manifest import MANIFEST, read_manifest

runner = CliRunner()


def stb(*args):
    return runner.invoke(app, [str(a) for a in args])


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _pairs(folder: Path, names: list[str]) -> Path:
    rng = np.random.default_rng(0)
    for name in names:
        v = rng.normal(size=(893, 3))
        complete = 0.016 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.0, 0.0, 0.4]
        write_pair(folder / f"{name}.npz", CompletionPair(complete[complete[:, 2] < 0.4][:300], complete, np.eye(4)))
    return folder


# --- --overwrite never destroys another stage's folder or an input ---------------------------------


def test_overwrite_into_the_folder_holding_the_input_is_refused_and_nothing_is_lost(synthetic_frames, tmp_path):
    dataset = tmp_path / "ds"
    assert stb("denoise", synthetic_frames, dataset / "denoised").exit_code == 0
    shutil.copytree(synthetic_frames, dataset / "frames")
    before = _snapshot(dataset)
    result = stb("segment", dataset / "frames", dataset, "--overwrite")
    assert result.exit_code == 2
    assert "holds the input" in result.output
    assert _snapshot(dataset) == before


def test_overwrite_of_the_input_folder_itself_is_refused(synthetic_frames, tmp_path):
    frames = tmp_path / "F"
    assert stb("capture", "convert", synthetic_frames, frames).exit_code == 0
    before = _snapshot(frames)
    result = stb("denoise", frames, frames, "--overwrite")
    assert result.exit_code == 2
    assert "the output folder is the input" in result.output
    assert _snapshot(frames) == before


@pytest.mark.parametrize("command", [("complete", "--method", "none"), ("plan",)])
def test_overwrite_into_another_stages_folder_is_refused(synthetic_frames, tmp_path, command):
    other = tmp_path / "den"
    assert stb("denoise", synthetic_frames, other).exit_code == 0
    before = _snapshot(other)
    source = _pairs(tmp_path / "pairs", ["a"]) if command[0] == "complete" else tmp_path / "scene"
    if command[0] == "plan":
        source.mkdir()
        (source / "scene.json").write_text('{"instances": []}')
    result = stb(command[0], source, other, *command[1:], "--overwrite")
    assert result.exit_code == 2
    assert "holds results of stage 'denoise'" in result.output
    assert _snapshot(other) == before


def test_overwrite_replaces_only_what_the_stage_wrote(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["a", "b"])
    out = tmp_path / "out"
    assert stb("complete", pairs, out, "--method", "none").exit_code == 0
    (out / "my-notes.txt").write_text("mine")
    (out / "a.ply").write_bytes(b"stale")
    (pairs / "b.npz").unlink()
    result = stb("complete", pairs, out, "--method", "ellipsoid", "--overwrite")
    assert result.exit_code == 0, result.output
    assert (out / "my-notes.txt").read_text() == "mine"
    assert not (out / "b.ply").exists() and not (out / "b.metrics.json").exists()
    assert (out / "a.ply").read_bytes() != b"stale"
    assert json.loads((out / "manifest.json").read_text())["config"]["method"] == "ellipsoid"


# --- nothing is written outside OUT -----------------------------------------------------------------


@pytest.mark.parametrize("name", ["..", "."])
def test_a_frame_named_dot_or_dotdot_is_refused_and_nothing_leaves_out(frames_copy, tmp_path, name):
    for sub, suffix in (("rgb", ".png"), ("depth", ".png"), ("masks", ".png")):
        shutil.copy(frames_copy / sub / f"000000{suffix}", frames_copy / sub / f"{name}{suffix}")
    out = tmp_path / "work" / "seg"
    out.parent.mkdir()
    result = stb("segment", frames_copy, out)
    assert result.exit_code == 1
    assert f"'{name}' cannot name an output" in result.output
    assert sorted(p.name for p in out.parent.iterdir()) == ["seg"]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["000000", "000001", "000002"]
    assert not (out / "instances.json").exists()


def test_two_inputs_with_one_stem_are_named_not_mixed(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["a"])
    shutil.copy(pairs / "a.npz", pairs / "a.NPZ")
    result = stb("complete", pairs, tmp_path / "out", "--method", "none")
    assert result.exit_code == 2
    assert "two inputs make the sample 'a'" in result.output
    assert "a.NPZ" in result.output and "a.npz" in result.output


def test_split_entries_outside_the_dataset_are_refused(tmp_path):
    pairs = _pairs(tmp_path / "data" / "pairs", ["a", "b", "c"])
    _pairs(tmp_path / "elsewhere", ["x"])
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["a.npz", "../../elsewhere/x.npz"], "val": ["b.npz"], "test": ["c.npz"]}))
    result = stb("dataset", "export", pairs, tmp_path / "out", "--split", split)
    assert result.exit_code == 2
    assert "points outside its folder" in result.output


# --- the report escapes what it shows -------------------------------------------------------------


def test_a_hostile_sample_name_is_escaped_in_the_report(tmp_path):
    hostile = "<img src=x onerror=alert(1)>"
    pairs = _pairs(tmp_path / "pairs", [hostile, "plain"])
    results = tmp_path / "results"
    assert stb("complete", pairs, results / "none", "--method", "none").exit_code == 0
    result = stb("report", results, tmp_path / "report")
    assert result.exit_code == 0, result.output
    page = (tmp_path / "report" / "index.html").read_text()
    markdown = (tmp_path / "report" / "report.md").read_text()
    assert hostile not in page and hostile not in markdown
    assert "&lt;img src=x onerror=alert(1)&gt;" in page
    assert "&lt;img src=x onerror=alert(1)&gt;" in markdown


# --- hangs, crashes and numbers that would poison a result ------------------------------------------


def test_a_crafted_recording_that_hangs_librealsense_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("pyrealsense2")
    rosbag2 = pytest.importorskip("rosbags.rosbag2")
    from rosbags.typesys import Stores, get_typestore

    import stbtools.capture.realsense as realsense

    store = get_typestore(Stores.ROS2_HUMBLE)
    text = store.types["std_msgs/msg/String"]
    with rosbag2.Writer(tmp_path / "crafted", version=8) as writer:  # the topics of a recording, nothing else
        for stamp, topic in enumerate(("/file_version", "/device_0/sensor_1/Color_0/image/data"), 1):
            connection = writer.add_connection(topic, text.__msgtype__, typestore=store)
            writer.write(connection, stamp, store.serialize_cdr(text(data="5"), text.__msgtype__))
    monkeypatch.setattr(realsense, "PROBE_TIMEOUT_S", 3)
    result = stb("capture", "convert", tmp_path / "crafted" / "crafted.db3", tmp_path / "out")
    assert result.exit_code == 2
    assert "librealsense did not open the recording within 3 s" in result.output


def test_a_bad_dask_address_fails_at_once(synthetic_frames, tmp_path):
    result = stb("denoise", synthetic_frames, tmp_path / "out", "--dask-scheduler", "not a url")
    assert result.exit_code == 2 and "is not a scheduler address" in result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("key", "value", "message"), [
    ("cx", float("nan"), "NaN is not a JSON number"),
    ("cx", 1e300, "cx must be a finite number of sensible size"),
    ("fx", -612.0, "fx must be positive"),
    ("width", 640.5, "is not a whole number"),
])  # fmt: skip
def test_bad_intrinsics_are_refused_before_any_frame_is_written(frames_copy, tmp_path, key, value, message):
    camera = json.loads((frames_copy / "camera.json").read_text())
    camera[key] = value
    (frames_copy / "camera.json").write_text(json.dumps(camera))
    result = stb("denoise", frames_copy, tmp_path / "out")
    assert result.exit_code == 2 and message in result.output, result.output
    assert not (tmp_path / "out").exists()


def test_a_zero_quaternion_in_tum_ground_truth_is_one_line(tmp_path):

    seq, _ = tum_sequence(tmp_path)
    lines = (seq / "groundtruth.txt").read_text().splitlines()
    words = lines[3].split()
    lines[3] = " ".join(words[:4] + ["0", "0", "0", "0"])
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    result = stb("capture", "convert", seq, tmp_path / "out")
    assert result.exit_code == 2 and "has a zero quaternion (not a rotation)" in result.output


def test_tum_lists_out_of_order_are_read_in_time_order(tmp_path):

    seq, _ = tum_sequence(tmp_path)
    head, *entries = (seq / "rgb.txt").read_text().splitlines()[1:]
    (seq / "rgb.txt").write_text("\n".join([head, *entries[::-1]]) + "\n")
    result = stb("capture", "convert", seq, tmp_path / "out", "--start-s", "0.05")
    assert result.exit_code == 0, result.output
    assert len(json.loads((tmp_path / "out" / "frames.json").read_text())["frames"]) == 4


def test_a_scene_cloud_too_large_to_cluster_is_one_line(tmp_path, monkeypatch):
    import stbtools.segment as segment
    from stbtools.io.clouds import write_ply
    from stbtools.types import Cloud

    write_ply(tmp_path / "clouds" / "s.ply", Cloud(np.random.default_rng(0).normal(size=(500, 3)) * 0.01 + [0, 0, 0.4]))
    monkeypatch.setattr(segment, "MAX_CLUSTER_POINTS", 100)
    result = stb("segment", tmp_path / "clouds", tmp_path / "out")
    assert result.exit_code == 1 and "a scene cloud of 500 points is more than the 100" in result.output


@pytest.mark.parametrize("name", [".x.tmp", "a" * 300])
def test_names_that_cannot_name_an_output_fail_alone(tmp_path, name):
    pairs = _pairs(tmp_path / "pairs", ["good"])
    shutil.copy(pairs / "good.npz", pairs / f"{name[:250]}.npz")
    result = stb("complete", pairs, tmp_path / "out", "--method", "none")
    assert result.exit_code == 1 and "cannot name an output" in result.output
    assert (tmp_path / "out" / "good.ply").exists() and not list((tmp_path / "out").glob(".x*"))


def test_an_empty_ground_truth_is_named_and_leaves_nothing(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["good"])
    write_pair(pairs / "empty.npz", CompletionPair(np.random.default_rng(0).normal(size=(50, 3)) * 0.01 + [0, 0, 0.4],
                                                   np.zeros((0, 3)), np.eye(4)))  # fmt: skip
    result = stb("complete", pairs, tmp_path / "out", "--method", "none")
    assert result.exit_code == 1 and f"{pairs / 'empty.npz'}: the ground truth holds no points" in result.output
    assert not (tmp_path / "out" / "empty.ply").exists()


def test_a_frame_without_berries_is_an_empty_valid_result(frames_copy, tmp_path):
    import cv2

    ids = cv2.imread(str(frames_copy / "masks" / "000001.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(frames_copy / "masks" / "000001.png"), np.zeros_like(ids))
    (frames_copy / "masks" / "000001.json").unlink(missing_ok=True)
    result = stb("run", frames_copy, tmp_path / "run", "--config", _config(tmp_path, 'method = "none"'))
    assert result.exit_code == 0, result.output
    plan = json.loads((tmp_path / "run" / "plans" / "000001" / "plan.json").read_text())
    assert plan["status"] == "no_plan" and plan["reason"] == "no ripe berry in the scene"


def _config(tmp_path: Path, line: str) -> Path:
    path = tmp_path / "run.toml"
    path.write_text(f"[complete]\n{line}\n")
    return path


def test_workers_die_with_their_parent(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    script = f"""
import os, time
from stbtools.batch import ExecutionConfig, OutputFolder, Sample, execution, run_batch
def process(sample):
    open(os.path.join({str(tmp_path)!r}, f"worker-{{os.getpid()}}"), "w").close()
    time.sleep(60)
    return []
with execution(ExecutionConfig(workers=2)):
    run_batch([Sample(str(k), ()) for k in range(4)], process, OutputFolder({str(tmp_path / "out")!r}, "sleep", {{}}))
"""
    parent = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(list(tmp_path.glob("worker-*"))) < 2:
        time.sleep(0.05)
    workers = [int(p.name.split("-")[1]) for p in tmp_path.glob("worker-*")]
    assert len(workers) == 2
    parent.send_signal(signal.SIGKILL)  # the parent alone
    parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(pid) for pid in workers):
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in workers)


def _alive(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    status = open(f"/proc/{pid}/status").read() if os.path.exists(f"/proc/{pid}/status") else ""
    return "zombie" not in status


# --- OUT is a tree stbtools owns: no link followed, only its own files deleted, all or nothing ------


def _writer(root: Path, calls: list[str] | None = None):
    """A stage writing ``<sample>/x.txt`` (its own folder, as a frame's results) atomically."""

    def process(sample: Sample) -> list[str]:
        if calls is not None:
            calls.append(sample.id)
        write_bytes(root / sample.id / "x.txt", sample.id.encode())
        return [f"{sample.id}/x.txt"]

    return process


def _batch(out: Path, ids: str, overwrite: bool = False, calls: list[str] | None = None):
    output = OutputFolder(out, "square", {}, overwrite)
    return run_batch([Sample(k, ()) for k in ids], _writer(out, calls), output)


def _elsewhere(tmp_path: Path) -> Path:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    for k in range(6):
        (elsewhere / f"{k}.txt").write_text(str(k))
    (elsewhere / "x.txt").write_text("the user's")
    return elsewhere


def test_overwrite_does_not_delete_through_a_linked_frame_folder(tmp_path):
    out = tmp_path / "out"
    _batch(out, "ab")
    elsewhere = _elsewhere(tmp_path)
    before = _snapshot(elsewhere)
    shutil.rmtree(out / "a")
    (out / "a").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(OutputConflictError, match="'a' is a link"):
        _batch(out, "ab", overwrite=True)
    assert _snapshot(elsewhere) == before
    assert (out / MANIFEST).is_file() and (out / "b" / "x.txt").is_file()  # all or nothing
    (out / "a").unlink()
    assert [o.status for o in _batch(out, "ab", overwrite=True)] == ["done", "done"]  # then it can be rerun


def test_kept_and_resumed_samples_write_nothing_through_a_link(tmp_path):
    out = tmp_path / "out"
    _batch(out, "a")
    elsewhere = _elsewhere(tmp_path)
    before = _snapshot(elsewhere)
    shutil.rmtree(out / "a")
    (out / "a").symlink_to(elsewhere, target_is_directory=True)  # a kept frame's folder, now a link
    (out / "c").symlink_to(elsewhere, target_is_directory=True)  # a new frame's folder, a link
    outcomes = _batch(out, "abc")
    assert [o.status for o in outcomes] == ["failed", "done", "failed"]
    assert all("is a link" in outcomes[k].message for k in (0, 2))
    assert _snapshot(elsewhere) == before


def test_overwrite_checks_every_file_before_deleting_one(tmp_path):
    out = tmp_path / "out"
    _batch(out, "abc")
    (out / "b" / "x.txt").unlink()
    (out / "b" / "x.txt").mkdir()  # a listed output that is no longer a file
    before = _snapshot(out)
    with pytest.raises(OutputConflictError, match="not a file"):
        _batch(out, "abc", overwrite=True)
    assert _snapshot(out) == before  # nothing deleted, the manifest kept
    (out / "b" / "x.txt").rmdir()
    assert [o.status for o in _batch(out, "abc", overwrite=True)] == ["done"] * 3


def test_a_users_empty_folders_and_tmp_files_stay(tmp_path):
    out = tmp_path / "out"
    _batch(out, "ab")
    (out / "mine").mkdir()
    (out / ".notes.tmp").write_text("mine")
    (out / "a" / ".draft.tmp").write_text("mine")
    (out / "a" / f"{TEMP_PREFIX}x.txt.abc.tmp").write_text("left by a killed run")
    _batch(out, "ab")
    assert not (out / "a" / f"{TEMP_PREFIX}x.txt.abc.tmp").exists()
    _batch(out, "ab", overwrite=True)
    assert (out / "mine").is_dir() and (out / ".notes.tmp").read_text() == "mine"
    assert (out / "a" / ".draft.tmp").read_text() == "mine"


def test_a_users_file_is_not_replaced_when_its_sample_appears(tmp_path):
    out = tmp_path / "out"
    _batch(out, "a")
    (out / "g").mkdir()
    (out / "g" / "x.txt").write_text("the user's")
    outcomes = _batch(out, "ag")
    assert outcomes[1].status == "failed" and "no stbtools run wrote it" in outcomes[1].message
    assert (out / "g" / "x.txt").read_text() == "the user's"
    # A file stbtools wrote is replaced when its sample is redone.
    (out / "a" / "x.txt").write_text("changed")
    assert _batch(out, "a")[0].status == "done" and (out / "a" / "x.txt").read_text() == "a"


def test_a_failed_samples_own_files_may_be_rewritten(tmp_path):
    out = tmp_path / "out"

    def half(sample: Sample) -> list[str]:
        write_bytes(out / "h.txt", b"half")
        raise InputError("fails after writing")

    run_batch([Sample("h", ())], half, OutputFolder(out, "square", {}))

    def whole(sample: Sample) -> list[str]:
        write_bytes(out / "h.txt", b"whole")
        return ["h.txt"]

    assert run_batch([Sample("h", ())], whole, OutputFolder(out, "square", {}))[0].status == "done"


def test_output_through_a_symlinked_path_of_the_input_is_refused(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "a.txt").write_text("input")
    (tmp_path / "link").symlink_to(frames, target_is_directory=True)
    with pytest.raises(OutputConflictError, match="is the input"):
        OutputFolder(tmp_path / "link", "square", {}, overwrite=True, inputs=(frames,))
    with pytest.raises(OutputConflictError, match="holds the input"):
        OutputFolder(tmp_path, "square", {}, overwrite=True, inputs=(tmp_path / "link" / "a.txt",))


def test_output_as_a_bind_mount_of_the_input_is_refused(tmp_path):
    frames, mount = tmp_path / "frames", tmp_path / "mount"
    frames.mkdir()
    mount.mkdir()
    (frames / "a.txt").write_text("input")
    if subprocess.run(["mount", "--bind", str(frames), str(mount)], capture_output=True).returncode:
        pytest.skip("bind mounts need privileges this run does not have")
    try:
        with pytest.raises(OutputConflictError, match="is the input"):
            OutputFolder(mount, "square", {}, overwrite=True, inputs=(frames,))
    finally:
        subprocess.run(["umount", str(mount)], check=True)
    assert (frames / "a.txt").read_text() == "input"


def test_a_run_refused_before_its_first_sample_leaves_out_as_it_was(tmp_path):
    pairs = _pairs(tmp_path / "pairs", ["a", "b"])
    out = tmp_path / "out1"
    assert stb("complete", tmp_path / "nonexistent", out).exit_code == 2
    assert not out.exists()
    assert stb("complete", pairs, out, "--method", "none").exit_code == 0  # not "another config"
    before = (out / MANIFEST).read_bytes()
    other = _pairs(tmp_path / "other", ["c"])
    result = stb("complete", other, out, "--method", "none")
    assert result.exit_code == 2 and "holds results of other inputs" in result.output
    assert (out / MANIFEST).read_bytes() == before
    assert read_manifest(out / MANIFEST).runs[-1].ended is not None


def test_dataset_split_never_writes_onto_an_input_or_an_existing_file(tmp_path):
    pairs = _pairs(tmp_path / "pairs", [f"partial_{k:05d}" for k in range(10)])
    before = _snapshot(pairs)
    for extra in ((), ("--overwrite",)):
        result = stb("dataset", "split", pairs, pairs / "partial_00000.npz", *extra)
        assert result.exit_code == 2 and "one of the pairs being split" in result.output
    assert _snapshot(pairs) == before
    thesis = tmp_path / "thesis.tex"
    thesis.write_text("chapter 1")
    result = stb("dataset", "split", pairs, thesis)
    assert result.exit_code == 2 and "pass --overwrite" in result.output and thesis.read_text() == "chapter 1"
    assert stb("dataset", "split", pairs, thesis, "--overwrite").exit_code == 0
    assert set(json.loads(thesis.read_text())) >= {"train", "val", "test"}


def test_dataset_split_and_report_take_the_folder_lock(tmp_path):
    pairs = _pairs(tmp_path / "pairs", [f"p{k}" for k in range(10)])
    with folder_lock(tmp_path / "splits"):
        result = stb("dataset", "split", pairs, tmp_path / "splits" / "split.json")
        assert result.exit_code == 2 and "another stbtools process is writing" in result.output
    assert stb("complete", pairs, tmp_path / "results" / "c", "--method", "none").exit_code == 0
    with folder_lock(tmp_path / "report"):
        result = stb("report", tmp_path / "results", tmp_path / "report")
        assert result.exit_code == 2 and "another stbtools process is writing" in result.output


def test_cad_import_refuses_to_replace_its_own_input(tmp_path):
    mesh = tmp_path / "m.ply"
    assert stb("cad", "generate", mesh).exit_code == 0
    before = mesh.read_bytes()
    result = stb("cad", "import", mesh, mesh, "--from-mm", "--overwrite")
    assert result.exit_code == 2 and "is INPUT itself" in result.output
    assert mesh.read_bytes() == before
