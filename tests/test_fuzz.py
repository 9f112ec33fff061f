"""Fuzzing every ``@cmd`` verb of every service: seeded generated requests (wrong types, NaN and huge
numbers, deep nesting, a 10 MB body, wrong encodings, binary garbage). Every request is answered
with a result or a named error within its timeout, no service dies, the arm never moves on a
request it refused, and every state still answers afterwards."""
from __future__ import annotations

import json
import os
import random
import time
from contextlib import ExitStack
from dataclasses import replace

import pytest
import zenoh

from services.core.config import CellConfig
from services.core.zservice import Client, wait_until
from tests.conftest import free_port

PER_VERB = int(os.environ.get("FUZZ_PER_VERB", 300))  # the issue asks 2,000: FUZZ_PER_VERB=2000 (5 min here)
SERVICES = ("arm", "camera", "detector", "strategy", "conductor")
NAMED = {"bad_request", "bad_config", "unreachable_pose", "not_ready", "fault", "timeout", "skill_failed",
         "detection_failed", "unknown_command", "bad_dataset", "no_such_service", "transport"}
FIELDS = ("pose", "joints", "op", "slot", "stack", "place", "index", "offset", "closed", "seed", "cards", "read",
          "model", "check_photo", "hz", "strategy", "monte_carlo_s", "camera")


def _value(rng: random.Random, depth: int = 0):
    kind = rng.randrange(12)
    if kind == 0:
        return rng.choice([float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 10 ** 40, -(10 ** 40)])
    if kind == 1:
        return rng.randint(-10 ** 6, 10 ** 6)
    if kind == 2:
        return rng.uniform(-1e4, 1e4)
    if kind == 3:
        return rng.choice(["", "AS", "10h", "x" * rng.randint(1, 300), "front", "\u0000\ud7ff", "../../etc/passwd"])
    if kind == 4:
        return rng.choice([True, False, None])
    if kind in (5, 6) and depth < 4:
        return [_value(rng, depth + 1) for _ in range(rng.randint(0, 14))]
    if kind == 7 and depth < 4:
        return {rng.choice(FIELDS): _value(rng, depth + 1) for _ in range(rng.randint(0, 4))}
    if kind == 8:
        return [rng.uniform(-2000, 2000) for _ in range(6)]
    return rng.randint(-3, 15)


SPECIAL = ((b'{"pose": [' + b"1," * 5_000_000 + b'1]}', "application/json"),  # a 10 MB body
           (b"[" * 20000 + b"]" * 20000, "application/json"),  # deep nesting
           (b'{"a":' * 500 + b"1" + b"}" * 500, "application/json"))  # nesting json can read


def _request(rng: random.Random) -> tuple[bytes, str]:
    """A payload and its encoding."""
    kind = rng.randrange(20)
    if kind == 0:
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 400))), "application/octet-stream"
    if kind == 3:
        return json.dumps(_value(rng)).encode(), rng.choice(["text/plain", "image/jpeg", "application/json"])
    if kind == 4:
        return b"\xff\xd8\xff\xe0 not really a jpeg", "image/jpeg"
    body = {rng.choice(FIELDS): _value(rng) for _ in range(rng.randint(0, 4))}
    return json.dumps(body, allow_nan=True).encode(), "application/json"


@pytest.fixture
def cell(tmp_path):
    from services.conductor.robot import start_cell

    config = CellConfig()
    config = replace(config, conductor=replace(config.conductor, journal=str(tmp_path / "journal.sqlite"),
                                               out_dir=str(tmp_path / "round")),
                     detector=replace(config.detector, annotated_dir=str(tmp_path / "det")))
    with ExitStack() as stack:
        client = start_cell(config, f"tcp/127.0.0.1:{free_port()}", stack, SERVICES)
        assert wait_until(lambda: all(client.alive(s) for s in SERVICES + ("sim",)), 30)
        yield client, config


def _verbs(client: Client) -> dict[str, list[str]]:
    """Each service's verbs, as its answer to a verb it lacks names them."""
    out = {}
    for service in ("arm", "camera", "detector", "strategy", "sim", "conductor"):
        replies = list(client.session.get(f"{client.prefix}/{service}/@cmd/no-such-verb", timeout=10))
        message = json.loads(replies[0].err.payload.to_bytes())["message"]
        out[service] = [v.strip(" .") for v in message.rsplit(":", 1)[1].split(",")]
    return out


@pytest.mark.timeout(max(900, PER_VERB))  # 38,000 requests (2,000 a verb) took 289 s here
def test_every_verb_answers_generated_requests_and_nothing_dies(cell):
    client, config = cell
    verbs = _verbs(client)
    assert all(verbs.values()), verbs
    rng = random.Random(2026)
    session = client.session
    unanswered, unnamed, moved = [], [], []
    slowest = (0.0, "")  # the longest answer, and to what: a figure for docs/security.md, not a test
    for service, names in verbs.items():
        for verb in names:
            key = f"{config.prefix}/{service}/@cmd/{verb}"
            for k in range(PER_VERB):
                payload, encoding = SPECIAL[k] if k < len(SPECIAL) else _request(rng)
                before = client.state("arm")["joints"] if service == "arm" else None
                asked = time.perf_counter()
                replies = list(session.get(key, payload=payload, encoding=zenoh.Encoding(encoding), timeout=30))
                slowest = max(slowest, (time.perf_counter() - asked, key))
                if not replies:
                    unanswered.append((key, payload[:60]))
                    continue
                reply = replies[0]
                if reply.err is not None:
                    code = json.loads(reply.err.payload.to_bytes()).get("error")
                    if code not in NAMED:
                        unnamed.append((key, code, payload[:60]))
                    invalid = code in ("bad_request", "unreachable_pose")  # the request itself was refused
                    if before is not None and invalid and client.state("arm")["joints"] != before:
                        moved.append((key, payload[:60]))
    assert not unanswered, unanswered[:5]
    assert not unnamed, unnamed[:5]
    assert not moved, moved[:5]
    for service in SERVICES + ("sim",):
        assert client.alive(service) and isinstance(client.state(service), dict)
    count = sum(map(len, verbs.values()))
    each = ", ".join(f"{service} {len(names) * PER_VERB} to {len(names)} verb{'s' * (len(names) > 1)}"
                     for service, names in verbs.items())
    print(f"fuzz: {count * PER_VERB} requests, {PER_VERB} to each of {count} verbs of {len(verbs)} services ({each}), "
          f"all answered with a result or a named error; slowest answer {slowest[0]:.2f} s ({slowest[1]}); "
          f"every service alive and its state answering afterwards")
