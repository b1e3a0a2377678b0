import shutil
from typing import Callable

import numpy as np
import pytest
import torch

from mlc.inference import room_predictions
from mlc.models import HorizonNet, HorizonNetConfig, load_horizonnet
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.scenes import Room, load_split
from mlc.scenes.dataset import Augmentation, LayoutSample
from mlc.synth.generate import SynthConfig, generate_dataset
from mlc.training.mean_teacher import MeanTeacherConfig, ema_update, mean_teacher_train
from mlc.training.rounds import another_round
from mlc.training.self_training import SelfTrainingConfig, predicted_pseudo_labels, self_train, subsample_frames
from mlc.training.tuning import Candidate, hold_back_rooms, subsample_rooms, tune_without_labels

pytestmark = pytest.mark.slow  # training runs

TINY = HorizonNetConfig(backbone="resnet18", base_channels=8, rnn_hidden=16, input_height=64)


def seeded_models(seed: int) -> Callable[[], HorizonNet]:
    """A maker of tiny models, each initialised from ``seed``: every call the same weights, a fresh copy."""

    def fresh() -> HorizonNet:
        torch.manual_seed(seed)
        return HorizonNet(TINY)

    return fresh


@pytest.fixture(scope="module")
def unlabelled_rooms(tmp_path_factory) -> dict[str, Room]:
    """Two target rooms whose ground truth has been deleted: self-training must not need it."""
    out = tmp_path_factory.mktemp("target")
    generate_dataset(out, SynthConfig(domain="target", rooms=2, views=3, height=64, seed=4))
    shutil.rmtree(out / "labels")
    rooms = load_split(out).rooms
    assert all(frame.label_path is None for room in rooms.values() for frame in room.frames)
    return rooms


def test_self_training_checkpoints_every_epoch_and_selects_the_lowest_selection_score(unlabelled_rooms, tmp_path):
    torch.manual_seed(0)
    model = HorizonNet(TINY)
    pseudo = predicted_pseudo_labels(model, unlabelled_rooms)
    config = SelfTrainingConfig(epochs=2, batch_size=2, lr=1e-3)
    seen = []
    record = self_train(model, unlabelled_rooms, pseudo, tmp_path, config, on_epoch=seen.append)
    assert [e.epoch for e in record.epochs] == [0, 1, 2] and seen == record.epochs
    for entry in record.epochs:
        assert entry.checkpoint.is_file() and np.isfinite(entry.h_mlc) and np.isfinite(entry.selection_score)
        saved = load_horizonnet(entry.checkpoint)
        assert saved.metadata["epoch"] == entry.epoch and saved.metadata["h_mlc"] == pytest.approx(entry.h_mlc)
        assert saved.metadata["selection_score"] == pytest.approx(entry.selection_score)
        assert set(entry.room_selection_score) == set(entry.room_h_mlc) == set(unlabelled_rooms)
    assert record.selected.selection_score == min(e.selection_score for e in record.epochs)
    assert record.config["selection"] == config.selection
    # The score of a checkpoint is that checkpoint's own: reloading it predicts the same.
    last = load_horizonnet(record.epochs[-1].checkpoint)
    again = room_predictions(last, unlabelled_rooms)
    now = room_predictions(model, unlabelled_rooms)
    for name in again:
        np.testing.assert_allclose(again[name], now[name], atol=1e-5)
    assert np.isfinite(record.epochs[1].loss) and record.epochs[1].loss > 0


def test_known_start_predictions_score_epoch_0_without_predicting_again(unlabelled_rooms, tmp_path):
    """The pipeline hands the fine-tune its boundaries table (the starting model's predictions):
    epoch 0 is scored on them, the same scores as predicting, and on nothing else."""
    torch.manual_seed(0)
    model = HorizonNet(TINY)
    config = SelfTrainingConfig(epochs=0, batch_size=2)
    pseudo = predicted_pseudo_labels(model, unlabelled_rooms)
    predicted = self_train(model, unlabelled_rooms, pseudo, tmp_path / "predicted", config).epochs[0]
    known = room_predictions(model, unlabelled_rooms)
    given = self_train(model, unlabelled_rooms, pseudo, tmp_path / "given", config, start_predictions=known).epochs[0]
    assert given.selection_score == pytest.approx(predicted.selection_score) and given.h_mlc == pytest.approx(
        predicted.h_mlc
    )
    flattened = {
        name: np.broadcast_to(phi.mean(axis=(0, 2), keepdims=True), phi.shape).copy() for name, phi in known.items()
    }
    assert self_train(model, unlabelled_rooms, pseudo, tmp_path / "other", config, start_predictions=flattened).epochs[
        0
    ].selection_score != pytest.approx(predicted.selection_score)
    partial = self_train(
        model,
        unlabelled_rooms,
        pseudo,
        tmp_path / "partial",
        config,
        start_predictions=dict(list(flattened.items())[:1]),
    ).epochs[0]
    assert partial.selection_score == pytest.approx(
        predicted.selection_score
    )  # not every room known: all are predicted


def constant_model(ceiling_rad: float, floor_rad: float) -> HorizonNet:
    """A model that outputs the same boundaries whatever the image: its head ignores the features."""
    model = HorizonNet(TINY)
    with torch.no_grad():
        model.linear.weight.zero_()
        model.linear.bias[4:8] = ceiling_rad
        model.linear.bias[8:12] = floor_rad
    return model


def test_perfect_predictions_leave_a_perfect_model_unchanged(unlabelled_rooms, tmp_path):
    # Cameras at the centre of a round room see a constant boundary in every direction, so a
    # constant model is perfect there, and its pseudo-labels agree with it exactly.
    room = next(iter(unlabelled_rooms.values()))
    frames = tuple(
        type(frame)(
            **{
                **frame.__dict__,
                "geometry": type(frame.geometry)(
                    translation=np.array([0.0, -1.5, 0.0]),
                    quaternion=np.array([0.0, np.sin(a / 2), 0.0, np.cos(a / 2)]),
                    cam_h=1.5,
                ),
            }
        )
        for frame, a in zip(room.frames, (0.0, 2.0, 4.0))
    )
    centred = {"round": Room(name="round", frames=frames)}
    model = constant_model(-0.45, 0.6)
    pseudo = predicted_pseudo_labels(model, centred)
    np.testing.assert_allclose(
        pseudo["round"].phi, np.broadcast_to(np.array([[-0.45], [0.6]]), pseudo["round"].phi.shape), atol=1e-6
    )
    before = room_predictions(model, centred)["round"]
    # Official learning rate; Adam still takes lr-sized steps on float32 round-off residuals
    # (1e-7 rad), so "unchanged" means within a fraction of a pixel (a row is 6e-3 rad here).
    config = SelfTrainingConfig(epochs=2, batch_size=3, augmentation=Augmentation.none())
    record = self_train(model, centred, pseudo, tmp_path, config)
    # WBC weighs every column by 1 / (std_floor + min_std)^2 here: undo it to read radians.
    mean_residual_rad = max(e.loss for e in record.epochs[1:]) * (config.std_floor + config.min_std) ** 2
    assert mean_residual_rad < 2e-4
    np.testing.assert_allclose(room_predictions(model, centred)["round"], before, atol=5e-4)


def test_wbc_and_l1_both_train(unlabelled_rooms, tmp_path):
    for loss in ("wbc", "l1"):
        torch.manual_seed(1)
        model = HorizonNet(TINY)
        pseudo = predicted_pseudo_labels(model, unlabelled_rooms, aggregate="mean")
        record = self_train(
            model, unlabelled_rooms, pseudo, tmp_path / loss, SelfTrainingConfig(epochs=1, batch_size=3, loss=loss)
        )
        assert record.config["loss"] == loss and np.isfinite(record.epochs[1].loss)


def test_the_teacher_follows_the_ema_formula():
    torch.manual_seed(2)
    student, teacher = HorizonNet(TINY), HorizonNet(TINY)
    for buffer in student.buffers():
        buffer.fill_(5)
    before = [t.detach().clone() for t in teacher.parameters()]
    buffers_before = [t.detach().clone() for t in teacher.buffers()]
    ema_update(teacher, student, decay=0.9)
    for t, b, s in zip(teacher.parameters(), before, student.parameters()):
        torch.testing.assert_close(t, 0.9 * b + 0.1 * s)
    # Batch-norm statistics are the teacher's own, not the student's of perturbed images.
    for t, b in zip(teacher.buffers(), buffers_before):
        torch.testing.assert_close(t, b)


def test_the_mean_teacher_keeps_the_pretrained_batch_norm_statistics(unlabelled_rooms, tmp_path):
    torch.manual_seed(3)
    student = HorizonNet(TINY)
    for module in student.modules():  # statistics no fresh model has, as a pre-trained one's
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.normal_()
            module.running_var.uniform_(0.5, 2.0)
    pretrained = {k: v.clone() for k, v in student.state_dict().items() if "running" in k}
    record = mean_teacher_train(
        student, unlabelled_rooms, tmp_path, MeanTeacherConfig(epochs=1, batch_size=3, lr=1e-3, noise_std=0.3)
    )
    teacher = load_horizonnet(record.epochs[1].checkpoint).state_dict()
    for name, statistic in pretrained.items():
        torch.testing.assert_close(teacher[name], statistic, msg=name)
        torch.testing.assert_close(student.state_dict()[name], statistic, msg=name)


def test_mean_teacher_runs_with_and_without_source_labels(unlabelled_rooms, tmp_path, tiny_source_samples):
    for name, source in (("st", None), ("with_source", tiny_source_samples)):
        torch.manual_seed(3)
        student = HorizonNet(TINY)
        start = [p.detach().clone() for p in student.parameters()]
        record = mean_teacher_train(
            student,
            unlabelled_rooms,
            tmp_path / name,
            MeanTeacherConfig(epochs=1, batch_size=3, lr=1e-3),
            source_samples=source,
        )
        assert [e.epoch for e in record.epochs] == [0, 1] and record.selected.selection_score == min(
            e.selection_score for e in record.epochs
        )
        assert any(not torch.equal(p, q) for p, q in zip(student.parameters(), start))
        # What is checkpointed is the teacher: an EMA, so it moved less than the student.
        teacher = load_horizonnet(record.epochs[1].checkpoint)
        moved_teacher = sum((t - q).abs().sum() for t, q in zip(teacher.parameters(), start))
        moved_student = sum((p - q).abs().sum() for p, q in zip(student.parameters(), start))
        assert 0 < moved_teacher < moved_student


@pytest.fixture(scope="module")
def tiny_source_samples(tmp_path_factory):
    out = tmp_path_factory.mktemp("source")
    generate_dataset(out, SynthConfig(domain="source", rooms=1, views=3, height=64, seed=5))
    return [LayoutSample.with_ground_truth(frame) for room in load_split(out).rooms.values() for frame in room.frames]


def test_the_pseudo_labels_weigh_their_votes_by_distance_as_asked(unlabelled_rooms):
    model = seeded_models(3)()
    predictions = room_predictions(model, unlabelled_rooms)
    weighted = predicted_pseudo_labels(model, unlabelled_rooms, "mode", distance_power=2.0)
    alike = predicted_pseudo_labels(model, unlabelled_rooms, "mode")
    for name, room in unlabelled_rooms.items():
        expected = multiview_pseudo_labels(predictions[name], room.poses, room.cam_h, "mode", distance_power=2.0)
        np.testing.assert_array_equal(weighted[name].phi, expected.phi)
    assert any(not np.array_equal(weighted[name].phi, alike[name].phi) for name in unlabelled_rooms)


@pytest.mark.parametrize("aggregate, power", [("mode", -1.0), ("median", float("nan")), ("ray_casting", 2.0)])
def test_a_fine_tune_refuses_votes_it_cannot_weigh(aggregate, power):
    with pytest.raises(ValueError, match="distance_power"):
        SelfTrainingConfig(aggregate=aggregate, distance_power=power)


def test_the_anchor_keeps_the_fine_tune_nearer_its_start(unlabelled_rooms, tmp_path):
    fresh = seeded_models(6)
    start = list(fresh().parameters())
    pseudo = predicted_pseudo_labels(fresh(), unlabelled_rooms)

    def moved(anchor_decay: float) -> float:
        model = fresh()
        config = SelfTrainingConfig(epochs=1, batch_size=2, lr=1e-3, anchor_decay=anchor_decay)
        self_train(model, unlabelled_rooms, pseudo, tmp_path / f"anchor{anchor_decay:g}", config)
        return float(sum(((p.detach() - q.detach()) ** 2).sum() for p, q in zip(model.parameters(), start)) ** 0.5)

    free, anchored = moved(0.0), moved(500.0)
    assert 0 < anchored < 0.5 * free


@pytest.mark.parametrize("anchor_decay", [-1.0, float("nan"), 1e3])
def test_a_fine_tune_refuses_an_anchor_that_overshoots_or_pushes_away(anchor_decay):
    with pytest.raises(ValueError, match="anchor_decay"):
        SelfTrainingConfig(lr=1e-3, anchor_decay=anchor_decay)


def test_tuning_picks_the_lowest_selection_score_over_candidates_and_epochs(unlabelled_rooms, tmp_path):
    fresh = seeded_models(4)
    candidates = [
        Candidate("lr_1e-3", SelfTrainingConfig(epochs=1, batch_size=3, lr=1e-3)),
        Candidate("lr_1e-2_half", SelfTrainingConfig(epochs=1, batch_size=3, lr=1e-2), room_fraction=0.5),
    ]
    result = tune_without_labels(fresh, unlabelled_rooms, candidates, tmp_path)
    scores = {(name, e.epoch): e.selection_score for name, record in result.rounds[0].items() for e in record.epochs}
    assert len(scores) == 4
    assert (result.best_name, result.best_epoch) == min(scores, key=scores.get)
    # Epoch 0 is the same pre-trained model for every candidate, scored on the same rooms.
    assert scores["lr_1e-3", 0] == pytest.approx(scores["lr_1e-2_half", 0])


def test_rooms_held_back_are_scored_alone_and_the_starting_model_is_no_pick(unlabelled_rooms, tmp_path):
    fresh = seeded_models(4)
    candidates = [Candidate("lr_1e-3", SelfTrainingConfig(epochs=2, batch_size=3, lr=1e-3))]
    result = tune_without_labels(fresh, unlabelled_rooms, candidates, tmp_path, held_back=0.5)
    trained, held = hold_back_rooms(unlabelled_rooms, 0.5)
    assert result.held_back == list(held) and len(held) == 1 and set(trained) | set(held) == set(unlabelled_rooms)
    record = result.rounds[0]["lr_1e-3"]
    assert all(set(entry.room_selection_score) == set(held) for entry in record.epochs)
    fine_tuned = {e.epoch: e.selection_score for e in record.epochs if e.epoch > 0}
    assert result.best_epoch == record.selected_epoch == min(fine_tuned, key=fine_tuned.get)
    with pytest.raises(ValueError, match="at least one epoch"):
        tune_without_labels(
            fresh, unlabelled_rooms, [Candidate("none", SelfTrainingConfig(epochs=0))], tmp_path, 1, None, 0.5
        )


def test_holding_rooms_back_keeps_one_to_train_on_and_says_what_it_needs(unlabelled_rooms):
    trained, held = hold_back_rooms(unlabelled_rooms, 0.9)
    assert len(trained) == 1 and len(held) == 1
    assert set(trained).isdisjoint(held) and set(trained) | set(held) == set(unlabelled_rooms)
    with pytest.raises(ValueError, match=r"in \(0, 1\)"):
        hold_back_rooms(unlabelled_rooms, 1.0)
    with pytest.raises(ValueError, match="at least 2 rooms"):
        hold_back_rooms(dict(list(unlabelled_rooms.items())[:1]), 0.5)


def test_subsampling_keeps_at_least_two_frames_per_room(unlabelled_rooms):
    kept = subsample_frames(unlabelled_rooms, 0.1)
    assert all(len(room.frames) == 2 for room in kept.values())
    assert subsample_frames(unlabelled_rooms, 1.0) == unlabelled_rooms
    assert len(subsample_rooms(unlabelled_rooms, 0.5)) == 1


def test_setting_1_mixes_labelled_source_frames(unlabelled_rooms, tmp_path, tiny_source_samples):
    # lr 0 keeps the model as it is and a std floor of 1 rad keeps the pseudo-label term small
    # (about 0.1), so a source term against labels 1 rad off shows as about +1 in the loss.
    config = SelfTrainingConfig(epochs=1, batch_size=3, lr=0.0, std_floor=1.0)
    far_off = [LayoutSample(s.image_path, phi=s.phi + 1.0, std=s.std) for s in tiny_source_samples]
    torch.manual_seed(5)
    model = HorizonNet(TINY)
    pseudo = predicted_pseudo_labels(model, unlabelled_rooms)
    with_source = self_train(model, unlabelled_rooms, pseudo, tmp_path / "s1", config, source_samples=far_off)
    torch.manual_seed(5)
    model = HorizonNet(TINY)
    without = self_train(model, unlabelled_rooms, pseudo, tmp_path / "s2", config)
    assert with_source.epochs[1].loss > without.epochs[1].loss + 0.5


class Interrupted(Exception):
    pass


# Anchored, a resumed run must pull towards the weights it was given, not those of the epoch it resumes from.
@pytest.mark.parametrize("anchor_decay", [0.0, 300.0])
def test_an_interrupted_run_resumes_after_its_last_epoch_as_if_never_stopped(unlabelled_rooms, tmp_path, anchor_decay):
    fresh = seeded_models(0)
    config = SelfTrainingConfig(epochs=3, batch_size=2, lr=1e-3, anchor_decay=anchor_decay)
    pseudo = predicted_pseudo_labels(fresh(), unlabelled_rooms)
    straight = self_train(fresh(), unlabelled_rooms, pseudo, tmp_path / "straight", config)

    def stop_after_first(entry):
        if entry.epoch == 1:
            raise Interrupted

    with pytest.raises(Interrupted):
        self_train(fresh(), unlabelled_rooms, pseudo, tmp_path / "resumed", config, on_epoch=stop_after_first)
    heard = []
    model = fresh()
    resumed = self_train(model, unlabelled_rooms, pseudo, tmp_path / "resumed", config, on_epoch=heard.append)
    assert [e.epoch for e in heard] == [2, 3]  # epochs 0 and 1 are not trained or scored again
    assert [e.epoch for e in resumed.epochs] == [0, 1, 2, 3] and resumed.selected_epoch == straight.selected_epoch
    assert [e.h_mlc for e in resumed.epochs] == pytest.approx([e.h_mlc for e in straight.epochs], abs=1e-9)
    assert [e.selection_score for e in resumed.epochs] == pytest.approx(
        [e.selection_score for e in straight.epochs], abs=1e-9
    )
    final = load_horizonnet(straight.epochs[-1].checkpoint).state_dict()
    for name, value in model.state_dict().items():
        torch.testing.assert_close(value, final[name], rtol=0, atol=0, msg=name)

    # Other settings in the same folder do not resume: they start over.
    other = self_train(
        fresh(),
        unlabelled_rooms,
        pseudo,
        tmp_path / "resumed",
        SelfTrainingConfig(epochs=1, batch_size=2, lr=5e-4),
        on_epoch=heard.append,
    )
    assert [e.epoch for e in heard[2:]] == [0, 1] and len(other.epochs) == 2


def test_rounds_start_from_the_last_pick_and_stop_when_nothing_improves(unlabelled_rooms, tmp_path):
    fresh = seeded_models(5)
    candidates = [Candidate("lr_1e-3", SelfTrainingConfig(epochs=1, batch_size=3, lr=1e-3))]
    result = tune_without_labels(fresh, unlabelled_rooms, candidates, tmp_path, rounds=3)
    records = [round_records["lr_1e-3"] for round_records in result.rounds]
    # Every round but the last picked a new model that beat the rounds before it; the last did not, or was round 3.
    best_before = None
    for record in records[:-1]:
        assert another_round(best_before, record.selected_epoch, record.selection_score)
        best_before = record.selection_score
    last = records[-1]
    assert len(records) == 3 or not another_round(best_before, last.selected_epoch, last.selection_score)
    for before, after in zip(records, records[1:]):
        # The next round's epoch 0 is the model the last one picked, scored on the same rooms.
        assert after.epochs[0].selection_score == pytest.approx(before.selection_score, abs=1e-9)
    scores = [e.selection_score for record in records for e in record.epochs]
    assert result.best.selection_score == min(scores)
    assert result.best_round == 1 + [r.selection_score for r in records].index(result.best.selection_score)
