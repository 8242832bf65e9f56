"""Time per frame of the fill estimate (Algorithm 1) on one core, against whole-frame LAB conversion.

Run as `python bench/bench_fill.py [--runs N]`. The target is ≤ 0.3 ms per 640×480 frame.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np

from powderbot.models.fill import FillEstimate, RoiTuple, estimate_fill, estimate_fill_naive

SPOON_640 = (175, 220, 90, 55)  # the authors' ROIs on 640×480
CONTAINER_640 = (340, 320, 50, 35)
POWDER_BGR = (123, 153, 197)


def scaled(roi: RoiTuple, sx: float, sy: float) -> RoiTuple:
    x, y, w, h = roi
    return (round(x * sx), round(y * sy), round(w * sx), round(h * sy))


def scene(width: int, height: int, spoon: RoiTuple, container: RoiTuple) -> np.ndarray:
    """Camera-like noise with a powder-coloured container and a part-filled, speckled spoon."""
    rng = np.random.default_rng(0)
    image = rng.normal(90, 25, (height, width, 3)).clip(0, 255).astype(np.uint8)
    x, y, w, h = container
    image[y : y + h, x : x + w] = POWDER_BGR
    x, y, w, h = spoon
    blob = rng.random((h, w)) < np.linspace(0.9, 0.0, w)[None, :]  # denser towards the tip
    image[y : y + h, x : x + w][blob] = POWDER_BGR
    return image


def median_us(fn: Callable[[], FillEstimate], runs: int) -> float:
    for _ in range(min(200, runs)):
        fn()  # warm caches and OpenCV's LAB tables
    times = np.empty(runs)
    for i in range(runs):
        start = time.perf_counter_ns()
        fn()
        times[i] = time.perf_counter_ns() - start
    return float(np.median(times)) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=5000)
    runs = parser.parse_args().runs
    cv2.setNumThreads(1)
    print(f"fill estimate, median of {runs} runs, cv2.setNumThreads(1), OpenCV {cv2.__version__}")
    print(f"{'frame':>10} {'spoon ROI':>18} {'ROI-only µs':>12} {'whole-frame µs':>15} {'speed-up':>9}")
    for width, height in ((640, 480), (1280, 720)):
        sx, sy = width / 640, height / 480
        spoon, container = scaled(SPOON_640, sx, sy), scaled(CONTAINER_640, sx, sy)
        image = scene(width, height, spoon, container)
        fast = median_us(lambda: estimate_fill(image, spoon, container), runs)  # noqa: B023
        naive = median_us(lambda: estimate_fill_naive(image, spoon, container), runs)  # noqa: B023
        p_fill = estimate_fill(image, spoon, container).p_fill
        print(
            f"{width:>5}×{height:<4} {str(spoon):>18} {fast:>12.1f} {naive:>15.1f} {naive / fast:>8.1f}×"
            f"   (P_fill {p_fill:.1f} %)"
        )


if __name__ == "__main__":
    main()
