"""Registration of raw folders: validate each one on its own, never fail the scan for one bad folder.

`scan_raw_tree(raw_root)` lists `calibration/<session>`, `human/<demo>` and `robot/<demo>` under the raw
tree (docs/data-format.md) and returns, per folder, either a valid entry (kind, id, path, task, content
hash) or a problem (kind, the folder name as `ascii()`, the reason in words, the file and field). It
never raises because of one folder: unsafe names, symlinked folders, dangling links, links out of the
raw tree, unreadable or non-UTF-8 metadata and the same id used for a human and a robot demo all become
problems that name the folder.

`content_hash` is the raw folders' data version: SHA-256 over the relative path and bytes of every
visible file (hidden names, such as atomic-write temp files, are skipped). It follows a symbolic link
only when its target is inside the raw tree and refuses dangling links and links that leave it.
"""

from __future__ import annotations

import hashlib
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping

from pipeline.errors import DataError
from pipeline.io.names import name_problem

RAW_KINDS = ("calibration", "human", "robot")
MARKER = {"calibration": "session.json", "human": "meta.json", "robot": "meta.json"}  # written last
_CHUNK = 1 << 20


@dataclass(frozen=True)
class RawEntry:
    """A raw folder that passed registration."""

    kind: str  # calibration | human | robot
    id: str  # session or demo id (the folder name)
    path: Path
    task: str | None  # from meta.json; None for calibration sessions
    content_hash: str
    fingerprint: str  # cheap stat fingerprint; the hash is reused while it is unchanged
    calibration: str | None = None  # the session a demo names in meta.json

    @property
    def key(self) -> str:
        return f"{self.kind}/{self.id}"


@dataclass(frozen=True)
class RawProblem:
    """A raw folder that was refused, and why."""

    kind: str
    name: str  # ascii(folder name): safe to print and log whatever the name holds
    reason: str
    file: str | None = None
    field: str | None = None
    pending: bool = False  # the folder may still be being copied in (no marker file yet, or just written)

    @property
    def message(self) -> str:
        where = [f"{self.kind} folder {self.name}"]
        if self.file:
            where.append(f"file={self.file}")
        if self.field:
            where.append(f"field={self.field}")
        return f"{self.reason} [{', '.join(where)}]"


@dataclass(frozen=True)
class RawScan:
    entries: tuple[RawEntry, ...] = ()
    problems: tuple[RawProblem, ...] = ()

    def of_kind(self, kind: str) -> list[RawEntry]:
        return [e for e in self.entries if e.kind == kind]

    def ids(self, kind: str) -> list[str]:
        return [e.id for e in self.entries if e.kind == kind]

    def problem_lines(self) -> list[str]:
        return [p.message for p in self.problems]


# --- Safe file listing and hashing ------------------------------------------------------------------

def _inside(path: Path, root: Path) -> bool:
    try:
        path.relative_to(root)
        return True
    except ValueError:
        return False


def _check_link(path: Path, raw_root: Path, demo: str | None) -> Path:
    """The resolved target of symbolic link `path`, if it exists and lies inside `raw_root`."""
    target = Path(os.path.realpath(path))
    if not target.exists():
        raise DataError(f"dangling symbolic link (to {os.readlink(path)!r})", path=path, demo=demo)
    if not _inside(target, raw_root):
        raise DataError(f"symbolic link points outside the raw tree (to {str(target)!r}); refused", path=path,
                        demo=demo)
    return target


def folder_files(folder: str | Path, raw_root: str | Path | None = None, *, demo: str | None = None) -> list[Path]:
    """Visible files under `folder`, sorted, as paths under `folder` (links are not replaced by targets).

    Hidden names (starting with '.') are skipped. A symbolic link (file or folder) is followed only when
    its target exists and is inside `raw_root` (default: `folder`'s parent's parent, the raw tree);
    otherwise DataError names the link. Link loops are visited once.
    """
    folder = Path(folder)
    root = Path(os.path.realpath(raw_root if raw_root is not None else folder.parent.parent))
    out: list[Path] = []
    seen: set[str] = set()

    def walk(here: Path, real: str) -> None:
        if real in seen:
            return
        seen.add(real)
        try:
            names = sorted(os.listdir(here))
        except OSError as exc:
            raise DataError(f"unreadable folder: {exc.strerror or exc}", path=here, demo=demo) from exc
        for name in names:
            if name.startswith("."):
                continue
            path = here / name
            try:
                st = os.lstat(path)
            except OSError as exc:
                raise DataError(f"unreadable entry: {exc.strerror or exc}", path=path, demo=demo) from exc
            if stat.S_ISLNK(st.st_mode):
                target = _check_link(path, root, demo)
                if target.is_dir():
                    walk(path, str(target))
                elif target.is_file():
                    out.append(path)
                else:
                    raise DataError("symbolic link to something that is not a file or folder", path=path, demo=demo)
            elif stat.S_ISDIR(st.st_mode):
                walk(path, os.path.realpath(path))
            elif stat.S_ISREG(st.st_mode):
                out.append(path)
            else:
                raise DataError("not a regular file (a device, socket or pipe)", path=path, demo=demo)

    walk(folder, os.path.realpath(folder))
    return sorted(out)


def content_hash(folder: str | Path, raw_root: str | Path | None = None, *, files: list[Path] | None = None,
                 demo: str | None = None) -> str:
    """SHA-256 over the relative path and bytes of every visible file in `folder` (first 16 hex digits).

    Same value as the registration hash of a plain folder (no links); links are checked by folder_files.
    """
    folder = Path(folder)
    digest = hashlib.sha256()
    for path in files if files is not None else folder_files(folder, raw_root, demo=demo):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0")
        file_digest = hashlib.sha256()
        try:
            with open(path, "rb") as fh:
                while block := fh.read(_CHUNK):
                    file_digest.update(block)
        except OSError as exc:
            raise DataError(f"unreadable file: {exc.strerror or exc}", path=path, demo=demo) from exc
        digest.update(file_digest.digest())
    return digest.hexdigest()[:16]


def stat_fingerprint(folder: str | Path, raw_root: str | Path | None = None, *, files: list[Path] | None = None,
                     demo: str | None = None) -> str:
    """Cheap fingerprint from (relative path, size, mtime_ns) of every visible file (link targets' stats)."""
    folder = Path(folder)
    digest = hashlib.sha256()
    for path in files if files is not None else folder_files(folder, raw_root, demo=demo):
        try:
            st = path.stat()
        except OSError as exc:
            raise DataError(f"unreadable file: {exc.strerror or exc}", path=path, demo=demo) from exc
        digest.update(f"{path.relative_to(folder).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:16]


def newest_mtime(files: list[Path]) -> float:
    """Latest modification time of any of `files` (0 when empty)."""
    out = 0.0
    for path in files:
        try:
            out = max(out, path.stat().st_mtime)
        except OSError:
            continue
    return out


# --- Scanning ------------------------------------------------------------------------------------

@dataclass
class _Found:
    entries: list[RawEntry] = field(default_factory=list)
    problems: list[RawProblem] = field(default_factory=list)


def _metadata(raw_root: Path, kind: str, name: str) -> tuple[str | None, str | None]:
    """(task, calibration) from the folder's metadata file, fully checked; DataError when it is bad."""
    if kind == "calibration":
        from pipeline.geometry.calibration import read_session

        read_session(raw_root, name)
        return None, None
    from pipeline.io.layout import read_meta

    meta = read_meta(raw_root, kind, name)
    return meta.task, meta.calibration


def _problem(kind: str, name: str, exc: Exception, *, pending: bool = False) -> RawProblem:
    if isinstance(exc, DataError):
        return RawProblem(kind, ascii(name), exc.message, exc.path, exc.field, pending)
    return RawProblem(kind, ascii(name), f"unexpected {type(exc).__name__}: {exc}", None, None, pending)


def scan_folder(raw_root: str | Path, kind: str, name: str, *,
                known: Mapping[str, tuple[str, str] | list[str]] | None = None,
                settle_seconds: float = 0.0, now: float | None = None) -> RawEntry | RawProblem:
    """Validate one raw folder `raw_root/kind/name`: an entry, or the problem that refuses it."""
    raw_root = Path(raw_root)
    try:
        if kind not in RAW_KINDS:
            raise DataError(f"unknown raw kind {kind!r}", field="kind")
        problem = name_problem(name)
        if problem is not None:
            raise DataError(f"folder name fails the name rule: {problem}",
                            field="session" if kind == "calibration" else "demo_id")
        folder = raw_root / kind / name
        if folder.is_symlink():
            raise DataError("the folder is a symbolic link; raw folders must be real folders inside the raw tree "
                            "(copy the data in instead)", path=folder)
        if not folder.is_dir():
            raise DataError("not a folder", path=folder)
        marker = folder / MARKER[kind]
        if not marker.is_file() and not marker.is_symlink():
            return RawProblem(kind, ascii(name), f"incomplete: {MARKER[kind]} is missing (it is written last)",
                              str(marker), None, pending=True)
        demo = None if kind == "calibration" else name
        files = folder_files(folder, raw_root, demo=demo)  # refuses unsafe links before anything is read
        if settle_seconds and (now if now is not None else time.time()) - newest_mtime(files) < settle_seconds:
            return RawProblem(kind, ascii(name), f"written to within the last {settle_seconds:g} s; waiting",
                              str(folder), None, pending=True)
        task, calibration = _metadata(raw_root, kind, name)
        fingerprint = stat_fingerprint(folder, files=files, demo=demo)
        previous = (known or {}).get(f"{kind}/{name}")
        if previous is not None and previous[0] == fingerprint:
            digest = previous[1]
        else:
            digest = content_hash(folder, files=files, demo=demo)
        return RawEntry(kind, name, folder, task, digest, fingerprint, calibration)
    except Exception as exc:  # one folder never stops the scan; the problem names it
        return _problem(kind, name, exc)


def scan_raw_tree(raw_root: str | Path, *, known: Mapping[str, tuple[str, str] | list[str]] | None = None,
                  settle_seconds: float = 0.0) -> RawScan:
    """Every folder under `raw_root/{calibration,human,robot}/`, each validated on its own.

    `known` maps "kind/id" to (fingerprint, content hash) from an earlier scan: an unchanged fingerprint
    reuses the hash. Folders written to within `settle_seconds` are reported as pending problems. A demo
    id used both under human/ and robot/ is refused in both places.
    """
    raw_root = Path(raw_root)
    found = _Found()
    now = time.time()
    for kind in RAW_KINDS:
        base = raw_root / kind
        try:
            if base.is_symlink():
                raise DataError(f"the {kind}/ folder is a symbolic link; refused", path=base)
            if not base.exists():
                continue
            if not base.is_dir():
                raise DataError(f"{kind} is not a folder", path=base)
            names = sorted(os.listdir(base))
        except Exception as exc:
            found.problems.append(_problem(kind, kind, exc))
            continue
        for name in names:
            result = scan_folder(raw_root, kind, name, known=known, settle_seconds=settle_seconds, now=now)
            (found.entries if isinstance(result, RawEntry) else found.problems).append(result)
    human = {e.id for e in found.entries if e.kind == "human"}
    robot = {e.id for e in found.entries if e.kind == "robot"}
    clash = human & robot
    entries = []
    for entry in found.entries:
        if entry.kind in ("human", "robot") and entry.id in clash:
            other = "robot" if entry.kind == "human" else "human"
            found.problems.append(RawProblem(
                entry.kind, ascii(entry.id), f"demo id is also used by a {other} demo ({other}/{entry.id}); demo ids "
                f"must be unique across embodiments, so both are refused", str(entry.path / "meta.json"),
                "demo_id"))
        else:
            entries.append(entry)
    return RawScan(tuple(entries), tuple(found.problems))


def iter_problem_messages(scan: RawScan, *, include_pending: bool = False) -> Iterator[str]:
    """Log lines for the problems of a scan (pending folders left out unless asked for)."""
    for p in scan.problems:
        if include_pending or not p.pending:
            yield p.message
