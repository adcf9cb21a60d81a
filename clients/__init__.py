"""Clients of the Compose-by-Focus stack. They need httpx, numpy and msgpack, never torch."""

from clients.client import ActResult, AsyncFocusClient, FocusClient, FocusClientError
from clients.broker import ActionChunkBroker

__all__ = ["ActResult", "ActionChunkBroker", "AsyncFocusClient", "FocusClient", "FocusClientError"]
