"""The landmark rig: segment rotations from 3D body landmarks (pure numpy)."""
