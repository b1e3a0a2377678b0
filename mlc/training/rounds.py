"""Self-training in rounds over several configurations (360-MLC, architecture section 5): the one
driver that both the flow ``adapt`` and :func:`mlc.training.tuning.tune_without_labels` (and so the
benchmarks) run. Each round fine-tunes every configuration from the last round's pick, on the
pseudo-labels that pick predicts; the rounds go on while the selection score improves."""

from __future__ import annotations

from typing import Callable, Iterable, Protocol, TypeVar

from mlc.selection import lowest_score


class FineTuned(Protocol):
    """What the rounds read of a finished fine-tune: the epoch it selected and that epoch's score."""

    @property
    def selected_epoch(self) -> int: ...

    @property
    def selection_score(self) -> float: ...


Run = TypeVar("Run", bound=FineTuned)


def another_round(previous_best: float | None, selected_epoch: int, selection_score: float) -> bool:
    """Whether self-training goes on after a round that selected ``selected_epoch``, scoring ``selection_score``.

    It goes on while a round selects a new model (not its epoch 0, the model it started from,
    which would give the same pseudo-labels again) that scores strictly lower than the best of
    the rounds before (``previous_best``; None for the first round).
    """
    return selected_epoch > 0 and (previous_best is None or selection_score < previous_best)


def lowest_selection_score(runs: Iterable[Run]) -> Run:
    """The fine-tune whose selected epoch scores lowest, the first of equals (:func:`mlc.selection.lowest_score`)."""
    return lowest_score(runs, lambda run: run.selection_score)


def self_training_rounds(
    rounds: int,
    one_round: Callable[[int, Run | None], list[Run]],
    on_round: Callable[[int, Run, bool], None] | None = None,
) -> list[list[Run]]:
    """Up to ``rounds`` rounds; the fine-tunes of each round that ran, in order.

    Round ``k`` is ``one_round(k, start)``: every configuration fine-tuned from ``start``, the
    previous round's pick (None in round 1: the model the adaptation starts from), on the
    pseudo-labels it predicts; it returns the fine-tunes that finished, and none ends the rounds.
    The rounds stop when a round's pick (:func:`lowest_selection_score`) is its starting model or does
    not score lower than the rounds before (:func:`another_round`); ``on_round(k, pick, go_on)``
    hears each round. The adaptation's winner is :func:`lowest_selection_score` over every round.
    """
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    finished: list[list[Run]] = []
    start: Run | None = None
    for number in range(1, rounds + 1):
        runs = one_round(number, start)
        if not runs:
            break
        finished.append(runs)
        pick = lowest_selection_score(runs)
        go_on = another_round(
            None if start is None else start.selection_score, pick.selected_epoch, pick.selection_score
        )
        if on_round is not None:
            on_round(number, pick, go_on)
        if not go_on:
            break
        start = pick
    return finished
