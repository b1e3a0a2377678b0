"""The selection benchmark's quick part runs end to end (real training, tiny scale) and scores every candidate."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mlc.selection import SELECTION_SCORES

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent


def test_quick_selection_benchmark(tmp_path):
    run = quick_part(tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    (result,) = [json.loads(path.read_text()) for path in (tmp_path / "runs").glob("*.json")]
    assert [row["epoch"] for row in result["epochs"]] == [0, 1]
    for row in result["epochs"]:
        assert (
            set(SELECTION_SCORES) <= set(row["scores"])
            and 0 <= row["held_out_iou_2d"] <= 1
            and 0 <= row["adapted_iou_2d"] <= 1
        )
    quality = result["pseudo_label_quality"]
    assert set(quality) == {"predictions", "median", "mean", "mode", "ray_casting"} and all(
        0 <= v <= 1 for v in quality.values()
    )
    # Epoch 0 is the pre-trained model, whose predictions the pseudo-labels are made from: a benchmark that scored
    # another model, or other rooms, at epoch 0 would report two numbers here.
    assert quality["predictions"] == pytest.approx(result["epochs"][0]["adapted_iou_2d"])
    for name in SELECTION_SCORES:
        assert f"| quick | `{name}` |" in run.stdout
    assert "| quick | 0 |" in run.stdout  # the gain table, per seed
    # A second run finds the rows and trains nothing: the same tables.
    again = quick_part(tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    assert table_rows(again.stdout) == table_rows(run.stdout)


def quick_part(work: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "benchmarks.selection", "--part", "quick", "--work", str(work)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )


def table_rows(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("|")]


def test_only_the_parts_named_test_read_the_test_seeds():
    from benchmarks.protocol import SEEDS
    from benchmarks.selection_captures import MEAN_TEACHER_RATE, MEAN_TEACHER_RATES
    from benchmarks.selection_parts import PARTS

    for part, (_, seeds) in PARTS.items():
        split = "test" if part.startswith("test_") else "dev"
        assert set(seeds) <= set(SEEDS[split]), f"part {part} runs seeds {seeds} outside {split}"
    # The baseline's test rate is one dev swept.
    assert MEAN_TEACHER_RATE in MEAN_TEACHER_RATES


def test_each_round_is_picked_by_the_score_its_run_ran():
    from benchmarks.selection_tables import rounds_table

    def checkpoint(round_: int, epoch: int, held_out: float, vote_spread: float, free_space: float) -> dict:
        scores = {"vote_spread": vote_spread, "free_space": free_space}
        return {
            "round": round_,
            "epoch": epoch,
            "held_out_iou_2d": held_out,
            "adapted_iou_2d": held_out,
            "scores": scores,
        }

    epochs = [checkpoint(1, 0, 0.5, 1.0, 1.0), checkpoint(1, 1, 0.6, 0.1, 0.9), checkpoint(1, 2, 0.7, 0.5, 0.2)]
    epochs += [checkpoint(2, 1, 0.4, 0.05, 0.8), checkpoint(2, 2, 0.65, 0.3, 0.1)]
    runs = [{"capture": "c", "seed": 0, "selection": name, "epochs": epochs} for name in ("vote_spread", "free_space")]
    lines = rounds_table(runs)
    by_score = {name: line for line in lines[2:] for name in ("vote_spread", "free_space") if f"`{name}`" in line}
    assert "50.0 -> 60.0 -> 40.0" in by_score["vote_spread"] and "50.0 -> 70.0 -> 65.0" in by_score["free_space"]


def test_the_interval_table_pairs_each_room_with_itself():
    from benchmarks.selection_tables import interval_table

    def checkpoint(epoch: int, held_out: list[float], adapted: list[float], score: float) -> dict:
        return {
            "epoch": epoch,
            "held_out_iou_2d": sum(held_out) / len(held_out),
            "held_out_rooms": held_out,
            "adapted_rooms": adapted,
            "scores": {"free_space": score},
        }

    runs = [
        {
            "capture": "c",
            "seed": seed,
            "epochs": [
                checkpoint(0, [0.5, 0.4, 0.6], [0.5, 0.5], 1.0),
                checkpoint(1, [0.6, 0.5, 0.7], [0.7, 0.7], 0.1),  # the pick: +10 points in every room
                checkpoint(2, [0.7, 0.6, 0.8], [0.8, 0.8], 0.5),  # the oracle: 10 more
            ],
        }
        for seed in (0, 1)
    ]
    (row,) = interval_table(runs, "free_space")[2:]
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[:9] == [
        "c",
        "0, 1",
        "+10.0 [+10.0, +10.0]",
        "+10.0 / +10.0",
        "+20.0 [+20.0, +20.0]",
        "+20.0 / +20.0",
        "+10.0 [+10.0, +10.0]",
        # against the mean of epochs 1 and 2 (the pre-trained model is no fine-tuned checkpoint): 5 below it
        "-5.0 [-5.0, -5.0]",
        "-5.0 / -5.0",
    ]
    assert cells[10:] == ["+10.0 [+10.0, +10.0]", "+20.0 [+20.0, +20.0]"]  # the seeds agree: no width


def test_the_epoch_budget_compares_each_run_with_its_own_first_epochs():
    from benchmarks.selection_tables import budget_table

    def checkpoint(epoch: int, iou: float, score: float) -> dict:
        return {"epoch": epoch, "held_out_rooms": [iou, iou], "adapted_rooms": [iou], "scores": {"free_space": score}}

    epochs = [checkpoint(0, 0.5, 1.0), checkpoint(1, 0.6, 0.5), checkpoint(2, 0.55, 0.6), checkpoint(3, 0.7, 0.1)]
    runs = [{"capture": "c", "seed": seed, "epochs": epochs} for seed in (1, 0)]
    (row,) = budget_table(runs, "free_space", 2)[2:]
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    # Over every epoch the pick is epoch 3 (70%); within the first 2 it is epoch 1 (60%).
    assert cells == ["c", "0, 1", "+10.0 [+10.0, +10.0]", "+10.0 / +10.0", "+10.0 [+10.0, +10.0]", "3, 3"]


def test_the_targets_table_says_met_or_missed_from_the_rooms():
    from benchmarks.selection_targets import targets_table

    def checkpoint(epoch: int, iou: float, score: float) -> dict:
        rooms = [iou - 0.01, iou, iou + 0.01]
        return {
            "epoch": epoch,
            "held_out_iou_2d": iou,
            "held_out_rooms": rooms,
            "adapted_rooms": rooms,
            "scores": {"free_space": score},
        }

    def run(capture: str, seed: int, gain: float) -> dict:
        # The pick (epoch 1) gains ``gain``; the oracle (epoch 2) is 2 points better on seed 1 only.
        epochs = [checkpoint(0, 0.5, 1.0), checkpoint(1, 0.5 + gain, 0.1), checkpoint(2, 0.5 + gain + 0.02 * seed, 0.5)]
        return {"capture": capture, "seed": seed, "epochs": epochs}

    runs = [run("sparse, mode+L1", seed, 0.18) for seed in (0, 1)] + [
        run("dense, mode+L1", seed, 0.19) for seed in (0, 1)
    ]
    lines = targets_table(runs, "free_space")
    verdicts = [line.rsplit("|", 2)[1].strip() for line in lines[2:]]
    # sparse: +18 held-out (met) and adapted (met); dense: +19 held-out (below +20: missed), adapted met;
    # the pick is within 1.5 of the oracle in 2 of 4 runs (missed).
    assert verdicts == ["met", "met", "**MISSED**", "met", "**MISSED**"]
    assert "2 of 4 runs within, worst 2.0 below" in lines[-1]


def plain_run(capture: str, seed: int, ious: list[float], method: str = "360-MLC") -> dict:
    """A run whose epoch k has held-out and adapted 2D IoU ``ious[k]`` in its two rooms, the last epoch scoring best."""
    epochs = [
        {
            "epoch": k,
            "held_out_iou_2d": iou,
            "held_out_rooms": [iou - 0.01, iou + 0.01],
            "adapted_rooms": [iou, iou],
            "scores": {"free_space": -k},
        }
        for k, iou in enumerate(ious)
    ]
    return {"capture": capture, "seed": seed, "method": method, "epochs": epochs}


def test_the_recipe_table_pairs_each_recipe_with_the_reference_of_its_regime():
    from benchmarks.selection_tables import recipe_table

    runs = [plain_run("sparse, mode+L1", s, [0.5, 0.6]) for s in (0, 1)]
    runs += [plain_run("sparse, median+WBC", s, [0.5, 0.55 + 0.02 * s]) for s in (0, 1)]
    runs += [plain_run("dense, mode+L1", 0, [0.5, 0.7]), plain_run("dense, ray casting+WBC", 0, [0.5, 0.75])]
    lines = recipe_table(runs, "free_space")
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in lines[2:]]
    assert [row[0] for row in rows] == ["sparse, median+WBC", "dense, ray casting+WBC"]
    assert rows[0][1:2] + rows[0][3:4] + rows[0][5:] == ["0, 1", "-5.0 / -3.0", "-5.0 / -3.0"]
    assert rows[0][2].startswith("-4.0 [") and rows[1][2:4] == ["+5.0 [+5.0, +5.0]", "+5.0"]


def test_rooms_held_back_are_compared_with_the_same_capture_trained_on_every_room_and_never_pick_the_start():
    from benchmarks.selection_tables import pick, variant_table

    held_back = plain_run("walk, held back 20%", 0, [0.5, 0.8, 0.7])
    for row in held_back["epochs"]:
        row["selectable"] = row["epoch"] > 0
    held_back["epochs"][0]["scores"]["free_space"] = -10  # the starting model scores best, and is no pick
    assert pick(held_back["epochs"], "free_space")["epoch"] == 2
    runs = [held_back, plain_run("walk, mode+L1", 0, [0.5, 0.6]), plain_run("exact, held back 20%", 0, [0.5, 0.6])]
    (row,) = [
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in variant_table(runs, "free_space", ["walk, held back 20%", "exact, held back 20%"])[2:]
    ]
    assert row == ["walk, held back 20%", "0", "+10.0 [+10.0, +10.0]", "+10.0", "+10.0 [+10.0, +10.0]", "+10.0"]


def test_the_bound_table_divides_the_gain_by_the_supervised_oracle():
    from benchmarks.selection_targets import bound_table

    # 360-MLC gains 16 points; the supervised bound's oracle (epoch 1) 20, its pick (the last epoch) only 10.
    runs = [plain_run("sparse, mode+L1", s, [0.5, 0.6, 0.66]) for s in (0, 1)]
    runs += [plain_run("sparse, supervised", s, [0.5, 0.7, 0.6], "supervised") for s in (0, 1)]
    runs += [plain_run("dense, mode+L1", 0, [0.5, 0.6]), plain_run("dense, supervised", 0, [0.5, 0.9], "supervised")]
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in bound_table(runs, "free_space")[2:]]
    assert rows[0] == [
        "sparse",
        "0, 1",
        "+16.0 [+16.0, +16.0]",
        "+16.0 / +16.0",
        "+20.0 [+20.0, +20.0]",
        "+20.0 / +20.0",
        "80%",
        "80% / 80%",
        "met",
    ]
    assert rows[1][0] == "dense" and rows[1][6:] == ["25%", "25%", "**MISSED**"]


def test_the_capture_targets_table_compares_the_preset_with_the_exact_capture():
    from benchmarks.selection_targets import capture_targets_table

    # The exact capture gains 20 points everywhere; the preset 15 held out (lower end +14: both targets met) and 12
    # on the adapted rooms (60% of 20: the share missed), its ray-cast labels 2 points above the median's (missed).
    runs = [plain_run("exact", s, [0.5, 0.7]) for s in (0, 1)] + [plain_run("preset", s, [0.5, 0.65]) for s in (0, 1)]
    for run in runs[2:]:
        run["epochs"][1]["adapted_rooms"] = [0.62, 0.62]
        run["pseudo_label_quality"] = {"median": 0.6, "ray_casting": 0.62}
    rows = [
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in capture_targets_table(runs, "free_space", "preset", "exact")[2:]
    ]
    assert [row[1:] for row in rows] == [
        ["+15.0 [+15.0, +15.0]", "+15.0 / +15.0", "met"],
        ["+12.0 [+12.0, +12.0]", "+12.0 / +12.0", "met"],
        ["75%", "75% / 75%", "met"],
        ["60%", "60% / 60%", "**MISSED**"],
        ["+2.0", "+2.0 / +2.0", "**MISSED**"],
    ]
    # Where the exact capture loses held-out points, a ratio of two losses would read as a share met: the table
    # gives both gains, and a larger loss under the preset misses.
    for run in runs[:2]:
        run["epochs"][1]["held_out_rooms"] = [0.49, 0.49]
    held_out_share = capture_targets_table(runs, "free_space", "preset", "exact")[4]
    assert held_out_share.endswith("| +15.0 against -1.0 | +15.0 against -1.0 / +15.0 against -1.0 | met |")
    for run in runs[2:]:
        run["epochs"][1]["held_out_rooms"] = [0.45, 0.45]
    held_out_share = capture_targets_table(runs, "free_space", "preset", "exact")[4]
    assert held_out_share.endswith("| -5.0 against -1.0 | -5.0 against -1.0 / -5.0 against -1.0 | **MISSED** |")


def test_the_upright_targets_take_the_seed_as_the_unit_and_pair_upright_with_unaligned_runs():
    from benchmarks.selection_targets import upright_targets_table

    # Upright: held out +10 and +6 (its pick, the last epoch, is also the best checkpoint), adapted +20 and +16; the
    # unaligned runs 2 points lower everywhere.
    runs = [plain_run("upright", 0, [0.5, 0.6]), plain_run("upright", 1, [0.5, 0.56])]
    runs += [plain_run("plain", 0, [0.5, 0.58]), plain_run("plain", 1, [0.5, 0.54])]
    for run, adapted in zip(runs, (0.7, 0.66, 0.68, 0.64)):
        run["epochs"][1]["adapted_rooms"] = [adapted, adapted]
    rows = [
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in upright_targets_table(runs, "free_space", "upright", "plain")[2:]
    ]
    half = 12.71 * 2.0  # t at one degree of freedom times the standard error of +20 and +16 (2 points)
    assert rows[0][1:] == [
        f"+18.0 [{18 - half:+.1f}, {18 + half:+.1f}]",
        "+18.0 [+16.0, +20.0]",
        "+20.0 / +16.0",
        "met",
    ]
    assert rows[1][1] == f"+8.0 [{8 - half:+.1f}, {8 + half:+.1f}]" and rows[1][-1] == "**MISSED**"  # lower end below 0
    assert rows[2][1:4] == ["+0.0 below (median)", "", "+0.0 / +0.0"] and rows[2][-1] == "met"
    assert [row[1] for row in rows[3:]] == ["+2.0 [+2.0, +2.0]", "+2.0 [+2.0, +2.0]"]


def test_the_rounds_gain_table_compares_the_pick_with_round_one_and_with_one_round():
    from benchmarks.selection_tables import rounds_gain_table

    # Round 1 reaches 60%, round 2 (scored best) 55%: the pick is round 2's, 5 points below round 1's pick and
    # 15 below the one-round run's 70%.
    rounds = plain_run("sparse, 3 rounds", 0, [0.5, 0.6, 0.6, 0.55])
    for row, round_number in zip(rounds["epochs"], (1, 1, 2, 2)):
        row["round"] = round_number
    rounds["epochs"][1]["scores"]["free_space"] = -1.5  # round 1's pick, scored worse than round 2's last epoch
    one_round = plain_run("sparse, mode+L1", 0, [0.5, 0.7])
    for row in one_round["epochs"]:
        row["round"] = 1
    (row,) = [
        [cell.strip() for cell in line.strip("|").split("|")]
        for line in rounds_gain_table([rounds, one_round], "free_space")[2:]
    ]
    assert row == [
        "sparse, 3 rounds",
        "0",
        "2",
        "-5.0 [-5.0, -5.0]",
        "-5.0",
        "-15.0 [-15.0, -15.0]",
        "-15.0",
        "-15.0 [-15.0, -15.0]",
        "-15.0",
    ]


def test_points_never_print_minus_zero():
    from benchmarks.common import points

    assert [points(x) for x in (-0.0004, 0.0, 0.1234, -0.05)] == ["+0.0", "+0.0", "+12.3", "-5.0"]
