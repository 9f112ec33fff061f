"""A small service on the shared helper, run as its own OS process by the spine tests."""
from __future__ import annotations

import sys
from dataclasses import dataclass

from services.core.cli import run_service


@dataclass(frozen=True)
class EchoRequest:
    text: str


def start(session, config, stack):
    from services.core.zservice import Service

    service = Service(session, config.prefix, "echo")
    stack.callback(service.close)
    service.update_state(calls=0)

    def echo(request: EchoRequest):
        service.update_state(calls=service.state["calls"] + 1)
        return {"echo": request.text}

    service.command("echo", echo, EchoRequest)


if __name__ == "__main__":
    sys.exit(run_service("echo", "echo test service", start))
