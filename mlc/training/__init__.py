"""Training: supervised pre-training and 360-MLC self-training with label-free model selection."""


def plain_data(value: object) -> object:
    """Tuples to lists, recursively, so that checkpoint metadata stays plain data."""
    if isinstance(value, dict):
        return {k: plain_data(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_data(v) for v in value]
    return value
