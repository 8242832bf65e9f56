"""Algorithm 1's fill estimate, pinned where the existing tests left a mutant alive (issue 22): the
larger blob wins whichever is found first, an empty spoon has no component, the confidence flag's
bound, and the inputs each refused by name."""

from __future__ import annotations

import numpy as np
import pytest

from powderbot.models.fill import estimate_fill, estimate_fill_naive, roi_tuple, warm_up
from tests.models.test_fill_estimator import CONTAINER, SPOON, frame, paint


def test_the_larger_blob_counts_even_when_the_smaller_is_labelled_first() -> None:
    image = frame()
    paint(image, 2, 2, 10, 10)  # 100 px, first in scan order
    paint(image, 40, 20, 30, 30)  # 900 px
    est = estimate_fill(image, SPOON, CONTAINER, with_masks=True)
    assert est.component is not None
    assert est.component_area_px == 900 and int(est.component.sum()) == 900
    assert not est.component[2:12, 2:12].any()


def test_an_empty_spoon_has_an_empty_component_mask_not_the_background() -> None:
    est = estimate_fill(frame(), SPOON, CONTAINER, with_masks=True)
    assert est.p_fill == 0.0 and est.component is not None and not est.component.any()


def test_a_spread_exactly_at_the_limit_is_still_confident() -> None:
    spread = estimate_fill(frame(), SPOON, CONTAINER).reference_spread  # a uniform container: ~0
    assert not estimate_fill(frame(), SPOON, CONTAINER, max_reference_spread=spread).low_confidence


def test_the_estimate_reports_the_rois_it_used() -> None:
    est = estimate_fill(frame(), list(SPOON), list(CONTAINER))  # type: ignore[arg-type]
    assert (est.spoon_roi, est.container_roi) == (SPOON, CONTAINER)


def test_the_naive_path_leaves_the_masks_out_unless_asked_for() -> None:
    assert estimate_fill_naive(frame(), SPOON, CONTAINER).mask is None
    assert estimate_fill_naive(frame(), SPOON, CONTAINER, with_masks=True).mask is not None


@pytest.mark.parametrize(
    "image",
    [np.zeros((48, 64, 4), np.uint8), np.zeros((48, 64, 3), np.float32), np.zeros((48, 64, 2), np.uint8)],
)
def test_a_frame_that_is_not_hxwx3_uint8_is_refused_with_its_shape_and_type(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match=rf"H×W×3 uint8 BGR frame, got \(48, 64, \d\) {image.dtype}"):
        estimate_fill(image, (0, 0, 8, 8), (8, 8, 8, 8))


@pytest.mark.parametrize("tau", [0.0, -1.0, float("nan")])
def test_tau_must_be_positive(tau: float) -> None:
    with pytest.raises(ValueError, match=f"tau_colour must be positive, got {tau}"):
        estimate_fill(frame(), SPOON, CONTAINER, tau_colour=tau)


def test_the_roi_errors_name_which_roi() -> None:
    with pytest.raises(ValueError, match=r"^spoon_roi \(x=0, y=0, w=0"):
        estimate_fill(frame(), (0, 0, 0, 5), CONTAINER)
    with pytest.raises(ValueError, match=r"^container_roi \(x=0, y=0, w=5, h=0\)"):
        estimate_fill(frame(), SPOON, (0, 0, 5, 0))
    with pytest.raises(ValueError, match=r"an ROI is \(x, y, w, h\), got \(1, 2, 3\)"):
        roi_tuple((1, 2, 3))  # type: ignore[arg-type]


def test_warm_up_runs_the_estimator_once() -> None:
    warm_up()  # raises if the estimator cannot run on its own small frame
