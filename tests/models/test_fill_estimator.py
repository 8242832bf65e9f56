"""Algorithm 1 on frames whose answer is known by construction: exact areas, exact LAB distances."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from powderbot.drivers.lab.geometry import Roi
from powderbot.models.fill import estimate_fill, estimate_fill_naive

W, H = 640, 480
Bgr = tuple[int, int, int]
RoiTuple = tuple[int, int, int, int]  # x, y, w, h
SPOON = (175, 220, 90, 55)  # the authors' ROIs
CONTAINER = (340, 320, 50, 35)
POWDER_LAB = (170, 140, 150)  # 8-bit OpenCV LAB
BACKGROUND_BGR = (40, 30, 20)  # far from the powder in LAB


def lab_of(bgr: tuple[int, int, int]) -> np.ndarray:
    lab: np.ndarray = cv2.cvtColor(np.array([[bgr]], np.uint8), cv2.COLOR_BGR2LAB)[0, 0].astype(int)
    return lab


def bgr_of(lab: tuple[int, int, int] | np.ndarray) -> tuple[int, int, int]:
    b, g, r = cv2.cvtColor(np.array([[lab]], np.uint8), cv2.COLOR_LAB2BGR)[0, 0]
    return (int(b), int(g), int(r))


POWDER_BGR = bgr_of(POWDER_LAB)


def bgr_at_distance_sq(ref_bgr: Bgr, step_lab: tuple[int, int, int], d2: int) -> Bgr:
    """A BGR colour whose OpenCV LAB lies exactly sqrt(d2) from ref's, near ref + step_lab."""
    ref = lab_of(ref_bgr)
    guess = np.array(bgr_of(np.clip(ref + np.array(step_lab), 0, 255)))
    offsets = np.array(list(itertools.product(range(-6, 7), repeat=3)))
    candidates = np.clip(guess + offsets, 0, 255).astype(np.uint8)
    labs = cv2.cvtColor(candidates[None], cv2.COLOR_BGR2LAB)[0].astype(int)
    hits = np.flatnonzero(((labs - ref) ** 2).sum(axis=1) == d2)
    assert hits.size, f"no BGR colour at LAB distance² {d2} near {guess}"
    b, g, r = candidates[hits[0]]
    colour = (int(b), int(g), int(r))
    assert ((lab_of(colour) - ref) ** 2).sum() == d2  # verified through cv2, not assumed
    return colour


def frame(container_bgr: Bgr = POWDER_BGR, spoon_bgr: Bgr = BACKGROUND_BGR) -> np.ndarray:
    image = np.empty((H, W, 3), np.uint8)
    image[:] = BACKGROUND_BGR
    x, y, w, h = CONTAINER
    image[y : y + h, x : x + w] = container_bgr
    x, y, w, h = SPOON
    image[y : y + h, x : x + w] = spoon_bgr
    return image


def paint(image: np.ndarray, x: int, y: int, w: int, h: int, bgr: Bgr = POWDER_BGR) -> None:
    """Paint a w×h block at (x, y) relative to the spoon ROI's corner."""
    sx, sy = SPOON[:2]
    image[sy + y : sy + y + h, sx + x : sx + x + w] = bgr


def test_powder_rectangle_of_exact_area_gives_exact_percentage() -> None:
    image = frame()
    paint(image, 10, 5, 30, 33)  # 990 px of 4950
    est = estimate_fill(image, SPOON, CONTAINER)
    assert est.component_area_px == 990
    assert est.spoon_area_px == 4950
    assert est.p_fill == pytest.approx(20.0)


def test_reference_colour_is_the_mean_lab_of_the_container() -> None:
    image = frame()
    x, y, w, h = CONTAINER
    image[y : y + h, x : x + 10] = BACKGROUND_BGR  # 10 of 50 columns another colour
    expected = (lab_of(POWDER_BGR) * 40 + lab_of(BACKGROUND_BGR) * 10) / 50
    est = estimate_fill(image, SPOON, CONTAINER)
    assert est.reference_lab == pytest.approx(tuple(expected))


def test_empty_spoon_has_no_component() -> None:
    est = estimate_fill(frame(), SPOON, CONTAINER)
    assert (est.p_fill, est.component_area_px) == (0.0, 0)


def test_full_spoon_is_one_hundred_percent() -> None:
    est = estimate_fill(frame(spoon_bgr=POWDER_BGR), SPOON, CONTAINER)
    assert est.p_fill == pytest.approx(100.0)


def test_colour_just_inside_tau_counts_as_powder() -> None:
    near = bgr_at_distance_sq(POWDER_BGR, (0, 18, 24), 899)  # d = 29.98
    est = estimate_fill(frame(spoon_bgr=near), SPOON, CONTAINER, tau_colour=30.0)
    assert est.p_fill == pytest.approx(100.0)


def test_colour_at_exactly_tau_is_not_powder() -> None:
    at_tau = bgr_at_distance_sq(POWDER_BGR, (0, 18, 24), 900)  # d = 30: the test is d < τ
    est = estimate_fill(frame(spoon_bgr=at_tau), SPOON, CONTAINER, tau_colour=30.0)
    assert est.p_fill == 0.0


def test_colour_just_outside_tau_is_not_powder() -> None:
    far = bgr_at_distance_sq(POWDER_BGR, (0, -18, -24), 901)
    est = estimate_fill(frame(spoon_bgr=far), SPOON, CONTAINER, tau_colour=30.0)
    assert est.p_fill == 0.0


def test_tau_argument_moves_the_boundary() -> None:
    colour = bgr_at_distance_sq(POWDER_BGR, (20, 20, 10), 900)
    image = frame(spoon_bgr=colour)
    assert estimate_fill(image, SPOON, CONTAINER, tau_colour=30.0).p_fill == 0.0
    assert estimate_fill(image, SPOON, CONTAINER, tau_colour=30.01).p_fill == pytest.approx(100.0)


def test_only_the_larger_of_two_blobs_counts() -> None:
    image = frame()
    paint(image, 2, 2, 20, 20)  # 400 px
    paint(image, 50, 30, 15, 20)  # 300 px, not touching
    est = estimate_fill(image, SPOON, CONTAINER, with_masks=True)
    assert est.component_area_px == 400
    assert est.p_fill == pytest.approx(100 * 400 / 4950)
    assert est.mask is not None and est.component is not None
    assert int(est.mask.sum()) == 700
    assert int(est.component.sum()) == 400
    assert est.component[2:22, 2:22].all()


def test_diagonally_touching_blobs_are_one_component() -> None:
    image = frame()
    paint(image, 0, 0, 10, 10)
    paint(image, 10, 10, 10, 10)  # touches the first only at a corner: 8-connected
    assert estimate_fill(image, SPOON, CONTAINER).component_area_px == 200


def test_rois_on_the_frame_edges_are_valid() -> None:
    image = np.full((H, W, 3), BACKGROUND_BGR, np.uint8)
    image[:35, :50] = POWDER_BGR  # container in the top-left corner
    image[H - 10 :, W - 20 :] = POWDER_BGR  # powder in the bottom-right corner of the spoon ROI
    est = estimate_fill(image, (W - 90, H - 55, 90, 55), (0, 0, 50, 35))
    assert est.component_area_px == 200


def test_config_roi_objects_are_accepted() -> None:
    image = frame()
    paint(image, 0, 0, 45, 11)
    est = estimate_fill(image, Roi(x=175, y=220, w=90, h=55), Roi(x=340, y=320, w=50, h=35))
    assert est.p_fill == pytest.approx(10.0)
    assert est.spoon_roi == SPOON


@pytest.mark.parametrize(
    ("spoon", "container", "name", "why"),
    [
        ((600, 220, 90, 55), CONTAINER, "spoon_roi", "outside the 640×480 frame"),
        ((175, 430, 90, 55), CONTAINER, "spoon_roi", "outside the 640×480 frame"),
        ((-1, 220, 90, 55), CONTAINER, "spoon_roi", "outside"),
        ((175, 220, 0, 55), CONTAINER, "spoon_roi", "zero or negative size"),
        (SPOON, (340, 320, 50, 0), "container_roi", "zero or negative size"),
        (SPOON, (620, 320, 50, 35), "container_roi", "outside"),
    ],
)
def test_bad_rois_are_refused_by_name(spoon: RoiTuple, container: RoiTuple, name: str, why: str) -> None:
    with pytest.raises(ValueError, match=name) as info:
        estimate_fill(frame(), spoon, container)
    assert why in str(info.value)


def test_a_grey_frame_is_refused() -> None:
    with pytest.raises(ValueError, match="H×W×3 uint8"):
        estimate_fill(np.zeros((H, W), np.uint8), SPOON, CONTAINER)


def test_uniform_container_is_confident() -> None:
    est = estimate_fill(frame(), SPOON, CONTAINER)
    assert est.reference_spread == pytest.approx(0.0, abs=1e-3)
    assert not est.low_confidence


def test_container_split_between_two_colours_is_low_confidence() -> None:
    image = frame()
    x, y, w, h = CONTAINER
    image[y : y + h, x : x + w // 2] = BACKGROUND_BGR  # half powder, half background
    distance = float(np.linalg.norm(lab_of(POWDER_BGR) - lab_of(BACKGROUND_BGR)))
    est = estimate_fill(image, SPOON, CONTAINER, max_reference_spread=12.0)
    assert est.reference_spread == pytest.approx(distance / 2)  # RMS distance to the midpoint
    assert est.low_confidence


def test_masks_are_left_out_unless_asked_for() -> None:
    est = estimate_fill(frame(), SPOON, CONTAINER)
    assert est.mask is None and est.component is None


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    spoon=st.tuples(st.integers(0, 300), st.integers(0, 200), st.integers(1, 120), st.integers(1, 80)),
    container=st.tuples(st.integers(0, 300), st.integers(0, 200), st.integers(1, 60), st.integers(1, 60)),
    tau=st.floats(1.0, 120.0),
)
def test_roi_only_conversion_equals_whole_frame_conversion(
    seed: int, spoon: RoiTuple, container: RoiTuple, tau: float
) -> None:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    image[::2] = image[0]  # repeated rows make connected regions as well as noise
    fast = estimate_fill(image, spoon, container, tau, with_masks=True)
    naive = estimate_fill_naive(image, spoon, container, tau, with_masks=True)
    assert fast == naive
    assert fast.component is not None and naive.component is not None
    assert np.array_equal(fast.component, naive.component)
