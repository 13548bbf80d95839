"""Shared fixtures: generated frames with known berries, and the published seed data when present."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from stbtools.synth.ellipsoid_scenes import write_frames


def seed_data_dir() -> Path:
    """``$STB_SEED_DATA``, else ``../shared/seed-data`` beside the repository."""
    return Path(os.environ.get("STB_SEED_DATA", Path(__file__).resolve().parents[2] / "shared" / "seed-data"))


@pytest.fixture
def seed_data() -> Path:
    path = seed_data_dir()
    if not path.is_dir():
        pytest.skip(f"published seed data not found at {path} (set STB_SEED_DATA)")
    return path


@pytest.fixture(scope="session")
def synthetic_frames(tmp_path_factory) -> Path:
    """A frames folder of three seeded 640x480 scenes with masks/ and truth/ (do not modify)."""
    folder = tmp_path_factory.mktemp("frames")
    write_frames(folder, count=3, seed=7)
    return folder


@pytest.fixture
def frames_copy(synthetic_frames, tmp_path) -> Path:
    """A private copy of the synthetic frames folder, free to break."""
    return Path(shutil.copytree(synthetic_frames, tmp_path / "frames"))
