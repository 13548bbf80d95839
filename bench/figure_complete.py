"""The picture of docs/complete.md: every completion method on three published test pairs.

    .venv/bin/python bench/figure_complete.py [--data ../shared/seed-data/test] [--out docs/img/complete_methods.png]

Rows: the pairs where the default method does best, at its median and worst (by CD-L1 against the
published label); columns: the methods, most accurate first. Each panel is the view from the side
(x across, z the depth away from the camera at the top), where the hidden half shows: the partial
(blue), the completion (orange) and the label (grey), with the sample's CD-L1.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from stbtools.complete import METHODS, CompleteConfig, make_completer
from stbtools.io.clouds import read_pair
from stbtools.metrics import chamfer_l1

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "seed-data" / "test")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "complete_methods.png")
    args = parser.parse_args()
    files = sorted(args.data.glob("*.npz"))
    pairs = [read_pair(p) for p in files]
    partials = [p.partial for p in pairs]
    completed = {
        name: make_completer(CompleteConfig(name)).complete(partials)  # type: ignore[arg-type]
        for name in METHODS
    }
    default = next(iter(METHODS))
    scores = {
        name: [1e3 * chamfer_l1(c, p.complete) for c, p in zip(clouds, pairs)] for name, clouds in completed.items()
    }
    order = np.argsort(scores[default])
    rows = [order[0], order[len(order) // 2], order[-1]]
    figure, axes = plt.subplots(len(rows), len(METHODS), figsize=(2.2 * len(METHODS), 2.3 * len(rows)), dpi=110)
    for r, k in enumerate(rows):
        centre = pairs[k].complete.mean(axis=0)
        for c, name in enumerate(METHODS):
            ax = axes[r, c]
            for cloud, colour, size in (
                (pairs[k].complete, "0.6", 2),
                (completed[name][k], "#ff7f0e", 2),
                (pairs[k].partial, "#1f77b4", 3),
            ):
                points = 1e3 * (cloud - centre)
                ax.scatter(points[:, 0], points[:, 2], s=size, c=colour, linewidths=0, alpha=0.6)
            ax.set_aspect("equal")
            ax.set_xlim(-28, 28)
            ax.set_ylim(-28, 28)
            ax.tick_params(labelsize=6)
            ax.set_title(f"{name}: {scores[name][k]:.2f} mm", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{files[k].stem}\nz, mm", fontsize=7)
    figure.suptitle("side views (x, z; camera at the bottom): partial blue, completion orange, label grey", fontsize=9)
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
