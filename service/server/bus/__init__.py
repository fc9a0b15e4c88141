"""How replicas share live streams and tickets: ``StreamBus`` and its two implementations.

``LocalBus`` (the default) keeps everything in this process, as a single server always did.
``RedisBus`` (``--redis redis://...``) shares them through Redis between any number of API
replicas (docs/scaling.md): tickets, a replica-wide stream registry with a TTL heartbeat, and
each stream's frames published once on a channel of its own that other replicas relay to their
viewers. The rest of the server only sees ``StreamBus`` (service/server/bus/base.py).
"""

from __future__ import annotations

from service.server.bus.base import BusUnavailableError, StreamBus, StreamEntry, Tickets, Watched
from service.server.bus.local import LocalBus
from service.server.settings import Settings

__all__ = ["BusUnavailableError", "LocalBus", "StreamBus", "StreamEntry", "Tickets", "Watched", "make_bus"]


def make_bus(settings: Settings) -> StreamBus:
    """``RedisBus`` when ``settings.redis`` names a server, else ``LocalBus``."""
    if not settings.redis:
        return LocalBus()
    from service.server.bus.redis_bus import RedisBus

    return RedisBus(settings.redis, prefix=settings.redis_prefix, replica=replica_name(settings))


def replica_name(settings: Settings) -> str:
    """This replica's name in the registry: ``--instance`` when set, else ``<host name>-<port>``
    (unique per container or per port on one machine)."""
    if settings.instance != "default":
        return settings.instance
    import socket

    return f"{socket.gethostname()}-{settings.port}"
