"""Reading a checkpoint file into a network, with one-line errors naming the file; shared by every backend.

The segmenters and descriptors load strictly (:func:`load_state_dict_file`, :func:`load_checked`, errors as
:class:`popesfm.models.weights.MissingWeightsError`); the matchers' networks need every learned parameter
but may lack derived buffers (:func:`torch_load`, :func:`load_parameters`).
"""

from __future__ import annotations

from typing import Any

from . import weights as _weights


def load_state_dict_file(path, model_name: str) -> dict:
    """Read a checkpoint file as a flat state dict (unwrapping ``{"model": ...}`` / ``{"state_dict": ...}``)."""
    import torch

    try:
        sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise _weights.MissingWeightsError(
            f"{model_name}: cannot read weight file {path} ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})"
        ) from None
    if isinstance(sd, dict):
        for k in ("model", "state_dict"):
            if k in sd and isinstance(sd[k], dict):
                sd = sd[k]
    if not isinstance(sd, dict):
        raise _weights.MissingWeightsError(f"{model_name}: weight file {path} does not hold a state dict")
    return sd


def load_checked(model: Any, sd: dict, model_name: str, path) -> None:
    """``load_state_dict(strict=True)`` with a one-line error naming the file when it does not fit."""
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    badshape = [k for k in own if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or badshape:
        ex = (missing or unexpected or badshape)[0]
        raise _weights.MissingWeightsError(
            f"{model_name}: weight file {path} does not fit the architecture ({len(missing)} missing, "
            f"{len(unexpected)} unexpected, {len(badshape)} mis-shaped keys, e.g. {ex!r})"
        )
    model.load_state_dict(sd, strict=True)


def torch_load(path) -> dict:
    """The object stored in a checkpoint file (tensors only: ``weights_only``), on the CPU."""
    import torch

    return torch.load(str(path), map_location="cpu", weights_only=True)


def load_parameters(module: Any, state_dict: dict, what: str, path) -> None:
    """Load ``state_dict``; every learned parameter must be present (derived buffers may be missing)."""
    result = module.load_state_dict(state_dict, strict=False)
    params = dict(module.named_parameters())
    missing = [k for k in result.missing_keys if k in params]
    if missing or result.unexpected_keys:
        raise RuntimeError(
            f"{what}: weight file {path} does not fit the architecture "
            f"(missing {len(missing)} parameters, e.g. {missing[:2]}; unexpected {result.unexpected_keys[:2]})"
        )
    module.eval()
