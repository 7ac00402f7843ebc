"""Physically consistent inertial identification (proxsuite), payload / arm calibration, calibrated URDFs."""
