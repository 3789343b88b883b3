"""Backends over real HTTP on loopback, the oracle's noise model, and the whole pipeline."""

from __future__ import annotations

import base64
import json

import cv2
import httpx
import numpy as np
import pytest

from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import (
    MALFORMED_ORACLE_REPLY,
    make_backend,
    make_config,
    oracle_key,
)
from jaxfly.grounding.grid import GRID_MODES, cell_names
from jaxfly.grounding.oracle import OracleParams, cell_pixel_counts, true_cell
from jaxfly.grounding.pipeline import ground_once
from jaxfly.grounding.project import make_projection_params
from jaxfly.grounding.prompt import gbnf_grammar, response_schema
from jaxfly.grounding.replay_server import GOOD_REPLY, ReplayServer, ScriptedReply, closed_port
from jaxfly.world.camera import d435i_colour, make_camera_pose
from tests.grounding_fixtures import bin_frame

G3 = GRID_MODES["3x3"]
IMAGE = np.random.default_rng(0).integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
REQUEST = GroundingRequest(image=IMAGE, instruction="go to the trash bin")


@pytest.fixture(scope="module")
def server():
    with ReplayServer() as srv:
        yield srv


def _query(name, server, replies, **options):
    server.set_replies(replies)
    url = server.openai_url if name == "openai" else server.url
    with make_backend(name, url=url, **options) as backend:
        return backend.query(REQUEST)


@pytest.mark.parametrize("name", ["openai", "ollama"])
@pytest.mark.parametrize("stream", [True, False])
def test_good_reply(server, name, stream):
    reply = _query(name, server, [ScriptedReply(content=GOOD_REPLY)], stream=stream)
    assert reply.ok and reply.text == GOOD_REPLY and reply.http_status == 200
    assert (reply.ttft_s is not None) == stream
    assert reply.encode_s > 0 and reply.total_s > 0 and reply.server_timings
    assert server.requests[-1]["path"] == (
        "/v1/chat/completions" if name == "openai" else "/api/chat"
    )


@pytest.mark.parametrize("name", ["openai", "ollama"])
def test_streaming_times_first_token_and_total(server, name):
    # 40 characters in 4-character pieces: 0.2 s "prefill", then 9 gaps of 0.02 s "decoding".
    slow = ScriptedReply(
        content='{"region": "top-left", "confidence": 0.5}'[:40],
        delay_s=0.2,
        token_delay_s=0.02,
        chunk_chars=4,
    )
    reply = _query(name, server, [slow])
    assert reply.ok and reply.text == slow.content
    assert 0.2 <= reply.ttft_s < reply.total_s
    assert reply.total_s >= 0.2 + 9 * 0.02
    assert reply.total_s - reply.ttft_s >= 9 * 0.02 * 0.9


@pytest.mark.parametrize("name", ["openai", "ollama"])
def test_malformed_reply_reaches_the_parser_and_fails_there(server, name):
    server.set_replies([ScriptedReply(content="I think it is on the left.")])
    depth = np.full(IMAGE.shape[:2], 2.0, np.float32)

    with make_backend(name, url=server.openai_url if name == "openai" else server.url) as b:
        result = ground_once(
            b,
            REQUEST,
            depth,
            d435i_colour(64, 48),
            make_camera_pose(),
            make_projection_params(),
            t=1.0,
        )
    assert (result.stage, result.valid, result.goal) == ("parse", False, None)
    assert "no region" in result.reason


@pytest.mark.parametrize("name", ["openai", "ollama"])
def test_http_500_is_an_error_not_an_exception(server, name):
    reply = _query(name, server, [ScriptedReply(status=500)])
    assert not reply.ok and reply.http_status == 500 and reply.error.startswith("HTTP 500")


@pytest.mark.parametrize("name", ["openai", "ollama"])
def test_slow_server_times_out(server, name):
    reply = _query(name, server, [ScriptedReply(delay_s=2.0)], timeout_s=0.3)
    assert not reply.ok and "timeout" in reply.error and reply.total_s < 1.5


def test_trickling_stream_hits_the_whole_query_deadline(server):
    trickle = ScriptedReply(content=GOOD_REPLY, token_delay_s=0.15, chunk_chars=2)
    reply = _query("openai", server, [trickle], timeout_s=0.5)
    assert not reply.ok and "timeout" in reply.error and reply.total_s < 1.0


@pytest.mark.parametrize("name", ["openai", "ollama"])
def test_refused_connection(name):
    with make_backend(name, url=f"http://127.0.0.1:{closed_port()}") as backend:
        reply = backend.query(REQUEST)
    assert not reply.ok and reply.error.startswith("connection failed")


def test_dropped_connection(server):
    reply = _query("openai", server, [ScriptedReply(drop_connection=True)])
    assert not reply.ok and reply.error


def test_openai_request_speaks_the_protocol(server):
    _query("openai", server, [ScriptedReply()], api_key="secret", image_max_side=32, model="q")
    request = server.requests[-1]
    body = request["body"]
    assert request["headers"]["Authorization"] == "Bearer secret"
    assert body["model"] == "q" and body["stream"] is True
    assert body["stream_options"] == {"include_usage": True}
    assert body["chat_template_kwargs"] == {"enable_thinking": False}
    assert body["response_format"]["type"] == "json_schema"
    assert body["response_format"]["json_schema"]["schema"] == response_schema(G3)
    image_part, text_part = body["messages"][0]["content"]
    assert text_part["type"] == "text" and "go to the trash bin" in text_part["text"]
    url = image_part["image_url"]["url"]
    assert url.startswith("data:image/jpeg;base64,")
    jpeg = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), 1)
    assert jpeg.shape == (24, 32, 3)  # long side downscaled to 32


def test_openai_grammar_and_unconstrained_modes(server):
    _query("openai", server, [ScriptedReply()], structured="grammar", disable_thinking=False)
    body = server.requests[-1]["body"]
    assert body["grammar"] == gbnf_grammar(G3) and "response_format" not in body
    assert "chat_template_kwargs" not in body
    _query("openai", server, [ScriptedReply()], structured="none", extra_body={"seed": 3})
    body = server.requests[-1]["body"]
    assert "grammar" not in body and "response_format" not in body and body["seed"] == 3


def test_ollama_request_speaks_the_protocol(server):
    _query("ollama", server, [ScriptedReply()], model="qwen2.5vl:3b", think=False)
    body = server.requests[-1]["body"]
    assert body["model"] == "qwen2.5vl:3b" and body["format"] == response_schema(G3)
    assert body["think"] is False and body["options"]["temperature"] == 0.0
    image = base64.b64decode(body["messages"][0]["images"][0])
    assert image[:3] == b"\xff\xd8\xff"


def test_replay_server_rejects_what_a_real_server_rejects(server):
    png = base64.b64encode(cv2.imencode(".png", IMAGE)[1].tobytes()).decode()
    bad = {
        "model": "m",
        "messages": [
            {
                "role": "user",
                "content": [
                    {"type": "image_url", "image_url": {"url": "data:image/png;base64," + png}}
                ],
            }
        ],
    }
    with httpx.Client(trust_env=False) as client:
        assert client.post(server.openai_url + "/chat/completions", json=bad).status_code == 400
        assert client.post(server.openai_url + "/chat/completions", json={}).status_code == 400
        assert client.post(server.url + "/api/chat", json={"messages": []}).status_code == 400
        assert client.get(server.openai_url + "/models").json()["data"][0]["id"] == "replay"
        assert client.get(server.url + "/nope").status_code == 404


def test_unknown_backend_and_options_are_user_errors():
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("gemini")
    with pytest.raises(ValueError, match="no option"):
        make_config("openai", temprature=0.0)
    with pytest.raises(ValueError, match="http"):
        make_config("openai", url="localhost:8080")
    with pytest.raises(ValueError, match="structured"):
        make_config("openai", structured="regex")


# --- oracle ----------------------------------------------------------------------------------
def test_cell_pixel_counts_match_a_loop():
    mask = np.random.default_rng(3).random((48, 64)) < 0.2
    counts = np.asarray(cell_pixel_counts(mask, G3))
    expected = np.zeros(9)
    for v, u in zip(*np.nonzero(mask), strict=True):
        expected[int((v + 0.5) * 3 // 48) * 3 + int((u + 0.5) * 3 // 64)] += 1
    np.testing.assert_array_equal(counts, expected)
    cell, present = true_cell(np.zeros((48, 64), bool), G3)
    assert not bool(present)


# The noise model's rates, neighbours and confidences: tests/test_grounding_oracle.py.


def test_oracle_backend_answers_in_the_contract_from_the_segmentation():
    rgb, depth, label, intr, pose = bin_frame()
    request = GroundingRequest(
        image=rgb, instruction="go to the trash bin", segmentation=label == 0, key=oracle_key(0, 0)
    )
    expected, present = true_cell(label == 0, G3)
    sure = OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
    with make_backend("oracle", params=sure) as backend:
        result = ground_once(backend, request, depth, intr, pose, make_projection_params(), t=0.0)
    assert bool(present) and result.valid and result.cell == int(expected)
    assert json.loads(result.text)["region"] == cell_names(G3)[int(expected)]
    # The goal is on the bin: within its radius (+ the cell-centre ray's offset) of its centre.
    assert np.hypot(result.goal[0] - 2.5, result.goal[1]) < 0.45
    with make_backend("oracle", params=OracleParams(p_malformed=1.0)) as backend:
        reply = backend.query(request)
    assert reply.text == MALFORMED_ORACLE_REPLY
    with pytest.raises(ValueError, match="segmentation"):
        make_backend("oracle").query(REQUEST)


def test_pipeline_over_http_end_to_end(server):
    rgb, depth, label, intr, pose = bin_frame()
    cell, _ = true_cell(label == 0, G3)
    reply = json.dumps({"region": cell_names(G3)[int(cell)], "confidence": 0.8})
    server.set_replies([ScriptedReply(content=reply)])
    request = GroundingRequest(image=rgb, instruction="go to the trash bin")
    with make_backend("openai", url=server.openai_url) as backend:
        result = ground_once(backend, request, depth, intr, pose, make_projection_params(), t=3.0)
    assert result.valid and result.stage == "ok" and result.t == 3.0
    assert np.hypot(result.goal[0] - 2.5, result.goal[1]) < 0.45
    assert abs(result.goal[2] - 1.0) <= 0.3 + 1e-6  # inside the altitude band
    assert set(result.timings) >= {"encode", "ttft", "total", "parse", "project"}
    json.dumps(result.to_dict())
    with pytest.raises(ValueError, match="depth shape"):
        ground_once(backend, request, depth[:10], intr, pose, make_projection_params())
