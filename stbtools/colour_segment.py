"""Built-in colour segmenter: strawberry instances from an RGB image when no detector masks exist.

The method is deliberately simple and fast (a 1280x720 frame in a few milliseconds):

1. Threshold HSV into two disjoint hue bands: *ripe* (red, wrapping around hue 0) and *unripe*
   (orange through yellow to green). Saturation and value floors drop the grey wall, white flowers,
   the pale calyx, metal and shadow.
2. Open (removes speckle and thin stems, wires and the monitor's red trim) and close (bridges seeds
   and specular highlights) each band mask, then take connected components.
3. Split touching berries: a component whose distance transform has several separated peaks is
   cut between them (nearest-peak assignment), but only where the neck between peaks is narrow.
4. Keep a piece only if its size, solidity and elongation look like a berry and its colours look
   like the class: a ripe berry has a deep-red core; an unripe berry shades from yellow/orange at
   the tip to green at the shoulders, which neither a uniform green leaf nor a yellow object shows.

Hue, saturation and value use OpenCV's 8-bit ranges throughout: H 0..179 (degrees / 2), S and V 0..255.
Sizes are given in pixels of a 640x480 reference image and scale with the image (lengths with the
square root of the area ratio), or as fractions of the image area.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from stbtools.errors import InputError
from stbtools.types import Instance, Ripeness

_REFERENCE_AREA_PX = 640 * 480


@dataclass(frozen=True)
class ColourSegmentConfig:
    """Thresholds of :func:`segment_by_colour`; defaults are tuned on the lab rig's real frames.

    Hues are OpenCV 8-bit hue (0..179, i.e. degrees / 2), saturations and values are 0..255,
    kernel sizes are pixels at 640x480 (scaled with the image), areas are fractions of the image.
    """

    # --- ripe band: red, hue in [0, ripe_hue_max] or [ripe_hue_wrap_min, 179] ---
    ripe_hue_max: int = 14
    """Upper hue of the ripe band (H units). Reaches into orange for pale or unevenly lit ripe
    berries; above it begins the unripe band."""
    ripe_hue_wrap_min: int = 165
    """Lower hue of the ripe band's wrapped part (H units): magenta-red."""
    ripe_sat_min: int = 90
    """Minimum saturation of a ripe pixel (S units). Below it: wall, calyx, highlights."""
    ripe_val_min: int = 50
    """Minimum value of a ripe pixel (V units). Below it: the dark box and shadows."""
    ripe_core_hue_max: int = 8
    """Deep-red core: hue in [0, ripe_core_hue_max] or [ripe_core_hue_wrap_min, 179] (H units)."""
    ripe_core_hue_wrap_min: int = 172
    """Lower hue of the wrapped part of the deep-red core (H units)."""
    ripe_core_sat_min: int = 120
    """Minimum saturation of a deep-red core pixel (S units)."""
    ripe_core_val_min: int = 65
    """Minimum value of a deep-red core pixel (V units). Lit fruit is brighter than the dark red
    panel and monitor trim, which then have no core."""
    ripe_min_core_fraction: float = 0.25
    """Minimum fraction (0..1) of a ripe piece's band pixels that are deep-red core. Rejects
    orange-brown wood, whose hue sits in the ripe band but never in the core."""

    # --- unripe band: orange to green, hue in [unripe_hue_min, unripe_hue_max] ---
    unripe_hue_min: int = 15
    """Lower hue of the unripe band (H units), just above ``ripe_hue_max``."""
    unripe_hue_max: int = 46
    """Upper hue of the unripe band (H units). Bluer greens are only leaves and stems."""
    unripe_sat_min: int = 130
    """Minimum saturation of an unripe pixel (S units). Unripe fruit is more saturated than the
    pale calyx and most lit leaves."""
    unripe_val_min: int = 55
    """Minimum value of an unripe pixel (V units). Below it: the dark olive box and shaded leaves."""
    unripe_yellow_hue_max: int = 30
    """Hues in [unripe_hue_min, unripe_yellow_hue_max] count as the yellow/orange tip (H units)."""
    unripe_green_hue_min: int = 34
    """Hues in [unripe_green_hue_min, unripe_hue_max] count as the green shoulders (H units)."""
    unripe_min_yellow_fraction: float = 0.1
    """Minimum fraction (0..1) of an unripe piece's band pixels in the yellow part. Rejects leaves."""
    unripe_min_green_fraction: float = 0.1
    """Minimum fraction (0..1) of an unripe piece's band pixels in the green part. Rejects
    uniformly yellow objects."""

    # --- clean-up and splitting ---
    open_kernel_px: int = 3
    """Diameter of the elliptical opening kernel (pixels at 640x480)."""
    close_kernel_px: int = 5
    """Diameter of the elliptical closing kernel (pixels at 640x480)."""
    split_core_ratio: float = 0.6
    """A touching-berry peak is where the distance to the mask edge is at least this fraction
    (0..1) of the component's maximum."""
    split_max_neck_ratio: float = 0.75
    """Split only where the distance-to-edge on the cut is at most this fraction (0..1) of each
    piece's peak, i.e. at a real neck rather than a notch in one berry."""

    # --- berry-likeness ---
    min_area_fraction: float = 4.0e-4
    """Smallest piece, as a fraction of the image area (about 120 px, 12 px across, at 640x480)."""
    max_area_fraction: float = 1.2e-2
    """Largest piece, as a fraction of the image area (about 3700 px at 640x480). Rejects panels."""
    ripe_min_solidity: float = 0.55
    """Minimum area / convex-hull area (0..1) of a ripe piece. Low, so that berries cut by a stem
    or half-hidden behind another berry pass; nothing else red is lobed."""
    unripe_min_solidity: float = 0.7
    """Minimum area / convex-hull area (0..1) of an unripe piece. Rejects lobed leaves and stems."""
    max_aspect: float = 2.2
    """Maximum long / short side of the minimum-area rectangle. Rejects strips, stems and panels."""


_DEFAULT = ColourSegmentConfig()


def segment_by_colour(
    rgb: np.ndarray, config: ColourSegmentConfig = _DEFAULT
) -> list[Instance]:
    """Segment strawberries from an RGB image by colour and shape.

    Parameters
    ----------
    rgb : (h, w, 3) uint8
        Image in RGB channel order (not OpenCV's BGR).
    config : ColourSegmentConfig
        Thresholds; see the class for units.

    Returns
    -------
    list of Instance
        One per berry, ``id`` 1..n numbered left to right by mask centroid (ties: top to bottom),
        ``label`` and ``class_name`` "ripe" or "unripe", ``score`` in [0, 1] (the product of the
        mask's colour purity and its solidity), ``mask`` (h, w) bool covering the fruit body, not
        the calyx. Masks do not overlap.

    Raises
    ------
    InputError
        If ``rgb`` is not an (h, w, 3) uint8 array.
    """
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        shape = getattr(rgb, "shape", None)
        dtype = getattr(rgb, "dtype", type(rgb).__name__)
        raise InputError(f"expected an (h, w, 3) uint8 RGB image, got shape {shape} dtype {dtype}")
    c = config
    h, s, v = cv2.split(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV))
    scale = np.sqrt(h.size / _REFERENCE_AREA_PX)

    ripe_band = _in_hue(h, 0, c.ripe_hue_max, c.ripe_hue_wrap_min) & (s >= c.ripe_sat_min) & (v >= c.ripe_val_min)
    core = (
        _in_hue(h, 0, c.ripe_core_hue_max, c.ripe_core_hue_wrap_min)
        & (s >= c.ripe_core_sat_min)
        & (v >= c.ripe_core_val_min)
    )
    taken = np.zeros(h.shape, bool)  # pixels already in an instance, so masks never overlap
    found: list[tuple[Ripeness, float, np.ndarray]] = []
    for score, mask in _berries(
        ripe_band, lambda px: core[px].mean() >= c.ripe_min_core_fraction, c.ripe_min_solidity, c, scale
    ):
        found.append(("ripe", score, mask & ~taken))
        taken |= mask

    # Ripe-band pixels left out of every ripe berry join the unripe band: mostly the orange tip of
    # an unripe berry, whose shoulders are yellow-green.
    unripe_band = (
        (_in_hue(h, c.unripe_hue_min, c.unripe_hue_max) | (ripe_band & ~taken))
        & (s >= c.unripe_sat_min)
        & (v >= c.unripe_val_min)
    )
    yellow = _in_hue(h, c.unripe_hue_min, c.unripe_yellow_hue_max)
    green = _in_hue(h, c.unripe_green_hue_min, c.unripe_hue_max)

    def unripe_colours(px: np.ndarray) -> bool:
        return (
            yellow[px].mean() >= c.unripe_min_yellow_fraction
            and green[px].mean() >= c.unripe_min_green_fraction
        )

    for score, mask in _berries(unripe_band & ~taken, unripe_colours, c.unripe_min_solidity, c, scale):
        found.append(("unripe", score, mask & ~taken))
        taken |= mask

    centres = [np.argwhere(mask).mean(axis=0) for _, _, mask in found]  # (row, col)
    order = sorted(range(len(found)), key=lambda i: (centres[i][1], centres[i][0]))
    return [
        Instance(id=n, label=found[i][0], score=found[i][1], mask=found[i][2], class_name=found[i][0])
        for n, i in enumerate(order, start=1)
    ]


def _in_hue(h: np.ndarray, lo: int, hi: int, wrap_min: int | None = None) -> np.ndarray:
    """(h, w) bool: hue in [lo, hi], or in [wrap_min, 179] when ``wrap_min`` is given."""
    inside = (h >= lo) & (h <= hi)
    return inside | (h >= wrap_min) if wrap_min is not None else inside


def _berries(
    band: np.ndarray,
    colours_ok: Callable[[np.ndarray], bool],
    min_solidity: float,
    c: ColourSegmentConfig,
    scale: float,
) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(score, mask)`` for each berry-like piece of a (h, w) bool colour ``band``.

    ``colours_ok`` receives the (h, w) bool mask of the piece's band pixels. ``mask`` is (h, w)
    bool, hole-filled; ``score`` is the fraction of it in the band times its solidity.
    """
    min_area, max_area = c.min_area_fraction * band.size, c.max_area_fraction * band.size
    n, labels, stats, _ = cv2.connectedComponentsWithStats(_clean(band, c, scale), connectivity=8)
    for k in range(1, n):
        x, y, w, hgt, area = stats[k]
        # Two touching berries may exceed max_area together; anything larger is never fruit.
        if not min_area <= area <= 2 * max_area:
            continue
        roi = (slice(y, y + hgt), slice(x, x + w))
        for part in _split(labels[roi] == k, c):
            filled = _fill_holes(part)
            area = filled.sum()
            if not min_area <= area <= max_area:
                continue
            solidity, aspect = _shape(filled)
            if solidity < min_solidity or aspect > c.max_aspect:
                continue
            mask = np.zeros(band.shape, bool)
            mask[roi] = filled
            in_band = mask & band
            if colours_ok(in_band):
                yield float(min(1.0, in_band.sum() / area * solidity)), mask


def _clean(band: np.ndarray, c: ColourSegmentConfig, scale: float) -> np.ndarray:
    """(h, w) uint8 0/1: ``band`` opened then closed with elliptical kernels scaled to the image."""
    mask = band.astype(np.uint8)
    for op, size_px in ((cv2.MORPH_OPEN, c.open_kernel_px), (cv2.MORPH_CLOSE, c.close_kernel_px)):
        k = max(1, int(round(size_px * scale))) | 1  # odd, so the kernel has a centre pixel
        mask = cv2.morphologyEx(mask, op, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return mask


def _split(component: np.ndarray, c: ColourSegmentConfig) -> list[np.ndarray]:
    """Split a (h, w) bool component at narrow necks between distance-transform peaks.

    Returns the pieces as (h, w) bool masks of the same ROI; ``[component]`` when it is one berry.
    """
    padded = np.pad(component, 1).astype(np.uint8)  # so the ROI border counts as mask edge
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
    n_peaks, peaks = cv2.connectedComponents((dist >= c.split_core_ratio * dist.max()).astype(np.uint8))
    if n_peaks <= 2:  # background + one peak
        return [component]
    # Every pixel joins its nearest peak (DIST_LABEL_CCOMP numbers the peaks itself, from 1).
    _, nearest = cv2.distanceTransformWithLabels(
        (peaks == 0).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_CCOMP
    )
    nearest = np.where(component, nearest, 0)
    peak_of = np.zeros(nearest.max() + 1)
    np.maximum.at(peak_of, nearest.ravel(), dist.ravel())
    # Union pieces whose shared border is wide compared with either piece's peak: that is a
    # notch or highlight inside one berry, not the neck between two.
    parent = np.arange(len(peak_of))
    for a, b, da, db in (
        (nearest[1:], nearest[:-1], dist[1:], dist[:-1]),
        (nearest[:, 1:], nearest[:, :-1], dist[:, 1:], dist[:, :-1]),
    ):
        on_cut = (a != b) & (a > 0) & (b > 0)
        for (la, lb), neck in _max_by_pair(a[on_cut], b[on_cut], np.minimum(da, db)[on_cut]):
            if neck > c.split_max_neck_ratio * min(peak_of[la], peak_of[lb]):
                parent[parent == parent[la]] = parent[lb]
    roots = parent[nearest]
    return [(roots == r) & component for r in np.unique(roots[component])]


def _max_by_pair(a: np.ndarray, b: np.ndarray, value: np.ndarray):
    """Yield ``((la, lb), max value)`` for each distinct unordered label pair in ``a``, ``b``."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    for la, lb in np.unique(np.stack([lo, hi], axis=1), axis=0):
        yield (la, lb), value[(lo == la) & (hi == lb)].max()


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """(h, w) bool ``mask`` with its holes (seeds, highlights) filled."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros(mask.shape, np.uint8)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    return filled.astype(bool)


def _shape(mask: np.ndarray) -> tuple[float, float]:
    """Solidity (contour area / convex-hull area) and aspect (long / short side of the
    minimum-area rectangle) of the largest outer contour of a (h, w) bool mask."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    contour = max(contours, key=cv2.contourArea)
    solidity = cv2.contourArea(contour) / max(cv2.contourArea(cv2.convexHull(contour)), 1.0)
    (_, _), (a, b), _ = cv2.minAreaRect(contour)
    return solidity, max(a, b) / max(min(a, b), 1.0)


_LABEL_RGB = {"ripe": (230, 40, 40), "unripe": (40, 200, 40)}


def draw_instances(rgb: np.ndarray, instances: Sequence[Instance]) -> np.ndarray:
    """Review overlay: each mask tinted and outlined in its label's colour (red ripe, green
    unripe), with "id label" written beside it.

    Parameters
    ----------
    rgb : (h, w, 3) uint8
        The RGB image the instances were found in.
    instances : sequence of Instance
        Masks of shape (h, w).

    Returns
    -------
    (h, w, 3) uint8
        A new RGB image; ``rgb`` is not modified.
    """
    out = rgb.copy()
    thickness = max(1, round(min(rgb.shape[:2]) / 480))
    font_scale = 0.4 * thickness
    for inst in instances:
        colour = _LABEL_RGB.get(inst.label, (255, 255, 0))
        tint = np.array(colour, np.float32)
        out[inst.mask] = (0.6 * out[inst.mask] + 0.4 * tint).astype(np.uint8)
        contours, _ = cv2.findContours(inst.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, colour, thickness)
        x, y, w, _ = cv2.boundingRect(inst.mask.astype(np.uint8))
        cv2.putText(out, f"{inst.id} {inst.label}", (x + w + 2, y + 10 * thickness),
                    cv2.FONT_HERSHEY_SIMPLEX, font_scale, colour, thickness, cv2.LINE_AA)
    return out
