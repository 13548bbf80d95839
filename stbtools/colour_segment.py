"""Built-in colour segmenter: strawberry instances from an RGB image when no detector masks exist.

The method is simple and fast (about 10 ms for a 1280x720 frame):

1. Threshold HSV into two disjoint hue bands, *ripe* (red, wrapping around hue 0) and *unripe*
   (yellow to green). Saturation and value floors drop the grey wall, white flowers, the pale
   calyx, metal, the dark box and shadow.
2. Open (speckle, thin stems and wires) and close (seeds, specular highlights) each band mask;
   each outer contour, filled, is a candidate.
3. Split touching berries: where a candidate's distance-to-edge has several peaks joined by a
   narrow neck, every pixel goes to its nearest peak.
4. Strip appendages (a stem, a strip of red trim touching the berry) with an opening scaled to the
   piece, then keep a piece only if its size, solidity and elongation look like a berry and its
   colours look like the class: a ripe berry has a bright deep-red core (orange-brown wood and the
   dark red panel do not); an unripe berry shades from yellow at the tip to green at the
   shoulders, which neither a uniformly green leaf nor a uniformly yellow object does.

Hue, saturation and value are OpenCV's 8-bit ranges: H 0..179 (degrees / 2), S and V 0..255.
Lengths are pixels of a 640x480 reference image, scaled with the square root of the image area;
areas are fractions of the image area, so 640x480 and 1280x720 input behave alike.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Annotated

import cv2
import numpy as np

from stbtools.config import FRACTION, Range, check_config
from stbtools.errors import ConfigError, InputError
from stbtools.types import Instance, Ripeness

_REFERENCE_AREA_PX = 640 * 480


HUE = Range(0, 179)  # OpenCV's 8-bit hue: degrees / 2
BYTE = Range(0, 255)


@dataclass(frozen=True)
class ColourSegmentConfig:
    """Thresholds of :func:`segment_by_colour`; the defaults were tuned on real frames of a lab rig
    (docs/denoise-segment.md).

    Hues are OpenCV 8-bit hue (0..179, degrees / 2); saturations and values are 0..255; kernel
    sizes are pixels at 640x480 (scaled with the image); areas are fractions of the image area.
    """

    # --- ripe band: hue in [0, ripe_hue_max] or [ripe_hue_wrap_min, 179] ---
    ripe_hue_max: Annotated[int, HUE] = 14
    """Upper hue of the ripe band (H units). Reaches into orange for pale or unevenly lit ripe
    berries; the unripe band starts above it."""
    ripe_hue_wrap_min: Annotated[int, HUE] = 165
    """Lower hue of the ripe band's part below 180 (H units): magenta-red."""
    ripe_sat_min: Annotated[int, BYTE] = 90
    """Minimum saturation of a ripe pixel (S units). Below it: wall, calyx, flowers, highlights."""
    ripe_val_min: Annotated[int, BYTE] = 50
    """Minimum value of a ripe pixel (V units). Below it: the dark box and shadows."""
    ripe_core_hue_max: Annotated[int, HUE] = 8
    """Deep-red core: hue in [0, ripe_core_hue_max] or [ripe_core_hue_wrap_min, 179] (H units)."""
    ripe_core_hue_wrap_min: Annotated[int, HUE] = 172
    """Lower hue of the core's part below 180 (H units)."""
    ripe_core_sat_min: Annotated[int, BYTE] = 120
    """Minimum saturation of a core pixel (S units)."""
    ripe_core_val_min: Annotated[int, BYTE] = 65
    """Minimum value of a core pixel (V units): lit fruit is brighter than dark red surroundings."""
    ripe_min_core_fraction: Annotated[float, FRACTION] = 0.15
    """Minimum fraction (0..1) of a ripe piece's band pixels that are core: rejects brown and dark
    red surfaces, whose hues are in the ripe band but hardly ever in the core."""

    # --- unripe band: hue in [unripe_hue_min, unripe_hue_max] ---
    unripe_hue_min: Annotated[int, HUE] = 15
    """Lower hue of the unripe band (H units): ``ripe_hue_max`` + 1, so the bands are disjoint.
    An unripe berry's small orange tip falls below it and is left out of its mask."""
    unripe_hue_max: Annotated[int, HUE] = 46
    """Upper hue of the unripe band (H units). Bluer greens are only leaves, stems and wires."""
    unripe_sat_min: Annotated[int, BYTE] = 130
    """Minimum saturation of an unripe pixel (S units). Unripe fruit is more saturated than the
    pale calyx and most lit leaves."""
    unripe_val_min: Annotated[int, BYTE] = 55
    """Minimum value of an unripe pixel (V units). Below it: the dark olive box, shaded leaves."""
    unripe_yellow_hue_max: Annotated[int, HUE] = 30
    """Hues in [unripe_hue_min, unripe_yellow_hue_max] are the yellow part of the band (H units)."""
    unripe_green_hue_min: Annotated[int, HUE] = 34
    """Hues in [unripe_green_hue_min, unripe_hue_max] are the green part of the band (H units)."""
    unripe_min_yellow_fraction: Annotated[float, FRACTION] = 0.1
    """Minimum fraction (0..1) of an unripe piece's band pixels that are yellow. Rejects leaves."""
    unripe_min_green_fraction: Annotated[float, FRACTION] = 0.1
    """Minimum fraction (0..1) of an unripe piece's band pixels that are green: rejects uniformly
    yellow objects."""

    # --- clean-up and splitting ---
    open_kernel_px: Annotated[int, Range(0, 99)] = 3
    """Diameter of the elliptical opening kernel (pixels at 640x480)."""
    close_kernel_px: Annotated[int, Range(0, 99)] = 5
    """Diameter of the elliptical closing kernel (pixels at 640x480)."""
    split_peak_ratio: Annotated[float, FRACTION] = 0.65
    """Distance-to-edge peaks are where it is at least this fraction (0..1) of the candidate's
    maximum; several separate peaks suggest touching berries."""
    split_max_neck_ratio: Annotated[float, FRACTION] = 0.75
    """Two peaks stay one berry when the distance-to-edge on the cut between them exceeds this
    fraction (0..1) of the lower peak: a wide neck is a notch in one berry, not two berries."""
    split_min_share: Annotated[float, FRACTION] = 0.35
    """No split unless every piece has at least this fraction (0..1) of the candidate's area: the
    small side lobes of a berry notched by its calyx are not berries."""
    appendage_ratio: Annotated[float, FRACTION] = 0.2
    """Each piece is opened with a disc of this fraction (0..1) of its equivalent diameter, which
    strips attached stems and red trim lines without eroding the berry."""

    # --- berry-likeness ---
    min_area_fraction: Annotated[float, FRACTION] = 4.0e-4
    """Smallest piece, as a fraction of the image area (123 px, 12 px across, at 640x480)."""
    max_area_fraction: Annotated[float, FRACTION] = 1.2e-2
    """Largest piece, as a fraction of the image area: rejects large red or green surfaces."""
    ripe_min_solidity: Annotated[float, FRACTION] = 0.55
    """Minimum area / convex-hull area (0..1) of a ripe piece. Low, so that berries crossed by a
    stem or half hidden behind another berry pass; nothing else red is lobed."""
    ripe_max_aspect: float = 2.6
    """Maximum long / short side of a ripe piece's minimum-area rectangle: rejects strips, keeps
    the crescent left visible of a half-hidden berry."""
    unripe_min_solidity: Annotated[float, FRACTION] = 0.6
    """Minimum area / convex-hull area (0..1) of an unripe piece. Rejects lobed leaf clusters."""
    unripe_max_aspect: float = 2.2
    """Maximum long / short side of an unripe piece's minimum-area rectangle. Rejects single
    leaves, stems and the spread calyx of a berry behind another."""

    def __post_init__(self) -> None:
        check_config(self)
        if self.min_area_fraction > self.max_area_fraction:
            raise ConfigError(
                f"min_area_fraction {self.min_area_fraction} exceeds max_area_fraction {self.max_area_fraction}"
            )


_DEFAULT = ColourSegmentConfig()

_Piece = tuple[float, tuple[slice, slice], np.ndarray]  # (score, roi, mask within the roi)


def segment_by_colour(rgb: np.ndarray, config: ColourSegmentConfig = _DEFAULT) -> list[Instance]:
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
        One per berry, ``id`` 1..n numbered left to right by mask centroid (ties: top to bottom);
        ``label`` and ``class_name`` "ripe" or "unripe"; ``score`` in [0, 1], the fraction of the
        mask in the class's colour band times the mask's solidity; ``mask`` (h, w) bool over the
        fruit body, not the calyx. Masks do not overlap.

    Raises
    ------
    InputError
        If ``rgb`` is not an (h, w, 3) uint8 array.
    """
    is_image = isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.size > 0
    if not (is_image and rgb.dtype == np.uint8):
        shape, dtype = getattr(rgb, "shape", None), getattr(rgb, "dtype", type(rgb).__name__)
        raise InputError(f"expected a non-empty (h, w, 3) uint8 RGB image, got shape {shape}, dtype {dtype}")
    c = config
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    # Bands as _band arguments: (hue lo, hue hi, saturation min, value min[, wrap hue min]).
    ripe = (0, c.ripe_hue_max, c.ripe_sat_min, c.ripe_val_min, c.ripe_hue_wrap_min)
    core = (0, c.ripe_core_hue_max, c.ripe_core_sat_min, c.ripe_core_val_min, c.ripe_core_hue_wrap_min)
    unripe = (c.unripe_hue_min, c.unripe_hue_max, c.unripe_sat_min, c.unripe_val_min)
    yellow = (c.unripe_hue_min, c.unripe_yellow_hue_max, c.unripe_sat_min, c.unripe_val_min)
    green = (c.unripe_green_hue_min, c.unripe_hue_max, c.unripe_sat_min, c.unripe_val_min)

    def ripe_colours(px: np.ndarray) -> bool:
        return _fraction(px, *core) >= c.ripe_min_core_fraction

    def unripe_colours(px: np.ndarray) -> bool:
        return (
            _fraction(px, *yellow) >= c.unripe_min_yellow_fraction
            and _fraction(px, *green) >= c.unripe_min_green_fraction
        )

    classes: tuple[tuple[Ripeness, np.ndarray, Callable[[np.ndarray], bool], float, float], ...] = (
        ("ripe", _band(hsv, *ripe), ripe_colours, c.ripe_min_solidity, c.ripe_max_aspect),
        ("unripe", _band(hsv, *unripe), unripe_colours, c.unripe_min_solidity, c.unripe_max_aspect),
    )
    taken = np.zeros(hsv.shape[:2], bool)  # pixels already in an instance, so masks never overlap
    found: list[tuple[float, float, Ripeness, float, np.ndarray]] = []
    for label, band, colours_ok, min_solidity, max_aspect in classes:
        for score, roi, piece in _berries(hsv, band, colours_ok, min_solidity, max_aspect, c):
            piece &= ~taken[roi]
            if not piece.any():
                continue
            taken[roi] |= piece
            mask = np.zeros(taken.shape, bool)
            mask[roi] = piece
            rows, cols = np.nonzero(piece)
            found.append((roi[1].start + cols.mean(), roi[0].start + rows.mean(), label, score, mask))
    found.sort(key=lambda f: (f[0], f[1]))
    return [
        Instance(id=i, label=label, score=score, mask=mask, class_name=label)
        for i, (_, _, label, score, mask) in enumerate(found, start=1)
    ]


def _band(hsv: np.ndarray, lo: int, hi: int, sat_min: int, val_min: int, wrap_min: int | None = None) -> np.ndarray:
    """(h, w) uint8 0/255 mask of an (h, w, 3) HSV image: hue in [lo, hi] (or in [wrap_min, 179]
    when ``wrap_min`` is given), saturation >= ``sat_min`` and value >= ``val_min``."""
    mask: np.ndarray = cv2.inRange(hsv, (lo, sat_min, val_min), (hi, 255, 255))  # not cv2's MatLike, for |=
    if wrap_min is not None:
        mask |= cv2.inRange(hsv, (wrap_min, sat_min, val_min), (179, 255, 255))
    return mask


def _fraction(hsv_px: np.ndarray, *band: int) -> float:
    """Fraction (0..1) of the (n, 3) HSV pixels ``hsv_px`` inside ``band`` (:func:`_band`'s
    arguments); 0 when there are none."""
    return np.count_nonzero(_band(hsv_px[None], *band)) / max(len(hsv_px), 1)


def _berries(
    hsv: np.ndarray,
    band: np.ndarray,
    colours_ok: Callable[[np.ndarray], bool],
    min_solidity: float,
    max_aspect: float,
    c: ColourSegmentConfig,
) -> Iterator[_Piece]:
    """Yield each berry-like piece of a (h, w) uint8 0/255 colour ``band`` of ``hsv`` (h, w, 3).

    ``colours_ok`` receives the (n, 3) HSV pixels of the piece that are in the band. A piece is
    ``(score, roi, mask)``: ``roi`` the (row, column) slices of its bounding box, ``mask`` its
    (roi height, roi width) bool mask, ``score`` in [0, 1] the band fraction times the solidity.
    """
    image_area = band.size
    min_area, max_area = c.min_area_fraction * image_area, c.max_area_fraction * image_area
    scale = np.sqrt(image_area / _REFERENCE_AREA_PX)
    mask = band
    for op, size_px in ((cv2.MORPH_OPEN, c.open_kernel_px), (cv2.MORPH_CLOSE, c.close_kernel_px)):
        mask = cv2.morphologyEx(mask, op, _disc(size_px * scale))
    # Outer contours, filled: components with their holes (seeds, highlights) closed.
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    for contour in contours:
        # Two touching berries may exceed max_area together; anything larger is never fruit.
        if not min_area <= cv2.contourArea(contour) <= 2 * max_area:
            continue
        x, y, w, h = cv2.boundingRect(contour)
        roi = (slice(y, y + h), slice(x, x + w))
        component = np.zeros((h, w), np.uint8)
        cv2.drawContours(component, [contour], -1, 1, thickness=cv2.FILLED, offset=(-x, -y))
        for part in _split(component.astype(bool), c):
            piece = _strip_appendages(part, c.appendage_ratio)
            area = np.count_nonzero(piece)
            if not min_area <= area <= max_area:
                continue
            solidity, aspect = _shape(piece)
            if solidity < min_solidity or aspect > max_aspect:
                continue
            in_band = piece & (band[roi] > 0)
            if colours_ok(hsv[roi][in_band]):
                yield min(1.0, np.count_nonzero(in_band) / area * solidity), roi, piece


def _disc(diameter_px: float) -> np.ndarray:
    """Elliptical structuring element of odd diameter (so it has a centre pixel), at least 1."""
    k = max(1, int(round(diameter_px))) | 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def _split(component: np.ndarray, c: ColourSegmentConfig) -> list[np.ndarray]:
    """Split a (h, w) bool component at narrow necks between distance-to-edge peaks.

    Returns (h, w) bool pieces; ``[component]`` when it is one berry.
    """
    padded = np.pad(component, 1).astype(np.uint8)  # so the ROI border counts as mask edge
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
    peak_px = (dist >= c.split_peak_ratio * dist.max()).astype(np.uint8)
    n_peaks, peaks = cv2.connectedComponents(peak_px)
    if n_peaks <= 2:  # background and one peak
        return [component]
    # Every pixel joins its nearest peak (DIST_LABEL_CCOMP numbers the peaks itself, from 1).
    _, nearest = cv2.distanceTransformWithLabels(
        (peaks == 0).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_CCOMP
    )
    nearest = np.where(component, nearest, 0)
    peak_of = np.zeros(nearest.max() + 1, np.float32)
    np.maximum.at(peak_of, nearest.ravel(), dist.ravel())
    # Merge neighbouring pieces whose shared cut is wide compared with the lower peak.
    root = np.arange(len(peak_of))
    for a, b, dist_a, dist_b in (
        (nearest[1:], nearest[:-1], dist[1:], dist[:-1]),
        (nearest[:, 1:], nearest[:, :-1], dist[:, 1:], dist[:, :-1]),
    ):
        on_cut = (a != b) & (a > 0) & (b > 0)
        lo, hi = np.minimum(a, b)[on_cut], np.maximum(a, b)[on_cut]
        neck = np.minimum(dist_a, dist_b)[on_cut]
        for la, lb in np.unique(np.stack([lo, hi], axis=1), axis=0):
            widest = neck[(lo == la) & (hi == lb)].max()
            if widest > c.split_max_neck_ratio * min(peak_of[la], peak_of[lb]):
                root[root == root[la]] = root[lb]
    labels = root[nearest]
    pieces = [labels == r for r in np.unique(labels[component])]
    area = np.count_nonzero(component)
    if min(np.count_nonzero(p) for p in pieces) < c.split_min_share * area:
        return [component]
    return pieces


def _strip_appendages(mask: np.ndarray, ratio: float) -> np.ndarray:
    """The largest connected part of a (h, w) bool ``mask`` after opening it with a disc of
    ``ratio`` times its equivalent diameter."""
    disc = _disc(ratio * np.sqrt(4.0 * np.count_nonzero(mask) / np.pi))
    pad = disc.shape[0]
    padded = np.pad(mask, pad).astype(np.uint8)  # so that the image border does not cut the disc
    opened = cv2.morphologyEx(padded, cv2.MORPH_OPEN, disc)[pad:-pad, pad:-pad]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
    if n <= 2:
        return opened.astype(bool)
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _shape(mask: np.ndarray) -> tuple[float, float]:
    """Solidity (contour area / convex-hull area) and aspect (long / short side of the
    minimum-area rectangle) of the largest outer contour of a (h, w) bool mask."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    contour = max(contours, key=cv2.contourArea)
    solidity = cv2.contourArea(contour) / max(cv2.contourArea(cv2.convexHull(contour)), 1.0)
    _, (a, b), _ = cv2.minAreaRect(contour)
    return solidity, max(a, b) / max(min(a, b), 1.0)


_LABEL_RGB = {"ripe": (230, 40, 40), "unripe": (40, 200, 40)}


def draw_instances(rgb: np.ndarray, instances: Sequence[Instance]) -> np.ndarray:
    """Review overlay: each mask tinted and outlined in its label's colour (red ripe, green
    unripe, yellow anything else), with "id label" written beside it.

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

    Raises
    ------
    InputError
        If an instance has no mask (a berry found in a cloud).
    """
    out = rgb.copy()
    thickness = max(1, round(min(rgb.shape[:2]) / 480))  # 1 px at 480 rows, 2 px at 720 and more
    for inst in instances:
        if inst.mask is None:
            raise InputError(f"instance {inst.id} has no mask to draw")
        colour = _LABEL_RGB.get(inst.label, (255, 220, 0))
        out[inst.mask] = (0.6 * out[inst.mask] + 0.4 * np.array(colour)).astype(np.uint8)
        mask = inst.mask.astype(np.uint8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, colour, thickness)
        x, y, w, _ = cv2.boundingRect(mask)
        cv2.putText(
            out,
            f"{inst.id} {inst.label}",
            (x + w + 2, y + 10 * thickness),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4 * thickness,
            colour,
            thickness,
            cv2.LINE_AA,
        )
    return out
