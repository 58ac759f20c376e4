"""`cushion calibrate` (issue 6): camera intrinsics from board images and the roof camera's floor pose from
floor markers, written as the calibration file the localiser reads (`services.vision.calibration`).

`core` is pure (numpy + cv2, images in, a `services.vision.camera.CameraModel` out); `cli` reads images and files.
"""

from services.calibrate.core import (
    CalibrationError,
    FloorResult,
    IntrinsicsResult,
    calibrate_floor,
    calibrate_intrinsics,
)

__all__ = ["CalibrationError", "FloorResult", "IntrinsicsResult", "calibrate_floor", "calibrate_intrinsics"]
