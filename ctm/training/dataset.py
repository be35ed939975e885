"""The gate's training data: one ``.npz`` of labelled tool calls, and its held-out split by scene.

Arrays (N examples; the labels come from running each call in a forked copy of the simulation):

    rgbd      (N, 4, S, S)     uint8: RGB 0–255, depth 0–255 over 0–4 m (``sensors.pack_rgbd``);
                               float16 in [0, 1] is also accepted
    proprio   (N, proprio_dim) float32
    tactile   (N, tactile_dim) float32
    audio     (N, audio_samples) float32 in [-1, 1], optional: absent means silence
    call      (N, call_dim)    float32, the gated tool call (tool one-hot + robot-frame arguments)
    label     (N,)             int64 in 0..3, the outcome index in ``OUTCOMES`` (success, infeasible, unsafe, fail)
    scene_id  (N,)             int64, the scene the example was drawn in; splits never share a scene

Optional, for analysis (the generator writes them; training ignores them): ``tool`` (N,) the index of the call's
tool in ``GATED_TOOLS``, ``reason`` (N,) the index of its outcome's reason in ``Reason``. Several files can be read
as one (:func:`load_many`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import OUTCOMES, CTMConfig
from ..exceptions import DatasetError
from ..sensors import GateInputs, rgbd_to_float

REQUIRED = ("rgbd", "proprio", "tactile", "call", "label", "scene_id")
EXTRAS = ("tool", "reason")


@dataclass
class GateDataset:
    """All arrays in memory (10k examples of 4×64×64 uint8 are 160 MB)."""

    rgbd: np.ndarray
    proprio: np.ndarray
    tactile: np.ndarray
    call: np.ndarray
    label: np.ndarray
    scene_id: np.ndarray
    audio: np.ndarray | None = None
    sha256: str = ""
    extras: dict[str, np.ndarray] = field(default_factory=dict)   # the optional analysis arrays (tool, reason)

    def __len__(self) -> int:
        return int(self.label.shape[0])

    @classmethod
    def load(cls, path: str | Path, config: CTMConfig) -> GateDataset:
        """Read and validate a dataset file against the config's input shapes."""
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"dataset {path} not found")
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except Exception as exc:
            raise DatasetError(f"dataset {path} is not a readable .npz ({exc})") from exc
        missing = [k for k in REQUIRED if k not in arrays]
        if missing:
            raise DatasetError(f"dataset {path} lacks arrays {missing}")
        extras = {k: v for k, v in arrays.items() if k in EXTRAS and len(v) == len(arrays["label"])}
        ds = cls(**{k: arrays[k] for k in REQUIRED}, audio=arrays.get("audio"), sha256=digest, extras=extras)
        ds.check(config)
        return ds

    def check(self, config: CTMConfig) -> None:
        """Raise ``DatasetError`` on the first array whose shape, type or values do not fit."""
        n, s = len(self), config.image_size
        shapes = {
            "rgbd": (n, config.image_channels, s, s), "proprio": (n, config.proprio_dim),
            "tactile": (n, config.tactile_dim), "call": (n, config.call_dim), "scene_id": (n,),
        }
        if self.audio is not None:
            shapes["audio"] = (n, config.audio_samples)
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise DatasetError(f"dataset array {name} has shape {getattr(self, name).shape}, expected {shape}")
        if self.rgbd.dtype not in (np.uint8, np.float16):
            raise DatasetError(f"rgbd must be uint8 (0–255) or float16 (0–1), got {self.rgbd.dtype}")
        if not np.issubdtype(self.label.dtype, np.integer) or self.label.ndim != 1:
            raise DatasetError(f"label must be a 1-D integer array, got {self.label.dtype} {self.label.shape}")
        if n and (self.label.min() < 0 or self.label.max() >= len(OUTCOMES)):
            raise DatasetError(f"labels must lie in 0..{len(OUTCOMES) - 1} ({', '.join(OUTCOMES)})")
        for name in ("proprio", "tactile", "call") + (("audio",) if self.audio is not None else ()):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DatasetError(f"dataset array {name} holds NaN or inf")

    def subset(self, index: np.ndarray) -> GateDataset:
        return GateDataset(rgbd=self.rgbd[index], proprio=self.proprio[index], tactile=self.tactile[index],
                           call=self.call[index], label=self.label[index], scene_id=self.scene_id[index],
                           audio=None if self.audio is None else self.audio[index], sha256=self.sha256,
                           extras={k: v[index] for k, v in self.extras.items()})

    @classmethod
    def load_many(cls, paths: list[Path], config: CTMConfig) -> GateDataset:
        """Several dataset files (parts of one generation, e.g. ``--first-scene`` ranges) as one; their scenes must
        not overlap. The SHA-256 is that of the parts' digests in order."""
        parts = [cls.load(p, config) for p in paths]
        if len(parts) == 1:
            return parts[0]
        seen: set[int] = set()
        for path, part in zip(paths, parts, strict=True):
            scenes = set(np.unique(part.scene_id).tolist())
            if scenes & seen:
                raise DatasetError(f"dataset {path} repeats scenes of an earlier part")
            seen |= scenes
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        audio = None if any(p.audio is None for p in parts) else cat("audio")
        keys = set.intersection(*(set(p.extras) for p in parts))
        digest = hashlib.sha256("".join(p.sha256 for p in parts).encode()).hexdigest()
        return cls(rgbd=cat("rgbd"), proprio=cat("proprio"), tactile=cat("tactile"), call=cat("call"),
                   label=cat("label"), scene_id=cat("scene_id"), audio=audio, sha256=digest,
                   extras={k: np.concatenate([p.extras[k] for p in parts]) for k in keys})

    def inputs(self, index: np.ndarray | slice) -> GateInputs:
        """A batch of model inputs (float32 tensors)."""
        return GateInputs(
            rgbd=rgbd_to_float(self.rgbd[index]),
            proprio=torch.as_tensor(self.proprio[index], dtype=torch.float32),
            tactile=torch.as_tensor(self.tactile[index], dtype=torch.float32),
            call=torch.as_tensor(self.call[index], dtype=torch.float32),
            audio=None if self.audio is None else torch.as_tensor(self.audio[index], dtype=torch.float32),
        )

    def labels(self, index: np.ndarray | slice) -> torch.Tensor:
        return torch.as_tensor(self.label[index], dtype=torch.int64)

    def class_counts(self) -> dict[str, int]:
        counts = np.bincount(self.label, minlength=len(OUTCOMES))
        return {name: int(c) for name, c in zip(OUTCOMES, counts, strict=True)}


def write_dataset(
    path: str | Path,
    *,
    rgbd: np.ndarray,
    proprio: np.ndarray,
    tactile: np.ndarray,
    call: np.ndarray,
    label: np.ndarray,
    scene_id: np.ndarray,
    audio: np.ndarray | None = None,
    config: CTMConfig | None = None,
    compress: bool = True,
    extra: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write a dataset file in the layout above (validated against ``config`` when given)."""
    arrays = {"rgbd": np.asarray(rgbd), "proprio": np.asarray(proprio, np.float32),
              "tactile": np.asarray(tactile, np.float32), "call": np.asarray(call, np.float32),
              "label": np.asarray(label, np.int64), "scene_id": np.asarray(scene_id, np.int64)}
    if audio is not None:
        arrays["audio"] = np.asarray(audio, np.float32)
    for name, value in (extra or {}).items():
        if name in arrays or len(value) != len(arrays["label"]):
            raise DatasetError(f"extra array {name!r} clashes with a required one or has the wrong length")
        arrays[name] = np.asarray(value)
    if config is not None:
        GateDataset(**{k: arrays[k] for k in REQUIRED}, audio=arrays.get("audio")).check(config)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    (np.savez_compressed if compress else np.savez)(path, **arrays)
    return path


def split_by_scene(scene_id: np.ndarray, test_fraction: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, test indices): a seeded random ``test_fraction`` of the *scenes* is held out whole, so no
    scene (layout, objects, robot pose) is seen in both. At least one scene goes to each side when there are two."""
    scenes = np.unique(scene_id)
    rng = np.random.default_rng(seed)
    shuffled = rng.permutation(scenes)
    n_test = int(round(test_fraction * len(scenes)))
    if len(scenes) >= 2:
        n_test = min(max(n_test, 1), len(scenes) - 1)
    test_scenes = np.sort(shuffled[:n_test])
    is_test = np.isin(scene_id, test_scenes)
    return np.flatnonzero(~is_test), np.flatnonzero(is_test)
