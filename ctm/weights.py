"""The weights file: the state_dict, the config it was built for, and a SHA-256 of the weights, in one ``.pt``.

Layout (a dict saved with ``torch.save``, read back with ``weights_only=True``):

    {"format": "ctm-mcp-weights/1", "config": {…CTMConfig…}, "sha256": "…", "state_dict": {…}, "metadata": {…}}

The digest covers every tensor (sorted by name: name, dtype, shape, bytes), so a truncated or altered file is refused
even when it still unpickles. ``load_weights`` refuses, with a message saying what to do, a missing file, a corrupted
one, and one whose model fields differ from the requested config (runtime fields may differ, see ``config.py``).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError

from .calibration import check_knots, identity_knots
from .config import CTMConfig
from .exceptions import WeightsError
from .model import ContinuousThoughtMachine

FORMAT = "ctm-mcp-weights/1"


def weights_digest(state_dict: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the tensors in name order (name, dtype, shape and raw bytes of each)."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def save_weights(model: ContinuousThoughtMachine, path: str | Path, metadata: Mapping[str, Any] | None = None) -> str:
    """Write the model's weights, config and digest; returns the digest. ``metadata`` must be plain JSON-like data
    (training settings, losses, the held-out scene ids). Written to a temporary file and renamed, so a crash never
    leaves half a file under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state_dict = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    digest = weights_digest(state_dict)
    payload = {"format": FORMAT, "config": model.config.model_dump(mode="json"), "sha256": digest,
               "state_dict": state_dict, "metadata": dict(metadata or {})}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return digest


def read_weights_file(path: str | Path) -> dict[str, Any]:
    """The verified payload of a weights file (format, digest and config checked), or ``WeightsError``."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"CTM weights file {path} not found; train one first (ctm-mcp-train) or give the right "
                           "path")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged archive
        raise WeightsError(f"CTM weights file {path} is corrupted or not a weights file ({exc.__class__.__name__}: "
                           f"{exc}); retrain or restore it") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise WeightsError(f"{path} is not a {FORMAT} weights file")
    for key in ("config", "sha256", "state_dict"):
        if key not in payload:
            raise WeightsError(f"CTM weights file {path} lacks its {key!r} entry; it is corrupted")
    digest = weights_digest(payload["state_dict"])
    if digest != payload["sha256"]:
        raise WeightsError(f"CTM weights file {path} is corrupted: its weights hash to {digest[:16]}…, the file "
                           f"records {str(payload['sha256'])[:16]}…; retrain or restore it")
    try:
        payload["config"] = CTMConfig.model_validate(payload["config"])
    except ValidationError as exc:
        raise WeightsError(f"CTM weights file {path} holds a config this version cannot read: {exc}") from exc
    return payload


def load_weights(path: str | Path, config: CTMConfig | None = None) -> ContinuousThoughtMachine:
    """A model with the file's weights. With ``config``, the file must have been trained for it (model fields equal;
    the model then runs with the requested runtime fields); without, the file's own config is used. Either way the
    file's own config is kept as ``model.trained_config`` (its γ was chosen on the file's validation split, and the
    server takes it as its default)."""
    payload = read_weights_file(path)
    trained: CTMConfig = payload["config"]
    if config is not None:
        differing = trained.model_fields_differing(config)
        if differing:
            detail = ", ".join(f"{k}: file {a!r} vs requested {b!r}" for k, (a, b) in sorted(differing.items()))
            raise WeightsError(f"CTM weights file {path} was trained for another configuration ({detail}); retrain "
                               "with the requested config or request the file's")
    model = ContinuousThoughtMachine(config or trained)
    state_dict = dict(payload["state_dict"])
    # A file written before the output temperature existed was never calibrated: T = 1 is what it meant.
    state_dict.setdefault("output_temperature", torch.ones(()))
    # ... and one written before the map of P(success) existed holds none: the identity.
    knots = state_dict.setdefault("success_knots", identity_knots())
    try:
        check_knots(knots)
    except ValueError as exc:
        raise WeightsError(f"CTM weights file {path} holds an invalid map of P(success): {exc}") from exc
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise WeightsError(f"CTM weights file {path} does not fit the model built from its config: {exc}") from exc
    model.trained_config = trained
    return model.eval()


def weights_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata and digest recorded in a (verified) weights file."""
    payload = read_weights_file(path)
    return {"sha256": payload["sha256"], "config": payload["config"], **payload.get("metadata", {})}
