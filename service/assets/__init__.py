"""Data shipped with the service: the bundled walking clip (``demo_walk.md`` says where it is from)."""

from pathlib import Path

#: The bundled walking clip: the built-in default source when no camera opens.
DEMO_CLIP = Path(__file__).resolve().with_name("demo_walk.mp4")
