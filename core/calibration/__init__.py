"""Fitting and validating calibration tables against reference data (paper §2.3-2.4)."""
