"""VLM backends over HTTP (httpx): OpenAI-compatible chat completions and Ollama's /api/chat.

``openai`` speaks ``POST {url}/chat/completions`` as llama.cpp's llama-server, vLLM and any
OpenAI-compatible server do: the frame goes as a base64 JPEG data URI in an ``image_url`` part;
with ``stream=True`` the reply arrives as server-sent events, which is what lets us time the first
token (TTFT: vision encoding + prompt prefill, 0.60 s of the paper's 0.79 s median on the Orin NX)
separately from the total. ``ollama`` speaks ``POST {url}/api/chat`` (base64 ``images``, NDJSON
streaming, JSON-schema ``format``).

Failures (refused connection, timeout, HTTP errors, malformed bodies) come back as a reply with an
``error``, never as an exception: the supervisor then simply gets no goal.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import time
from collections.abc import Iterator, Mapping

import httpx

from jaxfly.grounding.backend_types import Backend, BackendReply, GroundingRequest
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
        timeout_s: limit on the whole query, also each wait for bytes [s].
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


class _Deadline(Exception):
    """The whole-query time limit passed while bytes were still trickling in."""


def _failure(err: Exception, timeout_s: float, total_s: float, encode_s: float) -> BackendReply:
    """Maps an httpx or decoding failure to an error reply."""
    if isinstance(err, httpx.ConnectError):
        message = f"connection failed: {err}"
    elif isinstance(err, httpx.TimeoutException | _Deadline):
        message = f"timeout after {timeout_s:g} s"
    elif isinstance(err, ValueError):  # json.JSONDecodeError and malformed payload shapes
        message = f"malformed response: {err}"
    else:
        message = f"{type(err).__name__}: {err}"
    return BackendReply(text=None, error=message, total_s=total_s, encode_s=encode_s)


class _HTTPBackend(Backend):
    """Shared plumbing: one httpx client, timing, error mapping."""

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
        """Reads a streamed reply: (text, TTFT, server timings)."""

    @abc.abstractmethod
    def _read_whole(self, payload: dict) -> tuple[str, dict]:
        """Reads a non-streamed reply: (text, server timings)."""

    def query(self, request: GroundingRequest) -> BackendReply:
        """Sends one grounding query and returns its text and timings (never raises)."""
        cfg = self.config
        t0 = time.perf_counter()
        body = self._body(request, jpeg_base64(request.image, cfg.jpeg_quality, cfg.image_max_side))
        t_send = time.perf_counter()
        encode_s = t_send - t0
        try:
            with self._client.stream(
                "POST", self._endpoint(), json=body, headers=self._headers()
            ) as response:
                if response.status_code >= 400:
                    response.read()
                    return BackendReply(
                        text=None,
                        error=f"HTTP {response.status_code}: {response.text[:300]}",
                        total_s=time.perf_counter() - t_send,
                        encode_s=encode_s,
                        http_status=response.status_code,
                    )
                # A server may ignore "stream" and answer one JSON document; read that as such.
                content_type = response.headers.get("content-type", "")
                streamed = not content_type.startswith("application/json")
                if cfg.stream and streamed:
                    text, ttft, timings = self._read_stream(response.iter_lines(), t_send)
                else:
                    response.read()
                    (text, timings), ttft = self._read_whole(response.json()), None
                return BackendReply(
                    text=text,
                    ttft_s=ttft,
                    total_s=time.perf_counter() - t_send,
                    encode_s=encode_s,
                    http_status=response.status_code,
                    server_timings=timings,
                )
        except (httpx.HTTPError, _Deadline, ValueError, KeyError, TypeError) as err:
            return _failure(err, cfg.timeout_s, time.perf_counter() - t_send, encode_s)

    def _check_deadline(self, t_send: float) -> float:
        now = time.perf_counter()
        if now - t_send > self.config.timeout_s:
            raise _Deadline
        return now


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
            now = self._check_deadline(t_send)
            if not line.startswith("data:"):
                continue  # SSE comments, event names and keep-alives
            data = line[len("data:") :].strip()
            if data == "[DONE]":
                break
            chunk = json.loads(data)
            if "error" in chunk:
                raise ValueError(f"server error in stream: {str(chunk['error'])[:200]}")
            for choice in chunk.get("choices") or []:
                delta = choice.get("delta") or {}
                piece = delta.get("content") or ""
                if ttft is None and (piece or delta.get("reasoning_content")):
                    ttft = now - t_send
                parts.append(piece)
            timings = chunk.get("timings") or timings
        return "".join(parts), ttft, dict(timings)

    def _read_whole(self, payload: dict) -> tuple[str, dict]:
        message = payload["choices"][0]["message"]
        return message.get("content") or "", dict(payload.get("timings") or {})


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
        out = {
            k.replace("_duration", "_s"): payload[k] / 1e9
            for k in keys
            if isinstance(payload.get(k), int | float)
        }
        out.update({k: payload[k] for k in ("prompt_eval_count", "eval_count") if k in payload})
        return out

    def _read_stream(self, lines: Iterator[str], t_send: float) -> tuple[str, float | None, dict]:
        parts, ttft, timings = [], None, {}
        for line in lines:
            now = self._check_deadline(t_send)
            if not line.strip():
                continue
            chunk = json.loads(line)
            if "error" in chunk:
                raise ValueError(f"server error in stream: {str(chunk['error'])[:200]}")
            message = chunk.get("message") or {}
            piece = message.get("content") or ""
            if ttft is None and (piece or message.get("thinking")):
                ttft = now - t_send
            parts.append(piece)
            if chunk.get("done"):
                timings = self._durations(chunk)
                break
        return "".join(parts), ttft, timings

    def _read_whole(self, payload: dict) -> tuple[str, dict]:
        if "error" in payload:
            raise ValueError(f"server error: {str(payload['error'])[:200]}")
        return (payload.get("message") or {}).get("content") or "", self._durations(payload)
