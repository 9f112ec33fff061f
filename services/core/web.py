"""An HTTP server for a service's web face (the operator's page, the TMvision endpoint): uvicorn
on a thread of its own, on a socket bound at construction, so a taken port fails at once with
the config keys that set it."""
from __future__ import annotations

import os
import socket
import threading

import uvicorn

from .errors import ConfigError, PokerError
from .zservice import wait_until

START_TIMEOUT_S = 10.0


class WebServer:
    def __init__(self, app, host: str, port: int, keys: str):
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            self.socket = socket.create_server((host, port), family=family)
        except OSError as exc:
            why = os.strerror(exc.errno) if exc.errno else str(exc)
            raise ConfigError(f"{keys}: cannot listen on {host}:{port}: {why}") from None
        self.port = self.socket.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(
            app, log_config=None, log_level="warning", access_log=False, lifespan="off", loop="asyncio",
            http="h11", ws="none", proxy_headers=False, timeout_graceful_shutdown=2))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.socket]},
                                       name=f"http-{port}", daemon=True)

    def start(self) -> None:
        self.thread.start()
        wait_until(lambda: self.server.started or not self.thread.is_alive(), START_TIMEOUT_S)
        if not self.server.started:
            raise PokerError(f"the web server on port {self.port} did not start")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=5)
        self.socket.close()
