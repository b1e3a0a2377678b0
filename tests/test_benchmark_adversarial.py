"""The adversarial suite of the selection scores (benchmarks.adversarial) scores what it says it scores."""

import numpy as np
import shapely

from benchmarks.adversarial import SHAPES, WRONG, footprint, no_worse, rises, room_rows, summary, wrong_footprints
from mlc.selection import SELECTION_SCORES, free_space_intrusion


def test_every_room_meets_every_wrong_copy_under_every_score():
    rows = [row for shape in SHAPES for row in room_rows(shape, 0, 0)]
    layouts = {(row["shape"], row["layout"]) for row in rows}
    for shape in SHAPES:
        expected = {"exact", *WRONG, "error 0.01", "error 0.02", "error 0.04", "error 0.08"}
        if shape in ("box", "convex"):
            expected.discard("convex hull")
        assert {layout for s, layout in layouts if s == shape} == expected, shape
    assert len(rows) == len(SELECTION_SCORES) * len(layouts)
    lines = summary(rows)
    assert len(lines) == 2 + len(SELECTION_SCORES) and all(line.count("|") == len(WRONG) + 5 for line in lines)


def test_the_wrong_copies_are_wrong_and_contain_the_cameras_room():
    rng = np.random.default_rng(3)
    for shape in SHAPES:
        true = shapely.Polygon(footprint(shape, rng))
        assert true.is_valid and true.exterior.is_ccw, shape
        for name, outline in wrong_footprints(np.asarray(true.exterior.coords)[:-1]).items():
            wrong = shapely.Polygon(outline)
            assert (
                wrong.is_valid
                and wrong.symmetric_difference(true).area > 0.01 * true.area
                or (name == "convex hull" and shape in ("box", "convex"))
            ), (shape, name)


def test_the_free_space_score_is_not_fooled_by_any_wrong_copy():
    # The gate of issue 25 on a few rooms of another seed than the benchmark's (its dev seeds 0-2, all passing).
    for shape in SHAPES:
        for index in range(3):
            rows = room_rows(shape, 5, index, {"free_space": free_space_intrusion})
            values = {row["layout"]: row["value"] for row in rows}
            assert all(no_worse(values, wrong) for wrong in WRONG if wrong in values), (shape, index, values)
            assert rises(values), (shape, index, values)
