"""Frames pushed in over WebSockets: rotations, browser landmarks, browser camera JPEGs."""
