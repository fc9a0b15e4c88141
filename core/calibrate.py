"""``python -m core.calibrate``: the calibration toolkit's command line (``core.calibration.cli``)."""

from __future__ import annotations

from core.calibration.cli import cli

__all__ = ["cli"]

if __name__ == "__main__":
    raise SystemExit(cli())
