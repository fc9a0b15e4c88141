"""Shared memory between the capture worker and the web server: the ring and the preview slot."""
