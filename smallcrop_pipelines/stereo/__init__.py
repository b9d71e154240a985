"""Stereo algorithms, pure numpy + OpenCV (no Dagster): import the submodules directly.

* :mod:`.rectify` — undistort and rectify a raw rig's pairs and points.
* :mod:`.disparity` — disparity search ranges from working distances; OpenCV SGBM.
* :mod:`.reproject` — disparity → depth → 3-D points in the rectified left camera frame.
* :mod:`.calibrate` — stereo calibration from chessboard pairs.
* :mod:`.datasets` — PFM and Middlebury ``calib.txt`` readers (evaluation only).
"""
