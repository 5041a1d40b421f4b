"""A client that sends its request headers a byte at a time holds a connection for good (slowloris):
uvicorn times out only the wait between two requests, and any byte restarts that wait. Here a
connection must have sent a whole request head within HEADER_TIMEOUT_S of opening, or of the
previous response, or it is closed.
"""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.h11_impl import H11Protocol

HEADER_TIMEOUT_S = 10.0  # a browser or script sends its headers in milliseconds; a radio link in well under a second


class HeadersInTime(H11Protocol):
    """uvicorn's h11 protocol with a deadline on each request's headers (uvicorn.Config(http=...))."""

    _header_timer: asyncio.TimerHandle | None = None

    def _arm(self) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(HEADER_TIMEOUT_S, self._expire)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _waiting_for_headers(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _expire(self) -> None:
        self._header_timer = None
        if self._waiting_for_headers():
            self.timeout_keep_alive_handler()  # uvicorn's own close of an idle connection

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def handle_events(self) -> None:
        super().handle_events()
        if not self._waiting_for_headers():
            self._disarm()

    def handle_websocket_upgrade(self, event) -> None:
        self._disarm()  # the connection is the WebSocket protocol's from here
        super().handle_websocket_upgrade(event)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)
