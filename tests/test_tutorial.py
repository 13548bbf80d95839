"""docs/tutorial.md, run literally: every `stbtools` line of its bash blocks, in order, in an empty
folder, each of which must succeed; the time each takes is printed (`pytest -s`)."""

from __future__ import annotations

import json
import re
import shlex
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from stbtools.cli.main import app

TUTORIAL = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"
SEED_DATA = Path(__file__).resolve().parents[2] / "shared" / "seed-data"


def tutorial_commands() -> list[list[str]]:
    """The arguments of every `stbtools` line of the tutorial's bash blocks, in order."""
    blocks = re.findall(r"```bash\n(.*?)```", TUTORIAL.read_text(), re.S)
    lines = [line.strip() for block in blocks for line in block.splitlines()]
    return [shlex.split(line)[1:] for line in lines if line.startswith("stbtools ")]


def test_the_tutorial_has_every_step():
    verbs = {
        " ".join(args[:2]) if args[0] in ("synth", "dataset", "annotate") else args[0] for args in tutorial_commands()
    }
    for step in ("demo", "synth scenes", "run", "segment", "complete", "view", "evaluate", "report",
                 "annotate align", "annotate check", "annotate apply"):  # fmt: skip
        assert step in verbs, step


@pytest.mark.slow
def test_the_tutorial_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if SEED_DATA.is_dir():
        (tmp_path / "seed-data").symlink_to(SEED_DATA)
    runner, times, skipped = CliRunner(), [], []
    for args in tutorial_commands():
        if "seed-data" in " ".join(args) and not SEED_DATA.is_dir():
            skipped.append(" ".join(args))
            continue
        if args[:2] == ["annotate", "apply"]:
            # What the review page's "Export decisions" saves; here: take the fitted pose of the first.
            qa = json.loads((tmp_path / "tut" / "qa" / "qa.json").read_text())
            first = qa[0]
            decision = {"sample": first["sample"], "decision": "fitted", "fitted_transform": first["fitted_transform"]}
            doc = {"tool": "stbtools", "kind": "label-decisions", "decisions": [decision]}
            (tmp_path / "decisions.json").write_text(json.dumps(doc))
        start = time.perf_counter()
        result = runner.invoke(app, args)
        times.append((time.perf_counter() - start, " ".join(args)))
        assert result.exit_code == 0, f"stbtools {' '.join(args)}\n{result.output}"
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert not errors, f"stbtools {' '.join(args)}: {errors}"  # the tutorial runs with no error line
    assert (tmp_path / "tut-report" / "index.html").is_file()
    assert json.loads((tmp_path / "tut" / "fixed" / "changes.json").read_text())["samples"]
    for seconds, line in times:
        print(f"{seconds:6.1f} s  stbtools {line}")
    print(f"{sum(s for s, _ in times):6.1f} s  the whole tutorial")
    if skipped:
        pytest.skip(f"{SEED_DATA} is absent, so these were not run: {'; '.join(skipped)}")
