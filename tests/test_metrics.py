from pathlib import Path

import numpy as np
import pytest

from mlc.geometry import pose_matrix
from mlc.metrics import layout_metrics, layout_scores
from mlc.scenes.corner_annotations import corner_layout_boundaries, read_corner_layout
from mlc.synth.layout import footprint_boundaries

REAL = Path(__file__).resolve().parent / "fixtures" / "real"


def box_layout(
    width_m: float, depth_m: float, cam_h: float = 1.6, room_h: float = 2.8, columns: int = 1024, centre=(0.0, 0.0)
) -> np.ndarray:
    footprint = np.array(
        [
            [-width_m / 2, -depth_m / 2],
            [width_m / 2, -depth_m / 2],
            [width_m / 2, depth_m / 2],
            [-width_m / 2, depth_m / 2],
        ]
    ) - np.asarray(centre)
    return footprint_boundaries(footprint, pose_matrix(np.eye(3), (0, -cam_h, 0)), cam_h, room_h, columns).astype(
        np.float64
    )


def test_identical_layouts_are_perfect():
    gt = box_layout(4, 3)
    m = layout_metrics(gt, gt)
    assert m["iou_2d"] == pytest.approx(1.0) and m["iou_3d"] == pytest.approx(1.0)
    assert m["rmse"] == pytest.approx(0.0, abs=1e-9) and m["delta_1"] == 1.0


def test_a_box_against_half_its_width():
    # Full box x in [-2.5, 1.5], half box x in [-0.5, 1.5]: both contain the camera at the origin.
    full = box_layout(4, 3, centre=(0.5, 0))
    half = box_layout(2, 3, centre=(-0.5, 0))
    m = layout_metrics(half, full)
    assert m["iou_2d"] == pytest.approx(0.5, abs=2e-3)
    # Same height, so the 3D IoU equals the 2D one.
    assert m["iou_3d"] == pytest.approx(m["iou_2d"], abs=2e-3)
    assert m["rmse"] > 0 and m["delta_1"] < 1


def test_ious_are_scale_invariant_and_height_matters_in_3d():
    small, large = box_layout(4, 3), box_layout(5, 3.5)
    base = layout_metrics(small, large, cam_h=1.6)
    scaled = layout_metrics(small, large, cam_h=3.2)
    assert scaled["iou_2d"] == pytest.approx(base["iou_2d"]) and scaled["iou_3d"] == pytest.approx(base["iou_3d"])
    assert scaled["rmse"] == pytest.approx(2 * base["rmse"])
    lower_ceiling = box_layout(4, 3, room_h=2.4)
    m = layout_metrics(lower_ceiling, small)
    assert m["iou_2d"] == pytest.approx(1.0, abs=1e-6)
    assert m["iou_3d"] == pytest.approx((2.4 - 0) / 2.8, abs=1e-3)


def test_an_invalid_prediction_scores_zero_and_is_flagged():
    gt = box_layout(4, 3)
    bad = gt.copy()
    bad[1, 100:120] = -0.1  # floor boundary above the horizon
    scores = layout_scores(bad, gt)
    assert scores.invalid and scores.iou_2d == 0.0 and scores.iou_3d == 0.0
    assert np.isfinite(scores.rmse) and 0 < scores.delta_1 < 1
    assert not layout_scores(gt, gt).invalid


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError, match=r"\(2, W\)"):
        layout_metrics(np.zeros((2, 8)), np.zeros((2, 16)))


def real_corners() -> tuple[np.ndarray, np.ndarray, float, float]:
    """The fixture's wall corners: longitude (rad), horizontal distance, camera and room height."""
    layout = read_corner_layout(REAL / "pano_bathroom.layout.json")
    return layout.longitudes, layout.distances, layout.cam_h, layout.room_h


def real_layout(columns: int) -> tuple[np.ndarray, float]:
    """The fixture's annotated corners as dense boundaries (our conventions)."""
    layout = read_corner_layout(REAL / "pano_bathroom.layout.json")
    return corner_layout_boundaries(layout, columns), layout.cam_h


def test_real_annotation_becomes_boundaries_that_pass_through_its_corners():
    # Many columns, so that the column nearest to a corner is within 4e-4 rad of it.
    gt, cam_h = real_layout(8192)
    theta, distance, _, room_h = real_corners()
    columns = np.floor((theta / (2 * np.pi) + 0.5) * 8192).astype(int) % 8192
    np.testing.assert_allclose(gt[1, columns], np.arctan2(cam_h, distance), atol=2e-3)
    np.testing.assert_allclose(gt[0, columns], -np.arctan2(room_h - cam_h, distance), atol=2e-3)


def test_metrics_of_the_real_annotation_against_itself_and_a_shrunk_copy():
    gt, cam_h = real_layout(1024)
    assert layout_metrics(gt, gt, cam_h)["iou_2d"] == pytest.approx(1.0)
    # Walls 10 % closer in every direction: the floor area shrinks by 0.81.
    closer = gt.copy()
    closer[1] = np.arctan(np.tan(gt[1]) / 0.9)
    assert layout_metrics(closer, gt, cam_h)["iou_2d"] == pytest.approx(0.81, abs=2e-3)


def test_a_file_that_is_not_a_corner_annotation_is_a_clear_error(tmp_path):
    path = tmp_path / "layout.json"
    path.write_text('{"layoutPoints": {"points": [{"coords": [0.5]}]}}')
    with pytest.raises(ValueError, match="layout.json: not a corner annotation"):
        read_corner_layout(path)
