"""The one driver of rounds and learning rates (mlc.training.rounds), on scripted fine-tunes: the
flow and the library's tuning both run it, so its rules are tested once, here."""

from dataclasses import dataclass

import pytest

from mlc.training.rounds import another_round, lowest_selection_score, self_training_rounds


@dataclass(frozen=True)
class Scripted:
    name: str
    selected_epoch: int
    selection_score: float


def scripted(rounds: list[list[Scripted]]):
    """A one_round that returns the scripted rounds in turn and records what each started from."""
    started_from = []

    def one_round(number: int, start: Scripted | None) -> list[Scripted]:
        started_from.append((number, start))
        return rounds[number - 1]

    return one_round, started_from


def test_each_round_starts_from_the_last_pick_while_the_score_improves():
    script = [
        [Scripted("r1 lr1", 2, 0.50), Scripted("r1 lr2", 3, 0.40)],
        [Scripted("r2 lr1", 1, 0.30), Scripted("r2 lr2", 1, 0.35)],
        [Scripted("r3 lr1", 4, 0.20), Scripted("r3 lr2", 2, 0.25)],
    ]
    one_round, started_from = scripted(script)
    heard = []
    finished = self_training_rounds(3, one_round, lambda *args: heard.append(args))
    assert finished == script
    assert started_from == [(1, None), (2, script[0][1]), (3, script[1][0])]
    assert heard == [(1, script[0][1], True), (2, script[1][0], True), (3, script[2][0], True)]
    assert lowest_selection_score(run for runs in finished for run in runs) == script[2][0]


@pytest.mark.parametrize(
    "second, reason",
    [
        ([Scripted("picks its start", 0, 0.10)], "a round that picks its starting model"),
        ([Scripted("worse", 2, 0.45), Scripted("equal", 3, 0.40)], "a round that does not score strictly lower"),
    ],
)
def test_the_rounds_stop_after(second, reason):
    one_round, started_from = scripted([[Scripted("r1", 2, 0.40)], second, [Scripted("never", 1, 0.0)]])
    finished = self_training_rounds(3, one_round)
    assert [runs[0].name for runs in finished] == ["r1", second[0].name], reason
    assert len(started_from) == 2


def test_a_round_with_no_finished_fine_tune_ends_the_rounds():
    one_round, started_from = scripted([[Scripted("r1", 2, 0.40)], [], [Scripted("never", 1, 0.0)]])
    assert [[run.name for run in runs] for runs in self_training_rounds(3, one_round)] == [["r1"]]
    assert len(started_from) == 2


def test_the_first_of_equal_scores_wins_and_rounds_are_checked():
    first, second = Scripted("first", 1, 0.3), Scripted("second", 2, 0.3)
    assert lowest_selection_score([first, second]) is first
    with pytest.raises(ValueError, match="at least 1"):
        self_training_rounds(0, scripted([])[0])


def test_another_round_needs_a_new_model_that_scores_strictly_lower():
    assert another_round(None, 1, 5.0) and another_round(1.0, 2, 0.9)
    assert not another_round(None, 0, 1.0) and not another_round(1.0, 2, 1.0)
