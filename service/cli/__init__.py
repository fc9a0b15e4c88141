"""Command-line tools: the live console, offline processing, the reference client."""
