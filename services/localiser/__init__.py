"""Camera localiser (issue 6): ArUco marker on the robot → floor pose; the pure core is `core`."""

from services.localiser.core import STATUSES, Localiser, LocaliserError, PoseEstimate, decode_jpeg

__all__ = ["STATUSES", "Localiser", "LocaliserError", "PoseEstimate", "decode_jpeg"]
