"""A calibration session's raw description (docs/data-format.md, `calibration/<session>/session.json`): the
checkerboard, the cameras, the anchor view and its surveyed board pose. Read by the raw-tree scan
(`pipeline.io.registry`) and by the calibration itself (`pipeline.geometry.calibration`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import DataError
from pipeline.io.layout import calibration_dir, read_json
from pipeline.io.names import check_name

RIGID_TOLERANCE = 1e-4  # max |R^T R - I| entry and |det R - 1| for T_base_from_board


@dataclass(frozen=True)
class BoardSpec:
    cols: int = 8  # inner corners along x
    rows: int = 5  # inner corners along y
    square_m: float = 0.03
    origin_black: bool = True

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) corner coordinates in the board frame, i fastest."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square_m, j.ravel() * self.square_m, np.zeros(i.size)], axis=1)

    def center(self) -> np.ndarray:
        return np.array([(self.cols - 1) * self.square_m / 2, (self.rows - 1) * self.square_m / 2, 0.0])


@dataclass(frozen=True)
class SessionSpec:
    session: str
    path: Path
    cameras: dict[str, tuple[int, int]]  # name -> (width, height)
    board: BoardSpec
    anchor_image: str
    T_base_from_board: np.ndarray


def check_rigid(T: object, *, path: str | Path | None = None, field: str = "anchor.T_base_from_board",
                tolerance: float = RIGID_TOLERANCE) -> np.ndarray:
    """`T` as a 4x4 float array if it is a finite rigid transform (R orthonormal, det +1, last row 0 0 0 1,
    each to `tolerance`), else DataError naming the file and field and what is wrong."""
    if isinstance(T, (list, tuple)):  # from JSON: numbers only (a number written as text is refused)
        rows = T if all(isinstance(r, (list, tuple)) for r in T) else [T]
        bad = [v for r in rows for v in r if not isinstance(v, (int, float)) or isinstance(v, bool)]
        if bad:
            raise DataError(f"must be a finite 4x4 matrix of numbers, found {bad[0]!r:.40}", path=path, field=field)
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"must be a finite 4x4 matrix of numbers: {exc}", path=path, field=field) from exc
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise DataError(f"must be a finite 4x4 matrix, got shape {T.shape}", path=path, field=field)
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tolerance, rtol=0):
        raise DataError(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}", path=path, field=field)
    R = T[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if det < 0:
        raise DataError(f"rotation is a reflection (det {det:.6f}); a board pose must be a proper rotation",
                        path=path, field=field)
    if ortho > tolerance or abs(det - 1) > tolerance:
        raise DataError(f"rotation is not orthonormal (max |R^T R - I| = {ortho:.2e}, det {det:.6f}, tolerance "
                        f"{tolerance:g}): scaled or sheared", path=path, field=field)
    return T


def read_session(raw_root: str | Path, session: str) -> SessionSpec:
    folder = calibration_dir(raw_root, session)
    path = folder / "session.json"
    obj = read_json(path)
    if obj.get("session") != session:
        raise DataError(f"session {obj.get('session')!r} does not match its folder", path=path, field="session")
    cams = obj.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise DataError("cameras must be a non-empty object", path=path, field="cameras")
    cameras = {}
    for name, size in cams.items():
        check_name(name, field="cameras", path=path)
        try:
            cameras[name] = (int(size["width"]), int(size["height"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"bad camera size: {exc}", path=path, field=f"cameras.{name}") from exc
    board = obj.get("board") or {}
    if board.get("type") != "checkerboard":
        raise DataError(f"unsupported board type {board.get('type')!r}", path=path, field="board.type")
    try:
        cols, rows = (int(x) for x in board["inner_corners"])
        square = float(board["square_size_m"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"bad board description: {exc}", path=path, field="board") from exc
    if cols < 3 or rows < 3 or not square > 0:
        raise DataError("board too small or square size not positive", path=path, field="board.inner_corners")
    origin = board.get("origin_square", "black")
    if origin not in ("black", "white"):
        raise DataError(f"origin_square must be black or white, got {origin!r}", path=path,
                        field="board.origin_square")
    anchor = obj.get("anchor") or {}
    anchor_image = check_name(anchor.get("image", "anchor.png"), field="anchor.image", path=path)
    if "T_base_from_board" not in anchor:
        raise DataError("required field is missing", path=path, field="anchor.T_base_from_board")
    T = check_rigid(anchor["T_base_from_board"], path=path)
    return SessionSpec(session=session, path=folder, cameras=cameras,
                       board=BoardSpec(cols, rows, square, origin == "black"),
                       anchor_image=anchor_image, T_base_from_board=T)
