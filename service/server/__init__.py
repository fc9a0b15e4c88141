"""The web server process: FastAPI routes, WebSocket streams, pages."""
