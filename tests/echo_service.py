"""A small service on the shared helper, run as its own OS process by the spine tests."""
from __future__ import annotations

import sys
from dataclasses import dataclass

from services.core.cli import run_service


@dataclass(frozen=True)
class EchoRequest:
    text: str


def start(session, config):
    from services.core.zservice import Service

    service = Service(session, config.prefix, "echo")
    service.update_state(calls=0)

    def echo(request: EchoRequest):
        service.update_state(calls=service.state["calls"] + 1)
        return {"echo": request.text}

    service.command("echo", echo, EchoRequest)
    return service


if __name__ == "__main__":
    sys.exit(run_service("echo", "echo test service", start))
