"""The capture worker process: sources, estimators, the worker and its supervisor."""
