"""Every ```python block of README.md and docs/ runs: the blocks of one page in order, in one
namespace (a page reads top to bottom), in a temporary folder holding the files its blocks name,
made here (a `synth scenes` output, a RealSense recording) or taken from the published seed data."""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import seed_data_dir

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.M | re.S)


def blocks(page: Path) -> list[tuple[int, str]]:
    """(first line number, code) of each python block of a Markdown page."""
    text = page.read_text()
    return [(text.count("\n", 0, m.start(1)) + 1, m.group(1)) for m in BLOCK.finditer(text)]


PAGES_WITH_CODE = [p for p in PAGES if blocks(p)]


@pytest.fixture(scope="session")
def synth_scenes(tmp_path_factory) -> Path:
    """One scene of `stbtools synth scenes` (frames/, coco.json, pairs/...)."""
    from stbtools.synth.dataset import SynthConfig, synthesize_folder

    out = tmp_path_factory.mktemp("docs") / "scenes"
    synthesize_folder(out, SynthConfig(count=1, seed=0))
    return out


def _frames(name: str) -> Callable[[Path, Path], None]:
    def make(scenes: Path, work: Path) -> None:
        shutil.copytree(scenes / "frames", work / name)

    return make


def _captures_with_detections(scenes: Path, work: Path) -> None:
    from stbtools.io.frames import read_frame

    shutil.copytree(scenes / "frames", work / "captures")
    shutil.copy(scenes / "coco.json", work / "captures" / "detections.json")
    frame = read_frame(work / "captures", "000000")
    np.save(work / "depth.npy", frame.depth)


def _recording(scenes: Path, work: Path) -> None:
    pytest.importorskip("pyrealsense2", reason="the capture page's recording needs stbtools[realsense]")
    from helpers import record_realsense

    record_realsense(work / "run3.db3", frames=5)


# What each page's blocks read, made from a `synth scenes` output...
MADE = {
    "README.md": [_frames("captures")],
    "docs/denoise-segment.md": [_captures_with_detections],
    "docs/report.md": [_frames("frames")],
    "docs/capture/README.md": [_recording],
}
# ... or taken from the published seed data.
SEED = {
    "docs/annotate.md": ["template/strawberry_fruit.xyz"],
    "docs/complete.md": ["test/processed_dataset_757.npz"],
}


def test_every_page_with_code_is_found():
    found = {str(p.relative_to(ROOT)) for p in PAGES_WITH_CODE}
    assert set(MADE) | set(SEED) <= found
    assert sum(len(blocks(p)) for p in PAGES_WITH_CODE) >= 8


@pytest.mark.parametrize("page", PAGES_WITH_CODE, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_python_blocks_of_a_page_run(page, tmp_path, monkeypatch, synth_scenes):
    name = str(page.relative_to(ROOT))
    work = tmp_path / "work"
    work.mkdir()
    for make in MADE.get(name, []):
        make(synth_scenes, work)
    seed = seed_data_dir()
    for rel in SEED.get(name, []):
        if not (seed / rel).is_file():
            pytest.skip(f"{name} reads {rel} of the published seed data, not found at {seed} (set STB_SEED_DATA)")
        shutil.copy(seed / rel, work / Path(rel).name)
    monkeypatch.chdir(work)
    namespace: dict = {"__name__": "__docs__"}
    for line, code in blocks(page):
        exec(compile(code, f"{name}, block at line {line}", "exec"), namespace)
