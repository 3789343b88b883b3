"""Seeded VLM replies and payloads for fault campaigns against grounding (tests, ``bench faults``).

Replies: mixes of contract fragments, synonyms, punctuation, whitespace runs, non-finite numbers
and ``<think>`` blocks, a few up to the parser's length bound. Payloads: good OpenAI and Ollama
responses (whole or streamed) with a random subtree replaced, truncated, or a bit flipped, each
with the backend and content type to serve it as (the replay server's ``raw_body``).
"""

from __future__ import annotations

import json
import math
import random

from jaxfly.grounding.grid import NOT_VISIBLE, GridSpec, cell_names
from jaxfly.grounding.parse import MAX_REPLY_CHARS, ParsedReply
from jaxfly.grounding.replay_server import GOOD_REPLY

JSON = "application/json"
SSE = "text/event-stream"
NDJSON = "application/x-ndjson"
PIECES = [
    '{"region": "center", "confidence": 0.9}', '{"region": ', '"confidence": ', "}", "{", '"',
    "region", "confidence", "cell", "score", ":", "=", ",", ";", "\n", " ", "   ", "\t", "top",
    "left", "bottom-right", "middle", "not_visible", "upper left corner", "0.7", "1.0", "1e999",
    "NaN", "-0.1", "true", "null", "[", "]", "<think>", "</think>", "```json", "```", "é", "\u200b",
    "I think", "the bin is in the", "!",
]  # fmt: skip


def random_reply(rng: random.Random) -> str:
    """One seeded reply: up to 30 pieces, or (2 %) one piece repeated up to the length bound."""
    if rng.random() < 0.02:  # a few long ones, up to the bound
        piece = rng.choice(PIECES)
        return (piece * (MAX_REPLY_CHARS // max(len(piece), 1)))[: rng.randint(1, MAX_REPLY_CHARS)]
    return "".join(rng.choice(PIECES) for _ in range(rng.randint(0, 30)))


def openai_whole(content: object = GOOD_REPLY, **extra: object) -> dict:
    """A non-streamed chat-completions response carrying ``content``."""
    return {"choices": [{"message": {"role": "assistant", "content": content}}], **extra}


def sse(*events: object, done: bool = True) -> bytes:
    """A server-sent-events body of ``events`` (then ``data: [DONE]`` unless ``done`` is False)."""
    lines = [f"data: {json.dumps(e)}\n\n" for e in events] + (["data: [DONE]\n\n"] if done else [])
    return "".join(lines).encode()


def payload_mutations(rng: random.Random, n: int) -> list[tuple[str, str, bytes]]:
    """Seeded bodies: good responses with a random subtree replaced, truncated or bit-flipped."""
    junk = [None, [], {}, [None], 0, -1, 1e308, "", "x" * 50, True, {"content": 3}, [[{}]]]

    def replace_somewhere(value: object) -> object:
        if isinstance(value, dict) and value and rng.random() < 0.7:
            key = rng.choice(list(value))
            return {**value, key: replace_somewhere(value[key])}
        if isinstance(value, list) and value and rng.random() < 0.7:
            i = rng.randrange(len(value))
            return [*value[:i], replace_somewhere(value[i]), *value[i + 1 :]]
        return rng.choice(junk)

    good = {
        ("openai", JSON): lambda: json.dumps(openai_whole(timings={"prompt_ms": 1.0})),
        ("openai", SSE): lambda: None,
        ("ollama", JSON): lambda: json.dumps({"message": {"content": GOOD_REPLY}, "done": True}),
    }
    out = []
    for _ in range(n):
        name, content_type = rng.choice(list(good))
        if content_type == SSE:
            event = {"choices": [{"index": 0, "delta": {"content": GOOD_REPLY}}]}
            body = sse(replace_somewhere(event), replace_somewhere({"choices": [], "usage": {}}))
        else:
            body = json.dumps(replace_somewhere(json.loads(good[(name, content_type)]()))).encode()
        cut = rng.random()
        if cut < 0.2:
            body = body[: rng.randrange(len(body) + 1)]
        elif cut < 0.3:
            i = rng.randrange(len(body))
            body = body[:i] + bytes([body[i] ^ (1 << rng.randrange(8))]) + body[i + 1 :]
        out.append((name, content_type, body))
    return out


def contract_problem(parsed: ParsedReply, grid: GridSpec) -> str | None:
    """What any parse must satisfy, or what it broke: a ParsedReply; a valid one in the contract."""
    if not isinstance(parsed, ParsedReply) or not isinstance(parsed.reason, str):
        return f"not a ParsedReply: {parsed!r}"
    if not parsed.valid:
        return None
    names = cell_names(grid)
    if parsed.region not in (*names, NOT_VISIBLE):
        return f"valid with region {parsed.region!r}"
    if not (math.isfinite(parsed.confidence) and 0.0 <= parsed.confidence <= 1.0):
        return f"valid with confidence {parsed.confidence!r}"
    if parsed.cell != (-1 if parsed.region == NOT_VISIBLE else names.index(parsed.region)):
        return f"region {parsed.region} with cell {parsed.cell}"
    return None
