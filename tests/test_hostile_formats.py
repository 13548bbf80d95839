"""Hostile input to the project's own formats and to whole commands.

Property tests feed random JSON values into every field of the files stbtools writes and reads back
(scene.json, instances.json, truth.json, camera.json, pose files, split files, the run TOML, the
manifest and batch log of an output folder, the report's inputs): each gives a valid object or the
typed error, never another exception. Per-command tests run a batch holding one bad file of each
kind and check that every good file is processed and every bad one named on its own line.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from stbtools.batch import LOG, MANIFEST, OutputFolder, Sample, run_batch
from stbtools.cli.main import app
from stbtools.config import from_mapping
from stbtools.errors import ConfigError, InputError, OutputConflictError, StbError
from stbtools.io.clouds import CompletionPair, write_pair, write_ply
from stbtools.io.frames import parse_camera
from stbtools.io.poses import read_pose
from stbtools.io.scene import read_scene
from stbtools.io.truth import read_truth
from stbtools.pipeline import PipelineConfig
from stbtools.report.assemble import assemble
from stbtools.types import Cloud

FAST = settings(max_examples=60, deadline=2000, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])  # fmt: skip
runner = CliRunner()

scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=False),
                    st.text(max_size=12), st.just(float("1e308")), st.just(-0.0))  # fmt: skip
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5), max_leaves=20)  # fmt: skip


def stb(*args):
    return runner.invoke(app, [str(a) for a in args])


def _write(path: Path, doc: object) -> Path:
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hostile")
    write_ply(root / "a.ply", Cloud(np.random.default_rng(0).normal(size=(40, 3)) * 0.01 + [0, 0, 0.4]))
    return root


# --- the project's formats: a valid object or the typed error ---------------------------------------


instance = st.fixed_dictionaries({}, optional={"id": json_values, "label": st.sampled_from(["ripe", "unripe", "x", 3]),
                                               "cloud": st.sampled_from(["a.ply", "../a.ply", "/a.ply", "", 7, None]),
                                               "completed": json_values, "file": json_values})  # fmt: skip


@FAST
@given(doc=st.one_of(json_values, st.fixed_dictionaries({"instances": st.lists(instance | json_values, max_size=4)},
                                                      optional={"camera_to_base": json_values, "scene_cloud": json_values})))  # fmt: skip
def test_scene_files(folder, doc):
    try:
        scene = read_scene(_write(folder / "scene.json", doc))
    except InputError:
        return
    assert all(b.points.shape[1] == 3 for b in scene.berries)


berry = st.fixed_dictionaries({}, optional={"id": json_values, "label": st.sampled_from(["ripe", "unripe", 5]),
                                            "centre_m": json_values, "semi_axes_m": json_values, "rotation": json_values})  # fmt: skip


@FAST
@given(doc=st.one_of(json_values, st.fixed_dictionaries({"berries": st.lists(berry, max_size=3)},
                                                      optional={"camera": json_values, "camera_to_base": json_values})))  # fmt: skip
def test_truth_files(folder, doc):
    try:
        truth = read_truth(_write(folder / "truth.json", doc))
    except InputError:
        return
    assert len(truth.berries) == len(truth.ids)


@FAST
@given(doc=st.dictionaries(st.sampled_from(["width", "height", "fx", "fy", "cx", "cy", "depth_scale", "model", "distortion"]),
                           json_values))  # fmt: skip
def test_camera_files(doc):
    try:
        camera = parse_camera(doc, "camera.json")
    except InputError:
        return
    assert camera.fx > 0 and np.isfinite([camera.cx, camera.cy]).all()


@FAST
@given(doc=json_values, text=st.text(max_size=200))
def test_pose_files(folder, doc, text):
    for path in (_write(folder / "pose.json", doc), folder / "pose.csv"):
        if path.suffix == ".csv":
            path.write_text(text)
        try:
            pose = read_pose(path)
        except InputError:
            continue
        assert pose.shape == (4, 4) and np.isfinite(pose).all()


@FAST
@given(doc=st.dictionaries(st.sampled_from(["segment", "complete", "plan", "other"]), json_values))
def test_run_configs(doc):
    try:
        config = from_mapping(PipelineConfig, doc)
    except ConfigError:
        return
    assert isinstance(config, PipelineConfig)


@FAST
@given(manifest=json_values, log=st.lists(json_values, max_size=4), raw=st.binary(max_size=40))
def test_output_folders_with_broken_records_open_or_refuse(tmp_path_factory, manifest, log, raw):
    root = tmp_path_factory.mktemp("out")
    (root / MANIFEST).write_text(json.dumps(manifest))
    (root / LOG).write_bytes(b"\n".join(json.dumps(r).encode() for r in log) + b"\n" + raw)
    try:
        output = OutputFolder(root, "square", {})
    except OutputConflictError:
        return
    (outcome,) = run_batch([Sample("a", ())], lambda s: [], output)  # a resume over whatever the log held
    assert outcome.status in ("done", "skipped")


@FAST
@given(manifest=json_values, record=json_values, metrics=json_values, qa=json_values)
def test_the_report_survives_every_broken_part(tmp_path_factory, manifest, record, metrics, qa):
    root = tmp_path_factory.mktemp("results")
    stage = root / "stage"
    stage.mkdir()
    doc = manifest if not isinstance(manifest, dict) else {"tool": "stbtools", **manifest}
    _write(stage / MANIFEST, doc)
    (stage / LOG).write_text(json.dumps(record) + "\n")
    _write(stage / "a.metrics.json", metrics)
    _write(stage / "qa.json", qa)
    report = assemble(root)  # never raises: what cannot be read is listed as missing
    assert isinstance(report["missing"], list)


@FAST
@given(lines=st.lists(json_values, max_size=4))
def test_validate_survives_odd_log_lines(tmp_path_factory, lines):
    root = tmp_path_factory.mktemp("done")
    _write(root / MANIFEST, {"tool": "stbtools", "stage": "x", "config": {}})
    (root / LOG).write_text("".join(json.dumps(line) + "\n" for line in lines))
    result = stb("dataset", "validate", root)
    assert result.exit_code in (0, 1, 2) and "Traceback" not in result.output


# --- whole commands: every good file done, every bad one named -------------------------------------


def _pair(path: Path, seed: int) -> None:
    v = np.random.default_rng(seed).normal(size=(893, 3))
    complete = 0.016 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.0, 0.0, 0.4]
    write_pair(path, CompletionPair(complete[complete[:, 2] < 0.4][:300], complete, np.eye(4)))


BAD_PARTIALS = {
    "empty.npz": lambda p: p.write_bytes(b""),
    "text.npz": lambda p: p.write_text("not a zip at all"),
    "plain.npz": lambda p: np.save(p.with_suffix(".npy"), np.zeros((5, 3))) or p.with_suffix(".npy").rename(p),
    "cut.npz": lambda p: (_pair(p, 9), p.write_bytes(p.read_bytes()[:200])),
    "nan.ply": lambda p: p.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\nnan 0 0\n"),
    "negative.ply": lambda p: p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex -5\nproperty float x\nend_header\n"),
    "few.ply": lambda p: write_ply(p, Cloud(np.zeros((3, 3)))),
    "millimetres.ply": lambda p: write_ply(p, Cloud(np.random.default_rng(1).normal(size=(60, 3)) * 20 + [0, 0, 400])),
    "fifo.npz": lambda p: os.mkfifo(p),
}  # fmt: skip


def test_complete_processes_every_good_partial_and_names_every_bad_one(tmp_path):
    src = tmp_path / "partials"
    src.mkdir()
    for k in range(2):
        _pair(src / f"good{k}.npz", k)
    for name, make in BAD_PARTIALS.items():
        make(src / name)
    result = stb("complete", src, tmp_path / "out", "--method", "ellipsoid")
    assert result.exit_code == 1, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    for name in BAD_PARTIALS:
        assert sum(Path(name).stem in line.split(":")[1] for line in errors) == 1, (name, errors)
    assert len(errors) == len(BAD_PARTIALS)
    assert sorted(p.name for p in (tmp_path / "out").glob("*.ply")) == ["good0.ply", "good1.ply"]
    assert "Traceback" not in result.output and "Aborted" not in result.output


def test_segment_processes_every_good_frame_and_names_every_bad_one(frames_copy, tmp_path):
    (frames_copy / "depth" / "000001.png").write_bytes(b"")  # empty depth
    (frames_copy / "masks" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n")  # a mask cut after its signature
    shutil.copy(frames_copy / "rgb" / "000000.png", frames_copy / "rgb" / "000003.png")  # no depth at all
    result = stb("segment", frames_copy, tmp_path / "out")
    assert result.exit_code == 1, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert [line.split(":")[1].strip() for line in errors] == ["000001", "000002", "000003"]
    assert (tmp_path / "out" / "000000" / "instances.json").exists()


def test_a_file_as_output_folder_and_a_read_only_folder_are_one_line(tmp_path):
    src = tmp_path / "partials"
    _pair(src / "a.npz", 0)
    (tmp_path / "file").write_text("x")
    for command in (["complete", src, tmp_path / "file", "--method", "none"], ["report", src, tmp_path / "file"]):
        result = stb(*command)
        assert result.exit_code == 2 and "Traceback" not in result.output, result.output
        assert len([line for line in result.output.splitlines() if line.startswith("error:")]) == 1
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user who can write anywhere (root)")
        result = stb("complete", src, locked / "out", "--method", "none")
        assert result.exit_code == 2 and "Permission denied" in result.output
    finally:
        locked.chmod(0o700)


def test_a_second_writer_is_refused_while_the_first_holds_the_folder(tmp_path):
    with OutputFolder(tmp_path / "out", "square", {}) as out:
        out.begin()
        with pytest.raises(OutputConflictError, match="another stbtools process is writing"):
            with OutputFolder(tmp_path / "out", "square", {}):
                pass
    with OutputFolder(tmp_path / "out", "square", {}):  # released
        pass


def test_an_unexpected_error_in_a_sample_fails_that_sample_only(tmp_path):
    output = OutputFolder(tmp_path / "out", "square", {})

    def process(sample: Sample) -> list[str]:
        if sample.id == "b":
            raise EOFError("the data ends early")
        (output.root / f"{sample.id}.txt").write_text(sample.id)
        return [f"{sample.id}.txt"]

    outcomes = run_batch([Sample(k, ()) for k in "abc"], process, output)
    assert [o.status for o in outcomes] == ["done", "failed", "done"]
    assert outcomes[1].message == "unexpected EOFError: the data ends early"


def test_typed_errors_stay_typed():
    assert issubclass(InputError, StbError) and issubclass(ConfigError, StbError)
