"""The pictures of a report: distributions of the completion metrics and renders of samples.

matplotlib only (no display, no system packages); PNGs are written without a version stamp so
that the same numbers give the same bytes.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from stbtools.io.atomic import write_bytes
from stbtools.optional import require

COLOURS = {"partial": "#1f77b4", "completed": "#ff7f0e", "ground truth": "#333333"}
# Two views of a berry in the camera frame (x right, y down, z forward): what the camera sees,
# and from the side, where a completion's back half shows.
VIEWS = (("camera view (x right, y down)", 0, 1), ("side view (z right, y down)", 2, 1))


def _figure(width_in: float, height_in: float):
    require("matplotlib", "report")
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=100)


def _save(figure, path: Path) -> None:
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", metadata={"Software": None})
    write_bytes(path, buffer.getvalue())


def distributions(
    path: Path, methods: dict[str, dict[str, list[float]]], baseline: dict[str, dict[str, list[float]]] | None = None
) -> None:
    """CDFs of CD-L1 (mm) and of the F-score at 2 mm (%) per method; a baseline's dashed.

    ``methods`` maps a method to ``{"cd_l1_mm": [...], "fscore_2mm": [...]}``, one value per sample.
    """
    figure = _figure(10, 3.6)
    panels = (("cd_l1_mm", "CD-L1 (mm)", 1.0), ("fscore_2mm", "F-score at 2 mm (%)", 100.0))
    for k, (key, label, scale) in enumerate(panels):
        ax = figure.add_subplot(1, 2, k + 1)
        for runs, style, suffix in ((methods, "-", ""), (baseline or {}, "--", " (baseline)")):
            for colour, (method, values) in zip(_cycle(), sorted(runs.items())):
                data = np.sort(np.asarray([v for v in values.get(key, []) if v is not None], np.float64)) * scale
                if len(data):
                    ax.step(
                        data,
                        np.arange(1, len(data) + 1) / len(data),
                        style,
                        where="post",
                        color=colour,
                        label=f"{method}{suffix} (n={len(data)})",
                    )
        ax.set_xlabel(label)
        ax.set_ylabel("share of samples at or below")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right" if key == "cd_l1_mm" else "upper left")
    _save(figure, path)


def _cycle() -> list[str]:
    return ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def render_sample(path: Path, title: str, clouds: dict[str, np.ndarray]) -> None:
    """Two views of one sample, its clouds overlaid (``partial``, ``completed``, ``ground truth``:
    (n, 3) metres, camera frame), centred on the ground truth (or the completion), in mm."""
    figure = _figure(7.2, 3.4)
    centre = clouds.get("ground truth", clouds.get("completed", next(iter(clouds.values())))).mean(axis=0)
    order = [name for name in ("ground truth", "completed", "partial") if name in clouds]
    for k, (name, u, v) in enumerate(VIEWS):
        ax = figure.add_subplot(1, 2, k + 1)
        for cloud_name in order:
            points = 1e3 * (clouds[cloud_name] - centre)
            ax.scatter(
                points[:, u],
                points[:, v],
                s=3 if cloud_name == "partial" else 2,
                c=COLOURS[cloud_name],
                alpha={"partial": 0.9, "completed": 0.35, "ground truth": 0.5}[cloud_name],
                label=cloud_name,
                linewidths=0,
            )
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("mm", fontsize=8)
        ax.tick_params(labelsize=7)
        if k == 0:
            ax.legend(fontsize=7, loc="upper right", markerscale=3)
    figure.suptitle(title, fontsize=10)
    _save(figure, path)
