"""Recorded sessions over REST: rules, models, the recording lifecycle, routes, import."""
