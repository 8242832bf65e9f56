"""`powderbot fill IMAGE`: Algorithm 1 on one saved frame, and an overlay for setting ROIs by eye."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from powderbot.controller.cli.common import from_schema, json_parent, lab_parent, use
from powderbot.drivers.errors import ConfigError

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    import numpy as np

    from powderbot.models.fill import FillEstimate, RoiTuple


_SPOON_BGR = (0, 200, 0)
_CONTAINER_BGR = (255, 128, 0)
_MASK_BGR = (0, 220, 255)  # pixels within τ of C_ref
_COMPONENT_BGR = (255, 0, 255)  # the largest component, A_powder


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "fill",
        help="estimate the spatula's fill (P_fill, Algorithm 1) on a saved camera frame",
        description="Estimate P_fill on a saved frame. ROIs and τ default to the lab file's camera and "
        "fill sections; --overlay draws both ROIs, the colour mask and the chosen component, which is "
        "how to check ROIs for a new camera.",
    )
    parser.add_argument("image", type=Path, metavar="IMAGE", help="a colour frame (PNG, JPEG, …)")
    parser.add_argument("--spoon-roi", metavar="X,Y,W,H", help="the spatula's ROI in pixels")
    parser.add_argument("--container-roi", metavar="X,Y,W,H", help="the source container's ROI")
    parser.add_argument(
        "--tau", type=from_schema("FillConfig", "tau_colour"),
        help="LAB colour distance threshold (default: the lab's, 30)",
    )
    use(parser, lab_parent(help='lab file (default: the simulated lab)'))
    use(parser, json_parent(help='print one JSON object instead of text'))
    parser.add_argument("--overlay", type=Path, metavar="OUT.png", help="write an annotated copy here")
    parser.set_defaults(func=run)


def parse_roi(text: str, option: str) -> RoiTuple:
    """'X,Y,W,H' as four integers, or a ConfigError naming the option."""
    parts = [p.strip() for p in text.split(",")]
    try:
        x, y, w, h = (int(p) for p in parts)
    except ValueError:
        raise ConfigError(f"{option}: expected X,Y,W,H as four integers, got {text!r}") from None
    return (x, y, w, h)


def read_image(path: Path) -> np.ndarray:
    """The image as H×W×3 BGR, or a ConfigError saying why it could not be read."""
    import cv2

    if not path.is_file():
        raise ConfigError(f"{path}: image not found")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ConfigError(f"{path}: not an image OpenCV can read")
    return image


def check_overlay_path(path: Path) -> None:
    """Before any work: an image format OpenCV can write, into a folder that exists."""
    import cv2

    if path.is_dir():
        raise ConfigError(f"--overlay {path}: is a directory, not an image file")
    if not cv2.haveImageWriter(str(path)):
        raise ConfigError(
            f"--overlay {path}: OpenCV cannot write {path.suffix or 'a file without suffix'}; use .png or .jpg"
        )
    if not path.parent.is_dir():
        raise ConfigError(f"--overlay {path}: no such folder {path.parent}")


def run(args: argparse.Namespace) -> int:
    import cv2

    from powderbot.controller.lab.config import load_lab
    from powderbot.models.fill import estimate_fill

    if args.overlay is not None:
        check_overlay_path(args.overlay)
    lab = load_lab(args.lab)
    image = read_image(args.image)
    spoon = parse_roi(args.spoon_roi, "--spoon-roi") if args.spoon_roi else lab.camera.spoon_roi.as_tuple()
    container = (
        parse_roi(args.container_roi, "--container-roi") if args.container_roi else lab.camera.container_roi.as_tuple()
    )
    tau = lab.fill.tau_colour if args.tau is None else args.tau
    try:
        estimate = estimate_fill(
            image,
            spoon,
            container,
            tau,
            max_reference_spread=lab.fill.max_reference_spread,
            with_masks=args.overlay is not None,
        )
    except ValueError as exc:
        raise ConfigError(f"{args.image}: {exc}") from None
    if args.overlay is not None:
        try:
            written = cv2.imwrite(str(args.overlay), render_overlay(image, estimate))
        except cv2.error:
            written = False
        if not written:
            raise ConfigError(f"--overlay {args.overlay}: could not write the overlay")
    print(json.dumps(_report(args, estimate, tau)) if args.json else _text(estimate, tau))
    return 0


def render_overlay(image: np.ndarray, estimate: FillEstimate) -> np.ndarray:
    """A copy of `image` with both ROIs outlined, M_binary tinted and the chosen component filled."""
    import cv2

    if estimate.mask is None or estimate.component is None:
        raise ValueError("render_overlay needs an estimate made with with_masks=True")
    out = image.copy()
    x, y, w, h = estimate.spoon_roi
    roi = out[y : y + h, x : x + w]
    tinted = roi.copy()
    tinted[estimate.mask.astype(bool)] = _MASK_BGR
    tinted[estimate.component] = _COMPONENT_BGR
    cv2.addWeighted(tinted, 0.6, roi, 0.4, 0.0, dst=roi)
    for (rx, ry, rw, rh), colour, label in (
        (estimate.spoon_roi, _SPOON_BGR, f"spoon {estimate.p_fill:.1f}%"),
        (estimate.container_roi, _CONTAINER_BGR, "container" + (" (low conf.)" * estimate.low_confidence)),
    ):
        cv2.rectangle(out, (rx - 1, ry - 1), (rx + rw, ry + rh), colour, 1)
        cv2.putText(out, label, (rx, max(ry - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return out


def _report(args: argparse.Namespace, estimate: FillEstimate, tau: float) -> dict[str, Any]:
    return {
        "image": str(args.image),
        "p_fill": estimate.p_fill,
        "component_area_px": estimate.component_area_px,
        "spoon_area_px": estimate.spoon_area_px,
        "spoon_roi": list(estimate.spoon_roi),
        "container_roi": list(estimate.container_roi),
        "tau": tau,
        "reference_lab": list(estimate.reference_lab),
        "reference_spread": estimate.reference_spread,
        "low_confidence": estimate.low_confidence,
        "overlay": None if args.overlay is None else str(args.overlay),
    }


def _text(estimate: FillEstimate, tau: float) -> str:
    L, a, b = estimate.reference_lab
    lines = [
        f"P_fill = {estimate.p_fill:.2f} % ({estimate.component_area_px} of {estimate.spoon_area_px} px "
        f"in spoon ROI {list(estimate.spoon_roi)}, τ = {tau:g})",
        f"C_ref = LAB ({L:.1f}, {a:.1f}, {b:.1f}) from container ROI {list(estimate.container_roi)}, "
        f"spread {estimate.reference_spread:.1f}",
    ]
    if estimate.low_confidence:
        lines.append("warning: the container ROI is not one uniform colour; P_fill is low confidence")
    return "\n".join(lines)
