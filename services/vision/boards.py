"""Calibration targets of `cushion calibrate` (issue 6): the planar board held in front of the camera
(`BoardSpec`, a chessboard or a ChArUco board) and the ArUco markers lying at known places on the floor
(`FloorMarker`, `FloorLayout`). Specifications only, numpy + cv2: the synthetic images of them are
`twin.boards`.

Board frame (OpenCV's, that of `cv2.aruco.CharucoBoard`): origin at the board's top-left outer corner, x
along its `cols` squares, y along its `rows` squares, z into the board (away from a camera that sees x
right and y down). The board is printed on white paper with a quiet zone of `margin` squares around it;
the top-left square is black. Inner corner k = i·(cols − 1) + j sits at ((j + 1)·square, (i + 1)·square, 0),
the order of `CharucoBoard.getChessboardCorners()` (and of ChArUco corner ids).

Floor markers: marker `id` of a `FloorLayout` lies flat on the floor (z = 0) with its centre at (x, y) and
its x axis at `theta` from floor +x; like the robot's marker (`services.vision.camera.marker_corners_body`)
its corners top-left, top-right, bottom-right, bottom-left are at (-L/2, +L/2), (+L/2, +L/2), (+L/2, -L/2),
(-L/2, -L/2) in the marker's own frame, and it is printed on a white card with a one-cell quiet zone.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.vision.camera import CameraError, marker_corners_body

__all__ = [
    "BoardSpec",
    "FloorLayout",
    "FloorMarker",
    "dictionary_id",
]


def dictionary_id(name: str) -> int:
    """The cv2.aruco predefined dictionary id of a name such as "DICT_4X4_50" (CameraError if unknown)."""
    value = getattr(cv2.aruco, name, None) if isinstance(name, str) and name.startswith("DICT_") else None
    if not isinstance(value, int):
        raise CameraError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)")
    return value


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration board: `cols` × `rows` squares of `square` m.

    kind : "chessboard" (black and white squares; OpenCV's pattern size is the inner corners,
        (cols − 1) × (rows − 1)) or "charuco" (`cv2.aruco.CharucoBoard`: ArUco markers of side `marker` m
        from `dictionary` in the white squares).
    margin : white quiet zone around the squares (in squares), used by the renderer.
    """

    kind: str = "chessboard"
    cols: int = 9
    rows: int = 6
    square: float = 0.06
    marker: float = 0.036
    dictionary: str = "DICT_5X5_100"
    margin: float = 1.0

    def __post_init__(self):
        if self.kind not in ("chessboard", "charuco"):
            raise CameraError(f"board kind must be chessboard or charuco, got {self.kind!r}")
        if not (isinstance(self.cols, int) and isinstance(self.rows, int) and self.cols >= 3 and self.rows >= 3):
            raise CameraError(f"a board needs at least 3 × 3 squares, got {self.cols!r} × {self.rows!r}")
        if self.kind == "chessboard" and self.cols == self.rows:
            raise CameraError("a chessboard needs different numbers of columns and rows (or its orientation is "
                              "ambiguous)")
        if not (math.isfinite(self.square) and self.square > 0 and math.isfinite(self.margin) and self.margin >= 0):
            raise CameraError(f"board square must be positive and margin non-negative, got {self.square!r}, "
                              f"{self.margin!r}")
        if self.kind == "charuco":
            if not (math.isfinite(self.marker) and 0 < self.marker < self.square):
                raise CameraError(f"ChArUco marker must be smaller than the square, got {self.marker!r} m "
                                  f"for {self.square!r} m squares")
            d = cv2.aruco.getPredefinedDictionary(dictionary_id(self.dictionary))
            if d.bytesList.shape[0] < (self.cols * self.rows) // 2:
                raise CameraError(f"{self.dictionary} has {d.bytesList.shape[0]} markers; a {self.cols} × "
                                  f"{self.rows} ChArUco board needs {(self.cols * self.rows) // 2}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners (per row, per column), OpenCV's `patternSize`."""
        return (self.cols - 1, self.rows - 1)

    @property
    def n_corners(self) -> int:
        return (self.cols - 1) * (self.rows - 1)

    def object_points(self) -> np.ndarray:
        """(N, 3) inner corners in the board frame (m, float64), row by row, x fastest."""
        j, i = np.meshgrid(np.arange(1, self.cols), np.arange(1, self.rows))
        return np.column_stack([j.ravel() * self.square, i.ravel() * self.square, np.zeros(j.size)])

    def outline(self) -> np.ndarray:
        """(4, 3) corners of the paper (squares plus margin) in the board frame (m): TL, TR, BR, BL."""
        m = self.margin * self.square
        w, h = self.cols * self.square, self.rows * self.square
        return np.array([[-m, -m, 0.0], [w + m, -m, 0.0], [w + m, h + m, 0.0], [-m, h + m, 0.0]])

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """The `cv2.aruco.CharucoBoard` (charuco boards only)."""
        if self.kind != "charuco":
            raise CameraError("cv_board() is for ChArUco boards")
        return _charuco(self.cols, self.rows, self.square, self.marker, self.dictionary)


@functools.lru_cache(maxsize=8)
def _charuco(cols, rows, square, marker, dictionary) -> cv2.aruco.CharucoBoard:
    return cv2.aruco.CharucoBoard((cols, rows), square, marker,
                                  cv2.aruco.getPredefinedDictionary(dictionary_id(dictionary)))


@dataclass(frozen=True)
class FloorMarker:
    """One ArUco marker lying on the floor: its id, centre (x, y) in m (floor frame), heading theta (rad)."""

    id: int
    x: float
    y: float
    theta: float = 0.0


@dataclass(frozen=True)
class FloorLayout:
    """ArUco markers at known floor positions (the floor-pose step of `cushion calibrate`).

    dictionary : a cv2.aruco predefined dictionary name, e.g. "DICT_4X4_50".
    size : side of each marker's black square (m).
    markers : the markers (distinct ids, all in the dictionary).
    """

    dictionary: str
    size: float
    markers: tuple[FloorMarker, ...]

    def __post_init__(self):
        d = cv2.aruco.getPredefinedDictionary(dictionary_id(self.dictionary))
        if not (math.isfinite(self.size) and self.size > 0):
            raise CameraError(f"marker size must be positive, got {self.size!r}")
        object.__setattr__(self, "markers", tuple(self.markers))
        if not self.markers:
            raise CameraError("a floor layout needs at least one marker")
        ids = [m.id for m in self.markers]
        if len(set(ids)) != len(ids):
            raise CameraError(f"floor marker ids must be distinct, got {ids}")
        for m in self.markers:
            if not (isinstance(m.id, int) and 0 <= m.id < d.bytesList.shape[0]):
                raise CameraError(f"marker id {m.id!r} is not in {self.dictionary}")
            if not all(math.isfinite(float(v)) for v in (m.x, m.y, m.theta)):
                raise CameraError(f"marker {m.id}: position and theta must be finite")

    @property
    def dictionary_id(self) -> int:
        return dictionary_id(self.dictionary)

    def corners(self) -> dict[int, np.ndarray]:
        """Marker id → (4, 3) corners on the floor (m, z = 0) in the detector's order TL, TR, BR, BL."""
        out = {}
        for m in self.markers:
            c, s = math.cos(m.theta), math.sin(m.theta)
            p = marker_corners_body(self.size) @ np.array([[c, s], [-s, c]]) + [m.x, m.y]
            out[m.id] = np.column_stack([p, np.zeros(4)])
        return out
