"""VLM backends over HTTP (httpx): OpenAI-compatible chat completions and Ollama's /api/chat.

``openai`` speaks ``POST {url}/chat/completions`` as llama.cpp's llama-server, vLLM and any
OpenAI-compatible server do: the frame goes as a base64 JPEG data URI in an ``image_url`` part;
with ``stream=True`` the reply arrives as server-sent events, which is what lets us time the first
token (TTFT: vision encoding + prompt prefill, 0.60 s of the paper's 0.79 s median on the Orin NX)
separately from the total. ``ollama`` speaks ``POST {url}/api/chat`` (base64 ``images``, NDJSON
streaming, JSON-schema ``format``).

Failures (refused connection, timeout, HTTP errors, malformed bodies of any shape) come back as a
reply with an ``error``, never as an exception: the supervisor then simply gets no goal. One
deadline, ``timeout_s`` from the moment the request is sent, covers the whole query: connecting,
waiting, reading the body (a server trickling bytes is cut at the deadline) and decoding it. The
exchange runs on a worker thread and the caller waits for it until the deadline at most, so no
stall anywhere in httpx or the socket can hold the caller longer. Bodies are bounded
(``http_exchange.MAX_BODY_BYTES``).
"""

from __future__ import annotations

import abc
import dataclasses
import json
import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any

import httpx

from jaxfly.grounding.backend_types import Backend, BackendReply, GroundingRequest
from jaxfly.grounding.http_exchange import (
    MAX_BODY_BYTES,
    MAX_ERROR_BODY_BYTES,
    Deadline,
    Exchange,
    failure_reply,
    json_object,
    json_text,
    scalar_timings,
)
from jaxfly.grounding.imageio import jpeg_base64
from jaxfly.grounding.prompt import build_prompt, gbnf_grammar, response_schema

STRUCTURED_MODES = ("json_schema", "grammar", "none")


@dataclasses.dataclass(frozen=True)
class OpenAIConfig:
    """Settings of the ``openai`` backend.

    Attributes:
        url: base URL including ``/v1`` (llama-server: ``http://HOST:8080/v1``).
        model: model name sent in the body (llama-server accepts any; vLLM needs the served name).
        api_key: sent as ``Authorization: Bearer``; None sends no header.
        timeout_s: deadline of the whole query from sending it (connect, wait, body, decoding),
            also the limit of each wait for bytes [s].
        connect_timeout_s: limit on opening the connection [s].
        stream: stream the reply (needed for TTFT).
        max_tokens: reply budget; the contract needs ~20 tokens.
        temperature: 0 for reproducible answers.
        structured: ``json_schema`` (``response_format``: llama.cpp, vLLM), ``grammar`` (GBNF:
            llama.cpp only) or ``none``.
        disable_thinking: send ``chat_template_kwargs.enable_thinking = false`` (Qwen3.x).
        jpeg_quality: JPEG quality of the frame.
        image_max_side: downscale the frame so its long side is at most this (None: as is).
        extra_body: more fields merged into the request body.
    """

    url: str = "http://127.0.0.1:8080/v1"
    model: str = "qwen"
    api_key: str | None = None
    timeout_s: float = 10.0
    connect_timeout_s: float = 2.0
    stream: bool = True
    max_tokens: int = 32
    temperature: float = 0.0
    structured: str = "json_schema"
    disable_thinking: bool = True
    jpeg_quality: int = 90
    image_max_side: int | None = None
    extra_body: Mapping = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_common(self.url, self.timeout_s, self.connect_timeout_s, self.max_tokens)
        if self.structured not in STRUCTURED_MODES:
            raise ValueError(f"structured={self.structured!r}; choose one of {STRUCTURED_MODES}")


@dataclasses.dataclass(frozen=True)
class OllamaConfig:
    """Settings of the ``ollama`` backend (fields as in OpenAIConfig where shared).

    Attributes:
        url: the Ollama daemon, ``http://HOST:11434``.
        model: an Ollama model tag with vision, e.g. ``qwen2.5vl:3b``.
        structured: send the JSON schema as ``format``.
        think: Ollama's ``think`` flag (None: not sent; only thinking models accept True).
    """

    url: str = "http://127.0.0.1:11434"
    model: str = "qwen2.5vl:3b"
    timeout_s: float = 10.0
    connect_timeout_s: float = 2.0
    stream: bool = True
    max_tokens: int = 32
    temperature: float = 0.0
    structured: bool = True
    think: bool | None = None
    jpeg_quality: int = 90
    image_max_side: int | None = None

    def __post_init__(self) -> None:
        _check_common(self.url, self.timeout_s, self.connect_timeout_s, self.max_tokens)


def _check_common(url: str, timeout_s: float, connect_timeout_s: float, max_tokens: int) -> None:
    if not url.startswith(("http://", "https://")):
        raise ValueError(f"backend url {url!r} must start with http:// or https://")
    if not (timeout_s > 0 and connect_timeout_s > 0):
        raise ValueError("timeouts must be positive seconds")
    if max_tokens < 1:
        raise ValueError(f"max_tokens must be >= 1, got {max_tokens}")


class _HTTPBackend(Backend):
    """Shared plumbing: one httpx client, the deadline, timing, error mapping."""

    def __init__(
        self, config: OpenAIConfig | OllamaConfig, client: httpx.Client | None = None
    ) -> None:
        self.config = config
        # trust_env=False: a proxy from the environment must never sit between us and a VLM
        # server on loopback or the onboard network.
        self._client = client or httpx.Client(
            timeout=httpx.Timeout(config.timeout_s, connect=config.connect_timeout_s),
            trust_env=False,
        )
        self._owns_client = client is None

    def close(self) -> None:
        """Closes the HTTP client if this backend created it."""
        if self._owns_client:
            self._client.close()

    @abc.abstractmethod
    def _endpoint(self) -> str:
        """The URL the query is posted to."""

    @abc.abstractmethod
    def _body(self, request: GroundingRequest, image_b64: str) -> dict:
        """The JSON body of the query."""

    def _headers(self) -> dict:
        return {}

    @abc.abstractmethod
    def _read_stream(self, lines: Iterator[str], t_send: float) -> tuple[str, float | None, dict]:
        """Reads a streamed reply: (text, TTFT, server timings); ValueError if malformed."""

    @abc.abstractmethod
    def _read_whole(self, payload: Any) -> tuple[str, dict]:
        """Reads a non-streamed reply: (text, server timings); ValueError if malformed."""

    def query(self, request: GroundingRequest) -> BackendReply:
        """Sends one grounding query and returns its text and timings (never raises).

        The reply comes by ``timeout_s`` after sending at the latest, whatever the server does.
        """
        cfg = self.config
        t0 = time.perf_counter()
        body = self._body(request, jpeg_base64(request.image, cfg.jpeg_quality, cfg.image_max_side))
        t_send = time.perf_counter()
        exchange = Exchange(deadline=t_send + cfg.timeout_s)
        worker = threading.Thread(
            target=self._run, args=(exchange, body, t_send), name=f"jaxfly-{self.name}", daemon=True
        )
        worker.start()
        worker.join(timeout=cfg.timeout_s)
        reply = exchange.reply
        if worker.is_alive() or reply is None:
            exchange.abandon()  # the worker ends at its next byte or its read timeout
            reply = failure_reply(Deadline(), cfg.timeout_s, time.perf_counter() - t_send)
        return dataclasses.replace(reply, encode_s=t_send - t0)

    def _run(self, exchange: Exchange, body: dict, t_send: float) -> None:
        """The worker: the exchange, every failure of it turned into an error reply."""
        try:
            reply = self._exchange(exchange, body, t_send)
        except Exception as err:  # noqa: BLE001 - the contract: failures are replies
            reply = failure_reply(err, self.config.timeout_s, time.perf_counter() - t_send)
        exchange.reply = reply

    def _exchange(self, exchange: Exchange, body: dict, t_send: float) -> BackendReply:
        cfg = self.config
        with self._client.stream(
            "POST", self._endpoint(), json=body, headers=self._headers()
        ) as response:
            exchange.response = response
            status = response.status_code
            if status >= 400:
                raw = exchange.body(response, limit=MAX_BODY_BYTES)[:MAX_ERROR_BODY_BYTES]
                return BackendReply(
                    text=None,
                    error=f"HTTP {status}: {raw.decode('utf-8', 'replace')[:300]}",
                    total_s=time.perf_counter() - t_send,
                    http_status=status,
                )
            # A server may ignore "stream" and answer one JSON document; read that as such.
            content_type = response.headers.get("content-type", "")
            streamed = not content_type.startswith("application/json")
            if cfg.stream and streamed:
                text, ttft, timings = self._read_stream(exchange.lines(response), t_send)
            else:
                payload = json.loads(exchange.body(response))
                (text, timings), ttft = self._read_whole(payload), None
            if time.perf_counter() > exchange.deadline:
                raise Deadline  # decoding is inside the deadline too
            return BackendReply(
                text=text,
                ttft_s=ttft,
                total_s=time.perf_counter() - t_send,
                http_status=status,
                server_timings=timings,
            )


class OpenAIBackend(_HTTPBackend):
    """Any OpenAI-compatible ``/v1/chat/completions`` server (llama-server, vLLM, ...)."""

    name = "openai"

    def _endpoint(self) -> str:
        return self.config.url.rstrip("/") + "/chat/completions"

    def _headers(self) -> dict:
        return {"Authorization": f"Bearer {self.config.api_key}"} if self.config.api_key else {}

    def _body(self, request: GroundingRequest, image_b64: str) -> dict:
        cfg = self.config
        content = [
            {"type": "image_url", "image_url": {"url": "data:image/jpeg;base64," + image_b64}},
            {"type": "text", "text": build_prompt(request.instruction, request.grid)},
        ]
        body = {
            "model": cfg.model,
            "messages": [{"role": "user", "content": content}],
            "max_tokens": cfg.max_tokens,
            "temperature": cfg.temperature,
            "stream": cfg.stream,
        }
        if cfg.stream:
            body["stream_options"] = {"include_usage": True}
        if cfg.structured == "json_schema":
            # The OpenAI form; llama-server reads response_format.json_schema.schema, vLLM too.
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {
                    "name": "grid_region",
                    "strict": True,
                    "schema": response_schema(request.grid),
                },
            }
        elif cfg.structured == "grammar":
            body["grammar"] = gbnf_grammar(request.grid)
        if cfg.disable_thinking:
            body["chat_template_kwargs"] = {"enable_thinking": False}
        body.update(cfg.extra_body)
        return body

    def _read_stream(self, lines: Iterator[str], t_send: float) -> tuple[str, float | None, dict]:
        parts, ttft, timings = [], None, {}
        for line in lines:
            now = time.perf_counter()
            if not line.startswith("data:"):
                continue  # SSE comments, event names and keep-alives
            data = line[len("data:") :].strip()
            if data == "[DONE]":
                break
            chunk = json_object(json.loads(data), "a stream event")
            if "error" in chunk:
                raise ValueError(f"server error in stream: {str(chunk['error'])[:200]}")
            choices = chunk.get("choices", [])  # the usage event has none
            if not isinstance(choices, list):
                raise ValueError(f"choices is {type(choices).__name__}, not a list")
            for choice in choices:
                delta = json_object(choice, "a choice").get("delta")
                delta = json_object(delta, "a delta", optional=True)
                piece = json_text(delta.get("content"), "delta content")
                if ttft is None and (piece or delta.get("reasoning_content")):
                    ttft = now - t_send
                parts.append(piece)
            timings = scalar_timings(chunk.get("timings")) or timings
        return "".join(parts), ttft, timings

    def _read_whole(self, payload: Any) -> tuple[str, dict]:
        payload = json_object(payload, "the response")
        if "error" in payload:
            raise ValueError(f"server error: {str(payload['error'])[:200]}")
        choices = payload.get("choices")
        if not isinstance(choices, list) or not choices:
            raise ValueError(f"no choices in the response (choices: {str(choices)[:80]})")
        message = json_object(choices[0], "a choice").get("message")
        message = json_object(message, "the choice's message")
        text = json_text(message.get("content"), "message content")
        return text, scalar_timings(payload.get("timings"))


class OllamaBackend(_HTTPBackend):
    """An Ollama daemon's native ``/api/chat``."""

    name = "ollama"

    def _endpoint(self) -> str:
        return self.config.url.rstrip("/") + "/api/chat"

    def _body(self, request: GroundingRequest, image_b64: str) -> dict:
        cfg = self.config
        body = {
            "model": cfg.model,
            "messages": [
                {
                    "role": "user",
                    "content": build_prompt(request.instruction, request.grid),
                    "images": [image_b64],
                }
            ],
            "stream": cfg.stream,
            "options": {"temperature": cfg.temperature, "num_predict": cfg.max_tokens},
        }
        if cfg.structured:
            body["format"] = response_schema(request.grid)
        if cfg.think is not None:
            body["think"] = cfg.think
        return body

    @staticmethod
    def _durations(payload: dict) -> dict:
        """Ollama's nanosecond durations in seconds, plus the token counts."""
        keys = ("total_duration", "load_duration", "prompt_eval_duration", "eval_duration")
        number = (int, float)
        out = {
            k.replace("_duration", "_s"): payload[k] / 1e9
            for k in keys
            if isinstance(payload.get(k), number) and not isinstance(payload.get(k), bool)
        }
        counts = ("prompt_eval_count", "eval_count")
        out.update({k: payload[k] for k in counts if isinstance(payload.get(k), number)})
        return out

    @staticmethod
    def _content(chunk: dict) -> tuple[str, bool]:
        """A chunk's message content, and whether it carried any thinking."""
        message = json_object(chunk.get("message"), "the message", optional=True)
        return json_text(message.get("content"), "message content"), bool(message.get("thinking"))

    def _read_stream(self, lines: Iterator[str], t_send: float) -> tuple[str, float | None, dict]:
        parts, ttft, timings = [], None, {}
        for line in lines:
            now = time.perf_counter()
            if not line.strip():
                continue
            chunk = json_object(json.loads(line), "a stream line")
            if "error" in chunk:
                raise ValueError(f"server error in stream: {str(chunk['error'])[:200]}")
            piece, thinking = self._content(chunk)
            if ttft is None and (piece or thinking):
                ttft = now - t_send
            parts.append(piece)
            if chunk.get("done"):
                timings = self._durations(chunk)
                break
        return "".join(parts), ttft, timings

    def _read_whole(self, payload: Any) -> tuple[str, dict]:
        payload = json_object(payload, "the response")
        if "error" in payload:
            raise ValueError(f"server error: {str(payload['error'])[:200]}")
        return self._content(payload)[0], self._durations(payload)
