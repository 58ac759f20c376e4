"""Camera geometry shared by the real localiser, `cushion calibrate` and the twin's renderer (numpy + cv2 only).

`camera` is the calibrated roof camera (`CameraModel`: intrinsics, OpenCV distortion, mounting; projection,
rays, plane intersection) and the room-fitting helpers; `boards` the calibration board and floor-marker
specifications; `calibration` the calibration and floor-layout file formats. Nothing here renders: the
synthetic images are `twin.camera` and `twin.boards`.
"""
