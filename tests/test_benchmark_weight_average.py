"""The weight-average benchmark's one model is the uniform mean of the checkpoints it is given."""

import pytest
import torch

from benchmarks.weight_average import average_state_dicts
from mlc.models.horizonnet import CPU_CONFIG, HorizonNet


def test_floating_tensors_are_averaged_and_counters_kept_from_the_last():
    first = {"weight": torch.tensor([1.0, 2.0]), "bn.num_batches_tracked": torch.tensor(3)}
    second = {"weight": torch.tensor([3.0, 6.0]), "bn.num_batches_tracked": torch.tensor(7)}
    averaged = average_state_dicts([first, second])
    assert torch.equal(averaged["weight"], torch.tensor([2.0, 4.0]))
    assert averaged["bn.num_batches_tracked"].item() == 7 and averaged["weight"].dtype == torch.float32


def test_a_model_averaged_with_itself_is_itself_and_loads_back():
    model = HorizonNet(CPU_CONFIG)
    state = model.state_dict()
    averaged = average_state_dicts([state, state, state])
    model.load_state_dict(averaged)
    assert all(torch.allclose(averaged[key].float(), state[key].float()) for key in state)


def test_nothing_to_average_is_a_clear_error():
    with pytest.raises(ValueError, match="at least one"):
        average_state_dicts([])
