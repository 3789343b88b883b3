"""Grounding never stalls or raises on a reply: the parser and the HTTP backends under fuzzing.

The parser gets seeded random replies and adversarial shapes at the 20,000-character bound, each
parse bounded in time (a generous bound: the shapes here took seconds to hours before). The HTTP
backends get malformed payloads of every shape through a real HTTP server on 127.0.0.1 (the replay
server sends each body verbatim), and a body trickled past the whole-query deadline.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxfly import cli
from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.fuzz import (
    JSON,
    NDJSON,
    SSE,
    contract_problem,
    openai_whole,
    payload_mutations,
    random_reply,
    sse,
)
from jaxfly.grounding.grid import GRID_MODES, NOT_VISIBLE, cell_names
from jaxfly.grounding.parse import MAX_REPLY_CHARS, ParsedReply, parse_reply
from jaxfly.grounding.replay_server import GOOD_REPLY, ReplayServer, ScriptedReply

G3 = GRID_MODES["3x3"]
REQUEST = GroundingRequest(
    image=np.random.default_rng(0).integers(0, 255, size=(48, 64, 3), dtype=np.uint8),
    instruction="go to the trash bin",
)
PARSE_BOUND_S = 2.0  # per parse; a backtracking scan of these shapes takes minutes to hours
N = MAX_REPLY_CHARS - 20


_CHILD = """
import json, sys, time
from jaxfly.grounding.grid import GRID_MODES
from jaxfly.grounding.parse import parse_reply
for text in json.load(sys.stdin):
    t0 = time.perf_counter()
    p = parse_reply(text, GRID_MODES["3x3"])
    row = {"valid": p.valid, "region": p.region, "cell": p.cell, "reason": p.reason,
           "confidence": p.confidence, "seconds": time.perf_counter() - t0}
    print(json.dumps(row), flush=True)
"""


def _parse_in_a_child(texts: list[str], bound_s: float) -> list[dict]:
    """Parses each text in a child process, each within ``bound_s`` or the test fails.

    A child, because a backtracking regular expression holds the GIL: a thread running one can
    neither be interrupted nor waited for with a timeout, so a regression must not hang the tests.
    """
    try:
        done = subprocess.run(
            [sys.executable, "-c", _CHILD], input=json.dumps(texts), capture_output=True,
            text=True, timeout=5.0 + bound_s * len(texts), check=True,
        )  # fmt: skip
        out = done.stdout
    except subprocess.TimeoutExpired as err:
        out = err.stdout.decode() if isinstance(err.stdout, bytes) else err.stdout or ""
    rows = [json.loads(line) for line in out.splitlines()]
    assert len(rows) == len(texts), (
        f"the parse of text {len(rows)} did not finish: {texts[len(rows)][:40]!r}"
    )
    slow = [(text[:30], row["seconds"]) for text, row in zip(texts, rows, strict=True)
            if row["seconds"] > bound_s]  # fmt: skip
    assert not slow, slow
    return rows


def _check_contract(parsed: ParsedReply) -> None:
    """What any parse must satisfy: a ParsedReply, and a valid one inside the contract."""
    assert contract_problem(parsed, G3) is None, contract_problem(parsed, G3)


ADVERSARIAL = {
    "spaces-after-key": "confidence:" + " " * N + "!",
    "spaces-after-key-and-value": "confidence: 0.9" + " " * N + "!",
    "region-spaces": 'region: "' + " " * N + "x",
    "many-keys": "a: " * (N // 3),
    "many-separators": "a:::" * (N // 4),
    "key-value-no-terminator": ("confidence: 0.9 " * (N // 16))[:N] + "!",
    "whitespace-mix": "region:" + " \t\r" * (N // 3),
    "unclosed-think": "<think>" * (N // 7),
    "think-open-close": "<think></think" * (N // 14),
    "braces": "{" * N,
    "brace-quote": '{"' * (N // 2),
    "nested-arrays": '{"region": ' + "[" * (N - 12),
    "unterminated-strings": '{"region": "center' * (N // 18),
    "objects": '{"region": "x", "confidence": 0.1}' * (N // 35),
    "fences": "```json" * (N // 7),
    "newlines": "\n" * N,
    "long-word": "a" * N + ": 1",
}


def test_adversarial_replies_at_the_length_bound_parse_in_bounded_time() -> None:
    texts = list(ADVERSARIAL.values())
    assert all(len(text) <= MAX_REPLY_CHARS for text in texts)
    rows = _parse_in_a_child(texts, PARSE_BOUND_S)
    for text, row in zip(texts, rows, strict=True):
        assert row == {**row, **_summary(parse_reply(text, G3))}  # the same parse in-process
        _check_contract(parse_reply(text, G3))
    # "confidence:" + 1,600 spaces + "!" took ~17 s; the same shape at 20,000 characters hours.
    (row,) = _parse_in_a_child(["confidence:" + " " * 1_600 + "!"], 1.0)
    assert not row["valid"] and "no region" in row["reason"]
    assert "too long" in parse_reply(" " * (MAX_REPLY_CHARS + 1) + "x", G3).reason


def _summary(parsed: ParsedReply) -> dict:
    return {"valid": parsed.valid, "region": parsed.region, "cell": parsed.cell,
            "reason": parsed.reason}  # fmt: skip


def test_seeded_random_replies_never_raise_and_valid_ones_honour_the_contract() -> None:
    rng = random.Random(1234)
    names = [*cell_names(G3), NOT_VISIBLE]
    for _ in range(3000):
        _check_contract(parse_reply(random_reply(rng), G3))
    # Replies that are the contract exactly parse to what they say (the independent reference).
    for _ in range(500):
        region, confidence = rng.choice(names), round(rng.random(), 3)
        text = json.dumps({"region": region, "confidence": confidence})
        parsed = parse_reply(rng.choice(["", " ", "\n"]) + text, G3)
        assert (parsed.valid, parsed.region, parsed.confidence) == (True, region, confidence)


# --- the HTTP backends -----------------------------------------------------------------------


# (backend, content type, body): every one is malformed, so every one must be an error reply.
MALFORMED = [
    ("openai", JSON, b'{"choices": []}'),
    ("openai", JSON, b'{"choices": [{"message": null}]}'),
    ("openai", JSON, b'{"choices": [null]}'),
    ("openai", JSON, b'{"choices": "center"}'),
    ("openai", JSON, b'{"choices": [{"message": []}]}'),
    ("openai", JSON, b'{"choices": [{"message": {"content": 5}}]}'),
    ("openai", JSON, b'{"choices": [{"message": {"content": {"region": "center"}}}]}'),
    ("openai", JSON, b"[]"),
    ("openai", JSON, b'"center"'),
    ("openai", JSON, b"null"),
    ("openai", JSON, b"3"),
    ("openai", JSON, b'{"choices": [{"message": {"content": "x"'),
    ("openai", JSON, b"\xff\xfe{}"),
    ("openai", JSON, b'{"error": {"message": "out of memory"}}'),
    ("openai", SSE, b"data: []\n\n"),
    ("openai", SSE, b"data: null\n\n"),
    ("openai", SSE, b"data: 7\n\n"),
    ("openai", SSE, sse({"choices": [1]})),
    ("openai", SSE, sse({"choices": {"delta": {}}})),
    ("openai", SSE, sse({"choices": [{"delta": []}]})),
    ("openai", SSE, sse({"choices": [{"delta": {"content": {}}}]})),
    ("openai", SSE, sse({"choices": [{"delta": {"content": ["center"]}}]})),
    ("openai", SSE, b"data: {bad json\n\n"),
    ("openai", SSE, sse({"error": "boom"})),
    ("ollama", JSON, b"[]"),
    ("ollama", JSON, b'{"message": []}'),
    ("ollama", JSON, b'{"message": {"content": 1}}'),
    ("ollama", JSON, b'{"error": "model not found"}'),
    ("ollama", NDJSON, b"[]\n"),
    ("ollama", NDJSON, b'{"message": "center"}\n'),
    ("ollama", NDJSON, b'{"message": {"content": "a", "thinking": []}}\n[1]\n'),
    ("ollama", NDJSON, b"{not json\n"),
]


@pytest.fixture(scope="module")
def server():
    with ReplayServer() as srv:
        yield srv


def _ask(server: ReplayServer, name: str, replies: list[ScriptedReply], n: int, **options):  # noqa: ANN003, ANN202
    server.set_replies(replies)
    url = server.openai_url if name == "openai" else server.url
    with make_backend(name, url=url, timeout_s=options.pop("timeout_s", 2.0), **options) as b:
        return [b.query(REQUEST) for _ in range(n)]


@pytest.mark.parametrize("index", range(len(MALFORMED)))
def test_every_malformed_payload_shape_is_an_error_reply(server, index: int) -> None:  # noqa: ANN001
    name, content_type, body = MALFORMED[index]
    scripted = ScriptedReply(raw_body=body, raw_content_type=content_type)
    (reply,) = _ask(server, name, [scripted], 1, stream=content_type != JSON)
    assert not reply.ok and reply.text is None, reply
    assert reply.error and ("malformed" in reply.error or "server error" in reply.error), reply


def test_seeded_payload_mutations_over_http_never_raise(server) -> None:  # noqa: ANN001
    rng = random.Random(7)
    cases = payload_mutations(rng, 1200)
    for name in ("openai", "ollama"):
        mine = [c for c in cases if c[0] == name]
        for stream in (True, False):
            part = mine[stream::2]
            scripted = [ScriptedReply(raw_body=b, raw_content_type=t) for _, t, b in part]
            replies = _ask(server, name, scripted, len(scripted), stream=stream)
            for (_, _, body), reply in zip(part, replies, strict=True):
                assert reply.ok == (reply.error is None), (body, reply)
                assert reply.ok or reply.error, (body, reply)
                assert reply.text is None or isinstance(reply.text, str), (body, reply)
                assert isinstance(reply.server_timings, dict)
                _check_contract(parse_reply(reply.text, G3))  # and the parser after it


def test_an_oversized_body_is_cut_not_read_whole(server) -> None:  # noqa: ANN001
    huge = json.dumps(openai_whole("x" * (2 << 20))).encode()  # 2 MB, twice the bound
    (reply,) = _ask(server, "openai", [ScriptedReply(raw_body=huge)], 1, stream=False)
    assert not reply.ok and "longer than" in reply.error


@pytest.mark.parametrize(
    "name, content_type, body",
    [
        ("openai", JSON, json.dumps(openai_whole()).encode()),  # a plain JSON body
        ("openai", SSE, sse({"choices": [{"delta": {"content": GOOD_REPLY}}]})),
        ("openai", SSE, b"data: " + b" " * 400),  # a line that never ends
        ("ollama", JSON, json.dumps({"message": {"content": GOOD_REPLY}}).encode()),
    ],
    ids=["json", "sse", "sse-unended-line", "ollama-json"],
)
def test_a_trickled_body_is_cut_at_the_whole_query_deadline(
    server,  # noqa: ANN001
    name: str,
    content_type: str,
    body: bytes,
) -> None:
    # A byte every 50 ms: each wait for bytes is short, the whole body takes seconds.
    trickle = ScriptedReply(raw_body=body, raw_content_type=content_type, trickle_bytes=1,
                            token_delay_s=0.05)  # fmt: skip
    t0 = time.perf_counter()
    (reply,) = _ask(server, name, [trickle], 1, timeout_s=0.5, stream=content_type != JSON)
    waited = time.perf_counter() - t0
    assert len(body) * 0.05 > 3.0  # the whole body would take longer than 3 s
    assert not reply.ok and "timeout after 0.5 s" in reply.error, reply
    assert waited < 0.5 + 0.4, waited  # the deadline plus encoding and thread start-up


def test_bench_faults_runs_the_campaigns_and_reports_findings(tmp_path) -> None:
    out = tmp_path / "faults.json"
    argv = ["bench", "faults", "--fuzz", "--inputs", "60", "--campaigns", "parse,http"]
    assert cli.main([*argv, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    parse, http = report["campaigns"]["parse"], report["campaigns"]["http"]
    assert parse["inputs"] == 60 and parse["findings"] == 0 and parse["parse_max_ms"] > 0
    assert http["inputs"] == 60 and http["findings"] == 0
    assert http.get("text", 0) + http.get("error", 0) == 60 and http["error"] > 0
    assert cli.main(["bench", "faults", "--inputs", "5"]) == 2  # --fuzz is required
