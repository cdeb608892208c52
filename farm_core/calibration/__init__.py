"""Calibrations: width<->motor fit, ArUco grip width, hand-eye."""
