"""Registration of raw folders: validate each one on its own, never fail the scan for one bad folder.

`scan_raw_tree(raw_root)` lists `calibration/<session>`, `human/<demo>` and `robot/<demo>` under the raw
tree (docs/data-format.md) and returns, per folder, either a valid entry (kind, id, path, task, content
hash) or a problem (kind, the folder name as `ascii()`, the reason in words, the demo, the file and the field,
written by pipeline.errors.refusal like every other refusal). It never raises because of one folder: unsafe names,
symlinked folders, dangling links, links out of the raw tree, unreadable or non-UTF-8 metadata, an unknown task,
a calibration session without a folder (or one that is itself refused), a camera without its files and the same
id used for a human and a robot demo all become problems that name the folder.

`scan_demos(raw_root, [(kind, id), ...])` registers a few demo folders under the same rules (the fan-in asks it
whether a demo it is about to train on is still registered).

`content_hash` is the raw folders' data version: SHA-256 over the relative path and bytes of every
visible file (hidden names, such as atomic-write temp files, are skipped). It follows a symbolic link
only when its target is inside the raw tree and refuses dangling links and links that leave it.
"""

from __future__ import annotations

import hashlib
import os
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from pipeline.errors import DataError, refusal
from pipeline.io.layout import DemoMeta, read_meta
from pipeline.io.names import name_problem
from pipeline.io.session import read_session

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
    demo: str | None = None  # the demo id, when the folder is a demo whose name passes the name rule

    @property
    def message(self) -> str:
        return refusal(self.reason, demo=self.demo, file=self.file, field=self.field,
                       lead=(f"{self.kind} folder {self.name}",))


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

def _has_video(camera: Path) -> bool:
    return (camera / "video.mp4").is_file() or (camera / "frames").is_dir()


def _check_demo_files(raw_root: Path, kind: str, meta: DemoMeta) -> None:
    """The files a demo's meta.json promises: its calibration session's folder, a keypoint file per camera (human),
    episode.parquet (robot), and a video per camera when any camera has one (a demo has video in every camera
    or in none)."""
    folder = raw_root / kind / meta.demo_id
    meta_path = folder / "meta.json"
    session = raw_root / "calibration" / meta.calibration
    if not session.is_dir():
        known = sorted(p.name for p in (raw_root / "calibration").iterdir()) if (raw_root / "calibration").is_dir() \
            else []
        raise DataError(f"unknown calibration session {meta.calibration!r}: there is no folder calibration/"
                        f"{meta.calibration}/ (sessions: {', '.join(map(ascii, known)) or 'none'})",
                        path=meta_path, demo=meta.demo_id, field="calibration")
    if kind == "robot" and not (folder / "episode.parquet").is_file():
        raise DataError("episode.parquet is missing", path=folder / "episode.parquet", demo=meta.demo_id,
                        field="episode")
    if kind == "human":
        for cam in meta.cameras:
            if not (folder / cam).is_dir():
                raise DataError(f"camera {cam!r} listed in meta.json has no folder", path=folder / cam,
                                demo=meta.demo_id, field="cameras")
            if not any((folder / cam / name).is_file() for name in ("keypoints.jsonl", "keypoints.parquet")):
                raise DataError(f"camera {cam!r} has neither keypoints.jsonl nor keypoints.parquet",
                                path=folder / cam / "keypoints.jsonl", demo=meta.demo_id, field="cameras")
    with_video = [cam for cam in meta.cameras if _has_video(folder / cam)]
    for cam in meta.cameras:
        if with_video and cam not in with_video:
            raise DataError(f"camera {cam!r} has no video.mp4 or frames/ while {', '.join(with_video)} "
                            f"{'has' if len(with_video) == 1 else 'have'} one: a demo has video in every camera or "
                            f"in none", path=folder / cam / "video.mp4", demo=meta.demo_id, field="cameras")


def _metadata(raw_root: Path, kind: str, name: str) -> tuple[str | None, str | None]:
    """(task, calibration) from the folder's metadata file, fully checked; DataError when it is bad."""
    if kind == "calibration":
        read_session(raw_root, name)
        return None, None
    meta = read_meta(raw_root, kind, name)  # refuses an unknown task, like every other meta.json field
    _check_demo_files(raw_root, kind, meta)
    return meta.task, meta.calibration


def _problem(kind: str, name: str, exc: Exception, *, pending: bool = False) -> RawProblem:
    demo = name if kind in ("human", "robot") and name_problem(name) is None else None
    if isinstance(exc, DataError):
        return RawProblem(kind, ascii(name), exc.message, exc.path, exc.field, pending, demo)
    return RawProblem(kind, ascii(name), f"unexpected {type(exc).__name__}: {exc}", None, None, pending, demo)


def scan_folder(raw_root: str | Path, kind: str, name: str, *,
                known: Mapping[str, tuple[str, str] | list[str]] | None = None,
                settle_seconds: float = 0.0, now: float | None = None) -> RawEntry | RawProblem:
    """Validate one raw folder `raw_root/kind/name` on its own: an entry, or the problem that refuses it (the
    rules across folders, an id clash and a refused session, are applied by scan_raw_tree and scan_demos)."""
    raw_root = Path(raw_root)
    demo = name if kind in ("human", "robot") and name_problem(name) is None else None
    try:
        if kind not in RAW_KINDS:
            raise DataError(f"unknown raw kind {kind!r}", field="kind")
        problem = name_problem(name)
        if problem is not None:
            raise DataError(f"folder name fails the name rule: {problem}",
                            path=f"{raw_root / kind}/{ascii(name)[1:-1]}",  # escaped: the name is not printable
                            field="session" if kind == "calibration" else "demo_id")
        folder = raw_root / kind / name
        if folder.is_symlink():
            raise DataError("the folder is a symbolic link; raw folders must be real folders inside the raw tree "
                            "(copy the data in instead)", path=folder, demo=demo)
        if not folder.is_dir():
            raise DataError("not a folder", path=folder, demo=demo)
        marker = folder / MARKER[kind]
        if not marker.is_file() and not marker.is_symlink():
            return RawProblem(kind, ascii(name), f"incomplete: {MARKER[kind]} is missing (it is written last)",
                              str(marker), None, pending=True, demo=demo)
        files = folder_files(folder, raw_root, demo=demo)  # refuses unsafe links before anything is read
        if settle_seconds and (now if now is not None else time.time()) - newest_mtime(files) < settle_seconds:
            return RawProblem(kind, ascii(name), f"written to within the last {settle_seconds:g} s; waiting",
                              str(folder), None, pending=True, demo=demo)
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


Result = RawEntry | RawProblem


def _across_folders(results: dict[tuple[str, str], Result]) -> dict[tuple[str, str], Result]:
    """The rules across folders, on per-folder results keyed (kind, name): a demo id used under both human/ and
    robot/ refuses both folders; a demo whose calibration session is refused is refused too (pending while the
    session is). `results` must hold the other embodiment's folder of each demo and each demo's session."""
    out = dict(results)
    for (kind, name), result in results.items():
        if kind not in ("human", "robot") or not isinstance(result, RawEntry):
            continue
        other = "robot" if kind == "human" else "human"
        meta = str(result.path / "meta.json")
        if isinstance(results.get((other, name)), RawEntry):
            out[(kind, name)] = RawProblem(
                kind, ascii(name), f"demo id is also used by a {other} demo ({other}/{name}); demo ids must be unique "
                f"across embodiments, so both are refused", meta, "demo_id", demo=name)
            continue
        session = results.get(("calibration", result.calibration))
        if isinstance(session, RawProblem):
            out[(kind, name)] = RawProblem(
                kind, ascii(name), f"calibration session {result.calibration!r} is refused: {session.message}", meta,
                "calibration", pending=session.pending, demo=name)
    return out


def scan_raw_tree(raw_root: str | Path, *, known: Mapping[str, tuple[str, str] | list[str]] | None = None,
                  settle_seconds: float = 0.0) -> RawScan:
    """Every folder under `raw_root/{calibration,human,robot}/`, each validated on its own.

    `known` maps "kind/id" to (fingerprint, content hash) from an earlier scan: an unchanged fingerprint
    reuses the hash. Folders written to within `settle_seconds` are reported as pending problems. A demo
    id used both under human/ and robot/ is refused in both places.
    """
    raw_root = Path(raw_root)
    tree_problems: list[RawProblem] = []
    results: dict[tuple[str, str], Result] = {}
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
            tree_problems.append(_problem(kind, kind, exc))
            continue
        for name in names:
            results[(kind, name)] = scan_folder(raw_root, kind, name, known=known, settle_seconds=settle_seconds,
                                                now=now)
    checked = _across_folders(results)
    entries = tuple(r for r in checked.values() if isinstance(r, RawEntry))
    return RawScan(entries, (*tree_problems, *(r for r in checked.values() if isinstance(r, RawProblem))))


def scan_demos(raw_root: str | Path, demos: Iterable[tuple[str, str]]) -> dict[tuple[str, str], Result]:
    """(kind, demo id) -> its registration now (an entry or the problem that refuses it), for a few demo folders:
    each is scanned with scan_folder, then the rules across folders are applied with the other embodiment's
    folder of the same id and the demo's calibration session (scanned too). A folder that is gone is a problem."""
    raw_root = Path(raw_root)
    wanted = list(dict.fromkeys(demos))
    results: dict[tuple[str, str], Result] = {}
    for kind, name in wanted:
        results[(kind, name)] = scan_folder(raw_root, kind, name)
        other = "robot" if kind == "human" else "human"
        if (other, name) not in results and name_problem(name) is None and \
                ((raw_root / other / name).exists() or (raw_root / other / name).is_symlink()):
            results[(other, name)] = scan_folder(raw_root, other, name)
    for result in list(results.values()):
        if isinstance(result, RawEntry) and result.calibration is not None and \
                ("calibration", result.calibration) not in results:
            results[("calibration", result.calibration)] = scan_folder(raw_root, "calibration", result.calibration)
    checked = _across_folders(results)
    return {key: checked[key] for key in wanted}

