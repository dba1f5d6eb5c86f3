"""Weights that ship inside the package, with a SHA-256 manifest checked on load.

``unveiler/assets/weights/manifest.json`` lists every shipped file with its size, SHA-256 and
the metadata stored in it (configuration, training command, data, seed). Loading a shipped
file (:func:`unveiler.nn.checkpoints.verified`, called by every load for inference) recomputes
the hash first, so a truncated or altered file is refused with a message that names it.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from unveiler.core.records import write_text_atomic
from unveiler.nn.checkpoints import MANIFEST, CheckpointError, read_metadata, sha256

SIZE_LIMIT = 25_000_000
"""Bytes all shipped weights may take together."""


def weights_folder() -> Path:
    return Path(str(resources.files("unveiler.assets") / "weights"))


def ship(paths: Sequence[Path], dest: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Copy checkpoints into ``dest`` (default: the package's weights folder) and rewrite the manifest."""
    folder = Path(dest) if dest is not None else weights_folder()
    folder.mkdir(parents=True, exist_ok=True)
    manifest_path = folder / MANIFEST
    manifest: dict[str, Any] = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"schema": 1, "files": {}}
    for path in paths:
        metadata = read_metadata(path)
        target = folder / path.name
        shutil.copyfile(path, target)
        manifest["files"][path.name] = {"bytes": target.stat().st_size, "sha256": sha256(target), "metadata": metadata}
    total = sum(entry["bytes"] for entry in manifest["files"].values())
    if total > SIZE_LIMIT:
        raise CheckpointError(f"shipped weights would take {total / 1e6:.1f} MB, over the {SIZE_LIMIT / 1e6:.0f} MB limit")
    write_text_atomic(manifest_path, json.dumps(manifest, indent=1))
    return manifest
