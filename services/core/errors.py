"""The error family of the project. Each error has a stable code that travels over the wire
as ``{"error": code, "message": text}``."""
from __future__ import annotations


class PokerError(Exception):
    """Base of every error the services report to a caller."""

    code = "internal"

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message

    def to_wire(self) -> dict:
        return {"error": self.code, "message": self.message}


class BadRequest(PokerError, ValueError):
    code = "bad_request"


class CardError(BadRequest):
    """A card string that is not a card, or a hand that breaks the input rules."""


class ConfigError(PokerError, ValueError):
    code = "bad_config"


class UnreachablePose(PokerError):
    code = "unreachable_pose"


class NotReady(PokerError):
    code = "not_ready"


class Fault(PokerError):
    """The robot (or a device) is in a fault state; nothing moves until it is cleared."""

    code = "fault"


class Timeout(PokerError, TimeoutError):
    code = "timeout"


class SkillFailed(PokerError):
    """A skill ran its motions but the world did not end as intended (e.g. no card picked)."""

    code = "skill_failed"


class DoublePick(SkillFailed):
    """The sucker took two cards at once (the twin's sucker knows; a real cell sees it in the next photo)."""

    code = "double_pick"


class Interrupted(PokerError):
    """A skill was cut in the middle (its process died): where its card is now is not known to
    the one who ran it, so it is never run again blindly."""

    code = "interrupted"


class UnknownCommand(PokerError):
    """A verb the service does not have; the message names the ones it has."""

    code = "unknown_command"


class DetectionFailed(PokerError):
    code = "detection_failed"


class VisionFailed(PokerError):
    """The robot's vision job ran, but its photo did not reach the camera service (TMflow's
    Vision node got no answer from its external-detection server)."""

    code = "vision_failed"


class TransportError(PokerError, ConnectionError):
    """The link to a device is down (kept apart from faults the device itself reports)."""

    code = "transport"


class NoSuchService(PokerError):
    """No queryable answered and the service's liveliness token is absent."""

    code = "no_such_service"


class RemoteError(PokerError):
    """An error reply from another service, with its wire code."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

