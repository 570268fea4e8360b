"""Calibration of the robot arm to the endoscope camera (:mod:`ralpmr.calibrate.robot`).

The stereo camera's own calibration (Zhang) is :mod:`ralpmr.stereo.calibrate`.
"""
