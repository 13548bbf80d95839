"""The label review page in a real browser (Debian's chromium, driven by playwright), and
`annotate apply` on what the reviewer exported."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import labelled_pairs
from typer.testing import CliRunner

from stbtools.cli.main import app
from stbtools.errors import InputError
from stbtools.geometry import transform_points
from stbtools.io.clouds import read_pair
from stbtools.io.documents import read_decisions

runner = CliRunner()
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# What the probe of this machine kind found to work for headless chromium as root, plus software WebGL.
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # fmt: skip


def stb(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def checked(tmp_path_factory) -> tuple[Path, Path, dict[str, str]]:
    root = tmp_path_factory.mktemp("review")
    kinds = labelled_pairs(root / "labels")
    result = stb("annotate", "check", root / "labels", root / "qa")
    assert result.exit_code == 0, result.output
    return root / "labels", root / "qa", kinds


def test_the_page_is_self_contained_and_escapes_sample_names(checked):
    _, qa, kinds = checked
    page = (qa / "review.html").read_text()
    assert "<script src=" not in page  # nothing is fetched: plotly.js is inside
    assert all(name in page for name in kinds) and len(page) > 1_000_000


def test_a_reviewer_decides_in_the_browser_and_apply_writes_the_decisions(checked, tmp_path):
    playwright = pytest.importorskip(
        "playwright.sync_api", reason="the playwright driver is installed by scripts/setup"
    )
    if not Path(CHROMIUM).exists():
        pytest.skip("chromium is installed by scripts/setup (Debian's package)")
    labels, qa, kinds = checked
    samples = sorted(kinds)
    wanted = {samples[0]: "reject", samples[5]: "fitted", samples[1]: "accept"}
    with playwright.sync_playwright() as driver:
        browser = driver.chromium.launch(executable_path=CHROMIUM, args=BROWSER_ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 800}, accept_downloads=True)
        page.goto((qa / "review.html").as_uri())
        for index, sample in enumerate(samples):  # every sample's 3-D view draws something
            page.click(f"a.show[data-index='{index}']")
            page.wait_for_timeout(300)
            shot = cv2.imdecode(np.frombuffer(page.locator("#viewer").screenshot(), np.uint8), cv2.IMREAD_COLOR)
            red = (shot[:, :, 2] > 150) & (shot[:, :, 1] < 90) & (shot[:, :, 0] < 90)  # the partial's points
            assert red.sum() > 200, f"{sample}: the 3-D view is blank"
        for sample, decision in wanted.items():
            page.check(f"input[name$='-{sample}'][value='{decision}']")
        assert page.inner_text("#decided") == f"3 of {len(samples)} decided"
        with page.expect_download() as download:
            page.click("#export")
        download.value.save_as(tmp_path / "decisions.json")
        browser.close()
    decisions = {d.sample: d for d in read_decisions(tmp_path / "decisions.json").decisions}
    assert {s: d.decision for s, d in decisions.items()} == wanted
    result = stb("annotate", "apply", tmp_path / "decisions.json", labels, tmp_path / "fixed")
    assert result.exit_code == 0, result.output
    assert "6 accepted, 1 moved to the fitted pose, 1 rejected (5 without a decision: keep)" in result.output
    assert not (tmp_path / "fixed" / f"{samples[0]}.npz").exists()
    kept, original = read_pair(tmp_path / "fixed" / f"{samples[1]}.npz"), read_pair(labels / f"{samples[1]}.npz")
    assert np.array_equal(kept.complete, original.complete) and np.array_equal(kept.transform, original.transform)
    fitted, before = read_pair(tmp_path / "fixed" / f"{samples[5]}.npz"), read_pair(labels / f"{samples[5]}.npz")
    correction = np.asarray(decisions[samples[5]].fitted_transform)
    np.testing.assert_allclose(fitted.complete, transform_points(correction, before.complete), atol=1e-12)
    np.testing.assert_allclose(fitted.transform, correction @ before.transform, atol=1e-12)
    # the shifted label moved back towards the truth: its partial now lies nearer its ground truth
    record = next(r for r in json.loads((qa / "qa.json").read_text()) if r["sample"] == samples[5])
    assert record["fitted_shift_mm"] > 5
    changes = {c["sample"]: c for c in json.loads((tmp_path / "fixed" / "changes.json").read_text())["samples"]}
    assert changes[samples[5]]["moved_mm"] > 5 and changes[samples[2]]["decided"] is False


def test_bad_decision_files_are_one_line(tmp_path):
    path = tmp_path / "d.json"
    for doc, message in (([1], "not a review page's decisions"),
                         ({"kind": "label-decisions", "decisions": [{"sample": "a", "decision": "maybe"}]}, "one of accept, reject, fitted"),
                         ({"kind": "label-decisions", "decisions": [{"sample": "a", "decision": "fitted", "fitted_transform": [[2, 0, 0, 0]] * 4}]}, "is not a rigid transform")):  # fmt: skip
        path.write_text(json.dumps(doc))
        with pytest.raises(InputError, match=message):
            read_decisions(path)
