"""The camera calibration file the localiser reads (and the twin's camera node and `cushion run`), and the
floor-marker layout file of `cushion calibrate`.

Calibration file (TOML, written by `save_calibration`, read with `tomllib`)
--------------------------------------------------------------------------
::

    version = 1

    [camera]                    # intrinsics (px) and OpenCV's 5-coefficient distortion
    calibration_id = "twin-default"
    width = 1280
    height = 720
    fx = 320.0
    fy = 320.0
    cx = 641.3
    cy = 358.2
    dist = [-0.045, 0.006, 0.0004, -0.0003, -0.0004]   # k1, k2, p1, p2, k3
    fps = 30.0                  # optional (default 30), metadata for the publisher

    [mount]                     # the camera's pose over the floor (m, rad), `services.vision.camera.CameraModel`'s
    x = 4.0                     # mount_x, mount_y, mount_height, yaw, tilt, roll
    y = 3.0
    height = 3.0
    yaw = 0.01
    tilt = 0.015
    roll = 0.0

    [quality]                   # optional, free-form: what the calibration is worth (rms px, views, ...)
    intrinsics_rms_px = 0.08

`[mount]` is absent from an intrinsics-only file (the first step of `cushion calibrate`): `load_intrinsics`
reads either kind, `load_calibration` needs the mount. Every other key is an error, and so are missing
keys, wrong types and non-finite numbers; floats are written with `repr`, so a save/load round trip gives
back the identical CameraModel.

Floor-marker layout file (`load_floor_layout`, e.g. deploy/camera/floor_markers.toml)
------------------------------------------------------------------------------------
``dictionary`` (a cv2.aruco name such as "DICT_4X4_50"), ``size`` (m, the black square's side) and one
``[[marker]]`` table per marker with ``id``, ``x``, ``y`` (m, floor frame) and optional ``theta`` (rad).
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any

from services.vision.boards import FloorLayout, FloorMarker
from services.vision.camera import CameraError, CameraModel

__all__ = [
    "CalibrationError",
    "FORMAT_VERSION",
    "load_calibration",
    "load_floor_layout",
    "load_intrinsics",
    "load_quality",
    "save_calibration",
]

FORMAT_VERSION = 1
_CAMERA_KEYS = ("calibration_id", "width", "height", "fx", "fy", "cx", "cy", "dist")
_CAMERA_OPTIONAL = ("fps",)
_MOUNT_KEYS = ("x", "y", "height", "yaw", "tilt", "roll")
_MOUNT_FIELDS = ("mount_x", "mount_y", "mount_height", "yaw", "tilt", "roll")
_BARE_KEY = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


class CalibrationError(ValueError):
    """A calibration or layout file that is missing or wrong, or images that do not allow a calibration."""


# ---------------------------------------------------------------------- reading


def _read_toml(path) -> tuple[Path, dict]:
    p = Path(path)
    try:
        return p, tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{p}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{p}: invalid TOML: {exc}") from None


def _table(p: Path, data: dict, name: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict:
    t = data.get(name)
    if not isinstance(t, dict):
        raise CalibrationError(f"{p}: missing [{name}] table")
    unknown = sorted(set(t) - set(required) - set(optional))
    if unknown:
        raise CalibrationError(f"{p}: unknown key {name}.{unknown[0]} (known: {', '.join(required + optional)})")
    missing = [k for k in required if k not in t]
    if missing:
        raise CalibrationError(f"{p}: missing key {name}.{missing[0]}")
    return t


def _number(p: Path, name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise CalibrationError(f"{p}: {name} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise CalibrationError(f"{p}: {name} must be finite, got {v!r}")
    return float(v)


def _integer(p: Path, name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise CalibrationError(f"{p}: {name} must be an integer, got {v!r}")
    return v


def _parse(path) -> tuple[Path, dict, dict | None, dict]:
    """(path, intrinsic CameraModel fields, mount CameraModel fields or None, quality table)."""
    p, data = _read_toml(path)
    unknown = sorted(set(data) - {"version", "camera", "mount", "quality"})
    if unknown:
        raise CalibrationError(f"{p}: unknown key {unknown[0]} (known: version, camera, mount, quality)")
    if "version" not in data:
        raise CalibrationError(f"{p}: missing key version (is this a calibration file of `cushion calibrate`?)")
    if data["version"] != FORMAT_VERSION or isinstance(data["version"], bool):
        raise CalibrationError(f"{p}: unsupported version {data['version']!r} (this reader knows {FORMAT_VERSION})")
    cam = _table(p, data, "camera", _CAMERA_KEYS, _CAMERA_OPTIONAL)
    if not isinstance(cam["calibration_id"], str):
        raise CalibrationError(f"{p}: camera.calibration_id must be a string, got {cam['calibration_id']!r}")
    dist = cam["dist"]
    if not isinstance(dist, list) or len(dist) != 5:
        raise CalibrationError(f"{p}: camera.dist must be a list of 5 numbers (k1, k2, p1, p2, k3), got {dist!r}")
    k = [_number(p, f"camera.dist[{i}]", v) for i, v in enumerate(dist)]
    intr = {"calibration_id": cam["calibration_id"],
            "width": _integer(p, "camera.width", cam["width"]), "height": _integer(p, "camera.height", cam["height"]),
            **{f: _number(p, f"camera.{f}", cam[f]) for f in ("fx", "fy", "cx", "cy")},
            "k1": k[0], "k2": k[1], "p1": k[2], "p2": k[3], "k3": k[4]}
    if "fps" in cam:
        intr["fps"] = _number(p, "camera.fps", cam["fps"])
    mount = None
    if "mount" in data:
        m = _table(p, data, "mount", _MOUNT_KEYS)
        mount = {f: _number(p, f"mount.{k}", m[k]) for k, f in zip(_MOUNT_KEYS, _MOUNT_FIELDS, strict=True)}
    quality = data.get("quality", {})
    if not isinstance(quality, dict):
        raise CalibrationError(f"{p}: quality must be a table")
    return p, intr, mount, quality


def _model(p: Path, fields: dict) -> CameraModel:
    try:
        return CameraModel(**fields)
    except CameraError as exc:
        raise CalibrationError(f"{p}: {exc}") from None


def load_calibration(path) -> CameraModel:
    """The CameraModel (intrinsics and mount) of a calibration file; CalibrationError if it is not one."""
    p, intr, mount, _ = _parse(path)
    if mount is None:
        raise CalibrationError(f"{p}: no [mount] table: intrinsics only (run `cushion calibrate floor` with it)")
    return _model(p, {**intr, **mount})


def load_intrinsics(path) -> dict:
    """The intrinsic CameraModel fields (width, height, fx, fy, cx, cy, k1–k3, calibration_id and fps if
    given) of a calibration file, with or without a mount."""
    p, intr, _, _ = _parse(path)
    _model(p, intr)  # the same checks as a full model (positive focal lengths, whole pixels)
    return intr


def load_quality(path) -> dict:
    """The [quality] table of a calibration file ({} if it has none)."""
    return _parse(path)[3]


# ---------------------------------------------------------------------- writing


def _toml_string(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(name: str, v: Any, *, nested: bool = False) -> str:
    if hasattr(v, "item") and not isinstance(v, list | tuple | str):  # numpy scalars
        v = v.item()
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise CalibrationError(f"cannot write {name}: {v!r} is not finite")
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list | tuple) and not nested:
        return "[" + ", ".join(_toml_value(f"{name}[{i}]", x, nested=True) for i, x in enumerate(v)) + "]"
    raise CalibrationError(f"cannot write {name}: {type(v).__name__} is not a number, string, bool or flat list")


def _key(name: str) -> str:
    if not name or not set(name) <= _BARE_KEY:
        raise CalibrationError(f"cannot write key {name!r}: use letters, digits, _ and -")
    return name


def format_calibration(model: CameraModel, *, meta: dict | None = None, mount: bool = True) -> str:
    """The text of the calibration file of `model` (see the module docstring); `meta` becomes [quality]."""
    if not isinstance(model, CameraModel):
        raise CalibrationError(f"save_calibration needs a CameraModel, got {type(model).__name__}")
    v = _toml_value
    lines = [
        "# Camera calibration for the cushion localiser (`cushion calibrate`; read by services.vision.calibration).",
        "# Units: px for [camera]; m and rad for [mount], in the floor frame of twin.world (z up). The camera's",
        "# orientation is R_wc = Rz(yaw) · diag(1, -1, -1) · Rx(tilt) · Ry(roll) (services.vision.camera.CameraModel).",
        f"version = {FORMAT_VERSION}",
        "",
        "[camera]",
        f"calibration_id = {v('calibration_id', model.calibration_id)}",
        f"width = {v('width', int(model.width))}",
        f"height = {v('height', int(model.height))}",
        *(f"{k} = {v(k, float(getattr(model, k)))}" for k in ("fx", "fy", "cx", "cy")),
        f"dist = {v('dist', [float(x) for x in model.dist()])}  # k1, k2, p1, p2, k3 (OpenCV order)",
        f"fps = {v('fps', float(model.fps))}",
    ]
    if mount:
        lines += ["", "[mount]"]
        lines += [f"{k} = {v(k, float(getattr(model, f)))}" for k, f in zip(_MOUNT_KEYS, _MOUNT_FIELDS, strict=True)]
    if meta:
        if not isinstance(meta, dict):
            raise CalibrationError(f"meta must be a dict, got {type(meta).__name__}")
        lines += ["", "[quality]"]
        lines += [f"{_key(str(k))} = {v(str(k), x)}" for k, x in meta.items()]
    return "\n".join(lines) + "\n"


def save_calibration(model: CameraModel, path, *, meta: dict | None = None, mount: bool = True) -> Path:
    """Write the calibration file of `model` to `path` (atomically: a temporary file, then a rename).

    meta : the optional [quality] table (numbers, strings, bools, flat lists of them).
    mount : False writes an intrinsics-only file (no [mount]).
    """
    text = format_calibration(model, meta=meta, mount=mount)
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, p)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise CalibrationError(f"{p}: cannot write: {exc}") from None
    return p


# ---------------------------------------------------------------------- floor layout


def load_floor_layout(path):
    """The `services.vision.boards.FloorLayout` of a floor-marker layout file (see the module docstring)."""
    p, data = _read_toml(path)
    unknown = sorted(set(data) - {"dictionary", "size", "marker"})
    if unknown:
        raise CalibrationError(f"{p}: unknown key {unknown[0]} (known: dictionary, size, marker)")
    for k in ("dictionary", "size", "marker"):
        if k not in data:
            raise CalibrationError(f"{p}: missing key {k}")
    if not isinstance(data["dictionary"], str):
        raise CalibrationError(f"{p}: dictionary must be a string such as \"DICT_4X4_50\"")
    if not isinstance(data["marker"], list) or not all(isinstance(m, dict) for m in data["marker"]):
        raise CalibrationError(f"{p}: marker must be an array of tables ([[marker]])")
    markers = []
    for i, m in enumerate(data["marker"]):
        unknown = sorted(set(m) - {"id", "x", "y", "theta"})
        if unknown:
            raise CalibrationError(f"{p}: unknown key marker[{i}].{unknown[0]} (known: id, x, y, theta)")
        for k in ("id", "x", "y"):
            if k not in m:
                raise CalibrationError(f"{p}: missing key marker[{i}].{k}")
        markers.append(FloorMarker(id=_integer(p, f"marker[{i}].id", m["id"]), x=_number(p, f"marker[{i}].x", m["x"]),
                                   y=_number(p, f"marker[{i}].y", m["y"]),
                                   theta=_number(p, f"marker[{i}].theta", m.get("theta", 0.0))))
    try:
        return FloorLayout(data["dictionary"], _number(p, "size", data["size"]), tuple(markers))
    except CameraError as exc:
        raise CalibrationError(f"{p}: {exc}") from None
