"""A SHA-256 manifest written with every checkpoint, checked before its pickled state is loaded.

RLlib's checkpoint state is pickled: restoring it runs code. ``wmrmoe train`` and the Tune trials
write ``wmrmoe_manifest.json`` into each checkpoint directory they save (every file's size and
SHA-256); ``--resume`` and a trial's restore call :func:`verify_manifest` first and refuse a
checkpoint whose files differ from it, lack it, or hold files it does not list. This detects a
checkpoint changed after it was written (by mistake, or by someone with write access to it but not
to the code); it does not make a checkpoint from an untrusted source safe (whoever wrote it can
write a matching manifest), which stays the rule: restore only checkpoints you or your team wrote.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

MANIFEST = "wmrmoe_manifest.json"
FORMAT = "wmrmoe_manifest/1"


class ManifestError(ValueError):
    """A checkpoint directory does not match its manifest (the message names the file and the fix)."""


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(directory: Path) -> list[str]:
    out = []
    for root, _, names in os.walk(directory):
        for name in names:
            rel = (Path(root) / name).relative_to(directory).as_posix()
            if rel != MANIFEST:
                out.append(rel)
    return sorted(out)


def write_manifest(directory: str | os.PathLike[str]) -> Path:
    """Write ``directory/wmrmoe_manifest.json`` listing every file below it (size, SHA-256)."""
    root = Path(directory)
    files = {
        rel: {"bytes": (root / rel).stat().st_size, "sha256": _digest(root / rel)} for rel in _files(root)
    }
    path = root / MANIFEST
    tmp = root / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps({"format": FORMAT, "files": files}, indent=1) + "\n")
    tmp.replace(path)
    return path


def verify_manifest(directory: str | os.PathLike[str]) -> None:
    """Raise :class:`ManifestError` unless every file below ``directory`` is in its manifest with the
    same size and SHA-256, and every listed file is there."""
    root = Path(directory)
    path = root / MANIFEST
    if not path.is_file():
        raise ManifestError(
            f"{root} has no {MANIFEST}: it was not written by this version of `wmrmoe train` (or was "
            "altered), so its pickled state is not restored. Restore it only if you trust its source: "
            "pass --trust-checkpoint."
        )
    try:
        listed = json.loads(path.read_text())
        if listed.get("format") != FORMAT:
            raise ValueError(f"format {listed.get('format')!r}")
        files = listed["files"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ManifestError(
            f"{path} is not a readable manifest ({exc}); the checkpoint is refused."
        ) from None
    present = set(_files(root))
    for rel in sorted(present - set(files)):
        raise ManifestError(
            f"{root / rel} is not in the checkpoint's manifest (a file added after the checkpoint was "
            "written); the checkpoint is refused. Remove the file or restore an intact checkpoint."
        )
    for rel, entry in files.items():
        f = root / rel
        if rel not in present:
            raise ManifestError(
                f"{f} is listed in the checkpoint's manifest but missing; the checkpoint is refused."
            )
        if f.stat().st_size != entry["bytes"] or _digest(f) != entry["sha256"]:
            raise ManifestError(
                f"{f} differs from the checkpoint's manifest (SHA-256 mismatch: changed after it was "
                "written); the checkpoint is refused. Restore an intact checkpoint, or pass "
                "--trust-checkpoint if you changed it yourself."
            )
