"""Content hashes of raw input folders: the data versions of the raw source assets."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_CHUNK = 1 << 20


def _visible_files(folder: Path) -> list[Path]:
    """Files under `folder`, sorted, skipping hidden names (atomic-write temp files start with '.')."""
    out = []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        out.extend(Path(dirpath) / f for f in filenames if not f.startswith("."))
    return sorted(out)


def stat_fingerprint(folder: str | Path) -> str:
    """Cheap fingerprint from (relative path, size, mtime_ns) of every file; changes whenever a file does."""
    folder = Path(folder)
    digest = hashlib.sha256()
    for path in _visible_files(folder):
        st = path.stat()
        digest.update(f"{path.relative_to(folder).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:16]


def content_hash(folder: str | Path) -> str:
    """SHA-256 over the relative path and bytes of every file in `folder` (first 16 hex digits)."""
    folder = Path(folder)
    digest = hashlib.sha256()
    for path in _visible_files(folder):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0")
        file_digest = hashlib.sha256()
        with open(path, "rb") as fh:
            while block := fh.read(_CHUNK):
                file_digest.update(block)
        digest.update(file_digest.digest())
    return digest.hexdigest()[:16]


def newest_mtime(folder: str | Path) -> float:
    """Latest modification time of any file in `folder` (0 when empty)."""
    return max((p.stat().st_mtime for p in _visible_files(Path(folder))), default=0.0)
