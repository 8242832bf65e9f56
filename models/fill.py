"""Fill estimation, Algorithm 1 lines 6–20 (Section 2.2): how much of the spatula's ROI is powder.

A pure function on one BGR frame. Only the two ROIs are converted to OpenCV's 8-bit CIELAB, so the
cost follows the 90×55 spoon ROI rather than the frame; `estimate_fill_naive` converts the whole
frame first, as the paper's pseudo-code reads, and exists as the benchmark's baseline.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, TypeAlias

import cv2
import numpy as np

DEFAULT_TAU_COLOUR = 30.0  # Euclidean distance in OpenCV 8-bit LAB, method-details.md
DEFAULT_MAX_REFERENCE_SPREAD = 12.0  # same default as FillConfig.max_reference_spread

_CHANNEL_SUM = np.ones((1, 3), np.float32)

RoiTuple: TypeAlias = tuple[int, int, int, int]  # (x, y, w, h) in pixels


class RoiSource(Protocol):
    """Anything that can give an (x, y, w, h) tuple, such as `controller.config.Roi`."""

    def as_tuple(self) -> RoiTuple: ...


RoiLike: TypeAlias = RoiTuple | RoiSource


@dataclass(frozen=True)
class FillEstimate:
    """One frame's P_fill and the evidence behind it; masks only when asked for (overlays)."""

    p_fill: float  # A_powder / (w·h) · 100
    component_area_px: int  # A_powder, the largest 8-connected component of M_binary
    spoon_area_px: int  # A_spoon = w·h
    reference_lab: tuple[float, float, float]  # C_ref, mean 8-bit LAB of the container ROI
    reference_spread: float  # RMS LAB distance of the container ROI's pixels from C_ref
    low_confidence: bool  # reference_spread above the threshold: C_ref is not one powder colour
    spoon_roi: RoiTuple
    container_roi: RoiTuple
    mask: np.ndarray | None = field(default=None, repr=False, compare=False)  # M_binary, uint8 0/1
    component: np.ndarray | None = field(default=None, repr=False, compare=False)  # bool, A_powder


def estimate_fill(
    frame_bgr: np.ndarray,
    spoon_roi: RoiLike,
    container_roi: RoiLike,
    tau_colour: float = DEFAULT_TAU_COLOUR,
    *,
    max_reference_spread: float = DEFAULT_MAX_REFERENCE_SPREAD,
    with_masks: bool = False,
) -> FillEstimate:
    """P_fill of one frame, converting only the ROIs to LAB (the hot path: about 0.1 ms at 640×480)."""
    spoon, container = _checked_inputs(frame_bgr, spoon_roi, container_roi, tau_colour)
    return _estimate_from_lab(
        cv2.cvtColor(_crop(frame_bgr, spoon), cv2.COLOR_BGR2LAB),
        cv2.cvtColor(_crop(frame_bgr, container), cv2.COLOR_BGR2LAB),
        spoon,
        container,
        tau_colour,
        max_reference_spread,
        with_masks,
    )


def warm_up() -> None:
    """Pay OpenCV's one-time setup (about 40 ms on the first colour conversion) now.

    A daemon calls this before it serves requests. Otherwise the first job's first measurement
    would stall the event loop, and every HTTP request with it.
    """
    frame = np.zeros((16, 16, 3), np.uint8)
    frame[:8] = (40, 120, 200)
    estimate_fill(frame, (0, 0, 16, 16), (0, 0, 16, 8))


def estimate_fill_naive(
    frame_bgr: np.ndarray,
    spoon_roi: RoiLike,
    container_roi: RoiLike,
    tau_colour: float = DEFAULT_TAU_COLOUR,
    *,
    max_reference_spread: float = DEFAULT_MAX_REFERENCE_SPREAD,
    with_masks: bool = False,
) -> FillEstimate:
    """The same estimate with the whole frame converted to LAB first (Algorithm 1 line 6 as written)."""
    spoon, container = _checked_inputs(frame_bgr, spoon_roi, container_roi, tau_colour)
    frame_lab = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2LAB)
    return _estimate_from_lab(
        _crop(frame_lab, spoon),
        _crop(frame_lab, container),
        spoon,
        container,
        tau_colour,
        max_reference_spread,
        with_masks,
    )


def roi_tuple(roi: RoiLike) -> RoiTuple:
    """(x, y, w, h) of a tuple or a config `Roi`."""
    values = tuple(roi) if isinstance(roi, tuple | list) else roi.as_tuple()
    if len(values) != 4:
        raise ValueError(f"an ROI is (x, y, w, h), got {values!r}")
    x, y, w, h = (int(v) for v in values)
    return (x, y, w, h)


def _checked_inputs(
    frame_bgr: np.ndarray, spoon_roi: RoiLike, container_roi: RoiLike, tau_colour: float
) -> tuple[RoiTuple, RoiTuple]:
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
        raise ValueError(f"expected an H×W×3 uint8 BGR frame, got {frame_bgr.shape} {frame_bgr.dtype}")
    if not tau_colour > 0:
        raise ValueError(f"tau_colour must be positive, got {tau_colour}")
    height, width = frame_bgr.shape[:2]
    return (
        _checked_roi("spoon_roi", spoon_roi, width, height),
        _checked_roi("container_roi", container_roi, width, height),
    )


def _checked_roi(name: str, roi: RoiLike, width: int, height: int) -> RoiTuple:
    x, y, w, h = roi_tuple(roi)
    if w <= 0 or h <= 0:
        raise ValueError(f"{name} (x={x}, y={y}, w={w}, h={h}) has zero or negative size")
    if x < 0 or y < 0 or x + w > width or y + h > height:
        raise ValueError(f"{name} (x={x}, y={y}, w={w}, h={h}) extends outside the {width}×{height} frame")
    return (x, y, w, h)


def _crop(image: np.ndarray, roi: RoiTuple) -> np.ndarray:
    x, y, w, h = roi
    return image[y : y + h, x : x + w]


def _estimate_from_lab(
    spoon_lab: np.ndarray,
    container_lab: np.ndarray,
    spoon: RoiTuple,
    container: RoiTuple,
    tau_colour: float,
    max_reference_spread: float,
    with_masks: bool,
) -> FillEstimate:
    """Algorithm 1 lines 9–20 on LAB crops: the maths both entry points share."""
    mean, std = cv2.meanStdDev(container_lab)  # per channel, in double precision
    c_ref = mean.ravel().astype(np.float32)
    # sqrt of the summed channel variances = RMS Euclidean distance to C_ref; unlike the std of the
    # distances it is not fooled by an ROI split evenly between two colours.
    spread = float(np.sqrt(np.square(std).sum()))
    height, width = spoon_lab.shape[:2]
    # Rows flattened to (h, 3w) so numpy's inner loops run along a row, not over 3 channels.
    diff = spoon_lab.reshape(height, width * 3).astype(np.float32)
    diff -= np.tile(c_ref, width)
    np.multiply(diff, diff, out=diff)
    distance_sq = cv2.transform(diff.reshape(height, width, 3), _CHANNEL_SUM)  # Σ over L, a, b
    mask = (distance_sq < np.float32(tau_colour) ** 2).view(np.uint8)  # d < τ, without the sqrt
    # The Python name of connectedComponentsWithStats(..., ccltype) is ...WithAlgorithm; BBDT is
    # the labelling the paper cites (ref. 23, Grana et al.).
    count, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
        mask, connectivity=8, ltype=cv2.CV_32S, ccltype=cv2.CCL_BBDT
    )
    best, area = 0, 0  # label 0 is the background
    if count > 1:
        best = int(np.argmax(stats[1:, cv2.CC_STAT_AREA])) + 1
        area = int(stats[best, cv2.CC_STAT_AREA])
    spoon_area = spoon[2] * spoon[3]
    return FillEstimate(
        p_fill=100.0 * area / spoon_area,
        component_area_px=area,
        spoon_area_px=spoon_area,
        reference_lab=(float(c_ref[0]), float(c_ref[1]), float(c_ref[2])),
        reference_spread=spread,
        low_confidence=spread > max_reference_spread,
        spoon_roi=spoon,
        container_roi=container,
        mask=mask if with_masks else None,
        component=(labels == best) & (best > 0) if with_masks else None,
    )
