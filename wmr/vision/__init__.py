"""Overhead-camera geometry and image processing for the ArUco tracker (no zenoh, no files).

* :mod:`wmr.vision.camera` -- the pinhole camera model (intrinsics, distortion, floor extrinsics);
* :mod:`wmr.vision.tracker` -- marker detection and the pose of M on the floor;
* :mod:`wmr.vision.render` -- the simulated camera's renderer;
* :mod:`wmr.vision.calib` -- intrinsic and floor calibration from board views.

The print-ready marker and board sheets are drawn by ``wmr markers`` (:mod:`services.vision.markers`).

Needs OpenCV >= 4.7 (``opencv-python-headless``) for the ``cv2.aruco.ArucoDetector`` API.
"""
