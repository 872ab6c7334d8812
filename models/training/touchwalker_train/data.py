"""Loads a `dataset build` output (manifest.json + dataset.safetensors) and splits it by clip.

Python never re-derives features: it slices the tensors by the manifest's layout segments.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from .contract import DATASET_FORMAT, DATASET_FORMAT_VERSION, check_format

# Every VALIDATION_EVERY-th source file of each content, in sorted order, is held out (with its
# mirrored copy), so validation covers every content and no clip leaks into training. A content
# with fewer files gives one, except a content with a single file, which stays in training.
VALIDATION_EVERY = 10


@dataclass
class Dataset:
    manifest: dict
    manifest_sha256: str
    x: np.ndarray  # [N, Dx] float32
    y: np.ndarray  # [N, Dy] float32
    clip: np.ndarray  # [N] int32

    def segment(self, part: str, name: str) -> slice:
        """The slice of segment `name` of x (`part="input"`) or y (`part="output"`)."""
        for s in self.manifest["layout"][part]:
            if s["name"] == name:
                return slice(s["offset"], s["offset"] + s["size"])
        raise KeyError(f"no segment {name!r} in the {part} layout")

    @property
    def joint_count(self) -> int:
        return len(self.manifest["layout"]["joints"])


def load(directory: str | Path) -> Dataset:
    directory = Path(directory)
    manifest_bytes = (directory / "manifest.json").read_bytes()
    manifest = json.loads(manifest_bytes)
    check_format(manifest, DATASET_FORMAT, DATASET_FORMAT_VERSION, f"{directory}/manifest.json (rebuild it with `dataset build`)")
    tensors = load_file(str(directory / manifest["tensors"]["file"]))
    x, y, clip = tensors["x"], tensors["y"], tensors["clip"]
    if list(x.shape) != manifest["tensors"]["x"] or list(y.shape) != manifest["tensors"]["y"]:
        raise ValueError(f"{directory}: tensor shapes do not match the manifest")
    return Dataset(manifest, hashlib.sha256(manifest_bytes).hexdigest(), x, y, clip)


def validation_files(manifest: dict) -> list[str]:
    """Source files held out for validation: every VALIDATION_EVERY-th per content (sorted)."""
    by_content: dict[str, list[str]] = {}
    for c in manifest["clips"]:
        if not c["mirrored"]:
            by_content.setdefault(c["content"], []).append(c["file"])
    held = []
    for content in sorted(by_content):
        files = sorted(set(by_content[content]))
        if len(files) >= VALIDATION_EVERY:
            held += files[VALIDATION_EVERY // 2 :: VALIDATION_EVERY]
        elif len(files) >= 2:  # holding out a content's only file would drop it from training
            held += files[:1]
    return sorted(held)


def split(ds: Dataset) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Sample indices for training and validation, and the held-out files."""
    held = set(validation_files(ds.manifest))
    is_validation_clip = np.array([c["file"] in held for c in ds.manifest["clips"]], dtype=bool)
    if len(ds.manifest["clips"]) < 2:
        is_validation_clip[:] = False
    mask = is_validation_clip[ds.clip]
    return np.flatnonzero(~mask), np.flatnonzero(mask), sorted(held)
