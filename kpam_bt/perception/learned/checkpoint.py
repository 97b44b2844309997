"""Checkpoints: a torch file of tensors and plain types, with a JSON model card beside it.

A checkpoint is ``torch.save`` of a dict (CHECKPOINT_FORMAT, kind, head, category, categories,
keypoint_names, network config, input settings, state_dict, calibration, data summary), loaded with
``weights_only=True`` (no pickled code runs). Its card (same name, ``.json``) records how it was
made and the sha256 of the .pt; loading checks both and raises ModelError naming the file.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

import kpam_bt
from kpam_bt.errors import UserInputError, choices
from kpam_bt.perception.data.format import sha256_of

CHECKPOINT_FORMAT = "kpam_bt-model"
CHECKPOINT_VERSION = 1
KINDS = ("segmentation", "keypoints")
HEADS = ("votes", "mankey")
SHIPPED = Path(kpam_bt.__file__).parent / "models"


class ModelError(UserInputError):
    """A checkpoint that is missing, unreadable, of another kind or category, or does not match its card."""


def shipped_model_path(kind: str, category: str | None = None, head: str = "votes") -> Path:
    """models/segmentation.pt, models/keypoints_<category>.pt (votes) or models/mankey_<category>.pt."""
    if kind == "segmentation":
        return SHIPPED / "segmentation.pt"
    if kind != "keypoints" or head not in HEADS or not category:
        raise ModelError(f"no shipped model for kind '{kind}' head '{head}' category {category!r} (kinds {choices(KINDS)}, heads {choices(HEADS)})")
    return SHIPPED / f"{'keypoints' if head == 'votes' else 'mankey'}_{category}.pt"


def card_path(path: Path) -> Path:
    return Path(path).with_suffix(".json")


def save(path: Path, checkpoint: dict[str, Any], card: dict[str, Any]) -> str:
    """Write the checkpoint and then its card (with the .pt's sha256 added), each atomically; returns the sha256."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic(path, lambda temporary: torch.save({"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **checkpoint}, temporary))
    digest = sha256_of(path)
    _atomic(card_path(path), lambda temporary: Path(temporary).write_text(json.dumps({**card, "sha256": digest}, indent=1) + "\n"))
    return digest


def _atomic(path: Path, write) -> None:
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(handle)
    try:
        write(temporary)
        os.chmod(temporary, 0o644)  # mkstemp makes it private; a shipped model is read by every user
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


@dataclass(frozen=True, eq=False)
class LoadedCheckpoint:
    """A checked checkpoint: its path, sha256, contents and card."""

    path: Path
    sha256: str
    contents: dict[str, Any]
    card: dict[str, Any]


def load(path: str | Path, kind: str, category: str | None = None, keypoint_names: tuple[str, ...] | None = None) -> LoadedCheckpoint:
    """Read and check a checkpoint of `kind` (and `category`, with these keypoint names); ModelError names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such checkpoint file (train one with `kpam-bt train {kind}` or `make models`)")
    card_file = card_path(path)
    try:
        card = json.loads(card_file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelError(f"{path}: its model card {card_file} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ModelError(f"{card_file}: not a readable model card ({error})") from None
    digest = sha256_of(path)
    if not isinstance(card, dict) or card.get("sha256") != digest:
        raise ModelError(f"{path}: sha256 {digest[:12]}... does not match its card {card_file} (the file changed or is corrupt)")
    try:
        contents = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as error:  # torch raises many types for foreign bytes
        raise ModelError(f"{path}: not a readable checkpoint ({type(error).__name__}: {str(error).splitlines()[0][:120]})") from None
    if not isinstance(contents, dict) or contents.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(f"{path}: not a '{CHECKPOINT_FORMAT}' checkpoint")
    if contents.get("format_version") != CHECKPOINT_VERSION:
        raise ModelError(f"{path}: format_version {contents.get('format_version')!r}, this code reads {CHECKPOINT_VERSION}")
    if contents.get("kind") != kind:
        raise ModelError(f"{path}: kind '{contents.get('kind')}', expected '{kind}'")
    if category is not None and contents.get("category") != category:
        raise ModelError(f"{path}: category '{contents.get('category')}', expected '{category}'")
    if keypoint_names is not None and tuple(contents.get("keypoint_names", ())) != tuple(keypoint_names):
        raise ModelError(
            f"{path}: keypoint_names {list(contents.get('keypoint_names', ()))} do not match the category's {list(keypoint_names)}"
        )
    return LoadedCheckpoint(path, digest, contents, card)
