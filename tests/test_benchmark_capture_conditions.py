"""The capture-conditions benchmark's tables pair each condition's rooms with the exact capture's."""

from benchmarks.capture_conditions import LABELS, REFERENCE, WEIGHTED, labels_table, table


def rows_of(condition: str, predictions: float, median: float, ray_casting: float) -> list[dict]:
    return [
        {
            "condition": condition,
            "seed": seed,
            "room": str(room),
            "predictions": predictions + 0.01 * room,
            "median": median + 0.01 * room,
            "mode": median,
            "ray_casting": ray_casting + 0.01 * room,
            # Each weighted vote 3 points above its aggregate with every vote alike.
            **{name: (median + 0.01 * room if base == "median" else median) + 0.03 for name, base in WEIGHTED.items()},
        }
        for seed in (0, 1)
        for room in range(3)
    ]


def cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_each_condition_is_the_exact_capture_minus_its_rooms():
    rows = rows_of(REFERENCE, 0.6, 0.65, 0.66) + rows_of("tilt", 0.55, 0.62, 0.64)
    reference, tilt = (cells(line) for line in table(rows)[2:])
    assert reference[:5] == [REFERENCE, "61.0", "66.0", "65.0", "67.0"] and len(reference) == 1 + 1 + len(LABELS)
    assert tilt[0] == "tilt" and tilt[1] == "56.0, -5.0 [-5.0, -5.0]" and tilt[4] == "65.0, -2.0 [-2.0, -2.0]"
    by_condition = {cells(line)[0]: cells(line)[1:] for line in labels_table(rows)[2:]}
    assert by_condition["tilt"][0] == "+2.0 [+2.0, +2.0]" and by_condition[REFERENCE][0] == "+1.0 [+1.0, +1.0]"
    assert by_condition["tilt"][2:] == ["+3.0 [+3.0, +3.0]"] * len(WEIGHTED)
