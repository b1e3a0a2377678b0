"""Checkpoints: the official HorizonNet format, read safely, plus our metadata.

A checkpoint is a dict ``{"args", "kwargs": {"backbone", "use_rnn"}, "state_dict"}`` as the
official releases are, and ours add ``"mlc"``: the architecture (:class:`HorizonNetConfig`),
and metadata (training data, configuration, parent checkpoint hash, epoch, scores). Only
tensors and plain data are ever unpickled (``torch.load(weights_only=True)``): a file that
needs code to load is refused. The architecture is read from the tensor shapes, because one
released checkpoint is a resnet34 whose ``kwargs`` say resnet50.
"""

from __future__ import annotations

import hashlib
import io
import logging
import pickle
import re
from pathlib import Path

import torch

from mlc.atomic import write_bytes_atomic
from mlc.models.horizonnet import HorizonNet, HorizonNetConfig

log = logging.getLogger(__name__)
ENCODER = "feature_extractor.encoder."


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the reason."""


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def infer_config(state_dict: dict, input_height: int = 512) -> HorizonNetConfig:
    """The architecture that a state dict's key names and tensor shapes describe."""
    try:
        base_channels = int(state_dict[f"{ENCODER}conv1.1.weight"].shape[0])
    except KeyError as error:
        raise CheckpointError(f"not a HorizonNet state dict: no {ENCODER}conv1.1.weight") from error
    if f"{ENCODER}layer1.0.conv3.weight" in state_dict:
        backbone = "resnet50"
    else:
        blocks = {key.split(".")[3] for key in state_dict if key.startswith(f"{ENCODER}layer3.")}
        backbone = "resnet34" if len(blocks) >= 6 else "resnet18"
    use_rnn = "bi_rnn.weight_hh_l0" in state_dict
    rnn_hidden = int(state_dict["bi_rnn.weight_hh_l0"].shape[1] if use_rnn else state_dict["linear.0.weight"].shape[0])
    return HorizonNetConfig(
        backbone=backbone,
        use_rnn=use_rnn,
        base_channels=base_channels,
        rnn_hidden=rnn_hidden,
        input_height=input_height,
    )


def read_checkpoint(path: Path) -> dict:
    """Unpickle a checkpoint with ``weights_only=True``; refuse anything else with a clear error."""
    path = Path(path)
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as error:
        raise CheckpointError(f"{path}: no such checkpoint") from error
    except pickle.UnpicklingError as error:
        # The weights-only unpickler names the Python object a file wants to build ("GLOBAL
        # module.name"); anything else it rejects is a file that is not a checkpoint at all.
        wanted = re.search(r"GLOBAL ([\w.]+)", str(error))
        if wanted:
            raise CheckpointError(
                f"{path}: refused: it needs pickled code to load ({wanted.group(1)}); only tensors and plain data are"
                " accepted"
            ) from error
        raise CheckpointError(f"{path}: unreadable checkpoint: not a PyTorch checkpoint, or corrupt") from error
    except Exception as error:  # a truncated or foreign file raises zip, EOF or runtime errors
        raise CheckpointError(f"{path}: unreadable checkpoint: {error}") from error
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), dict):
        raise CheckpointError(f"{path}: not a HorizonNet checkpoint (expected a dict with a 'state_dict')")
    return checkpoint


def load_horizonnet(path: Path) -> HorizonNet:
    """Load an official or our own HorizonNet checkpoint, in eval mode.

    The architecture comes from the tensor shapes (and the input size from our metadata, 512 x
    1024 for official files); the weights load with ``strict=True``. Our metadata is kept as
    ``model.metadata``.
    """
    checkpoint = read_checkpoint(path)
    state_dict = checkpoint["state_dict"]
    ours = checkpoint.get("mlc", {})
    config = infer_config(state_dict, int(ours.get("config", {}).get("input_height", 512)))
    claimed = checkpoint.get("kwargs", {}).get("backbone")
    if claimed and claimed != config.backbone:
        log.warning(
            "%s: kwargs say backbone %s but the weights are a %s; loading as %s",
            path,
            claimed,
            config.backbone,
            config.backbone,
        )
    model = HorizonNet(config)
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"{path}: weights do not fit a {config.backbone} HorizonNet: {str(error).splitlines()[0]}"
        ) from error
    model.metadata = ours.get("metadata", {})
    return model.eval()


def save_checkpoint(model: HorizonNet, path: Path, metadata: dict | None = None, half: bool = False) -> None:
    """Write ``model`` in the official format plus our ``"mlc"`` section, atomically.

    ``half`` stores floating-point tensors as float16 (the shipped checkpoint), loaded back
    as float32. Metadata must be plain data (str, numbers, lists, dicts).
    """
    state_dict = {
        k: (v.half() if half and v.is_floating_point() else v).detach().clone() for k, v in model.state_dict().items()
    }
    checkpoint = {
        "args": {},
        "kwargs": {"backbone": model.config.backbone, "use_rnn": model.config.use_rnn},
        "state_dict": state_dict,
        "mlc": {"config": model.config.to_dict(), "metadata": metadata or {}},
    }
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    write_bytes_atomic(Path(path), buffer.getvalue())


SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "assets" / "horizonnet_cpu_source.pth"


def resolve_checkpoint(spec: str | Path | None) -> Path:
    """The checkpoint file a ``--checkpoint`` value names: a path, or None for the shipped one."""
    if spec is None:
        if not SHIPPED_CHECKPOINT.is_file():
            raise CheckpointError(
                f"the shipped checkpoint is missing at {SHIPPED_CHECKPOINT}; pass --checkpoint or rebuild it (see"
                " docs/experiments/models.md)"
            )
        return SHIPPED_CHECKPOINT
    if str(spec).startswith("models:/"):
        raise CheckpointError(f"{spec}: model-registry URIs are resolved by the pipeline (flows/), not by the library")
    path = Path(spec)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    return path
