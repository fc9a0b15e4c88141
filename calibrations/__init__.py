"""Calibration tables and skeleton files, shipped as data (see README.md in this folder).

This package holds no code beyond marking the folder, so that the data files install with the
project and ``core.tables`` can find them next to this file.
"""
