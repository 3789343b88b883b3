r"""A loopback VLM server that replays scripted replies over the real protocols.

It speaks OpenAI chat completions (``POST /v1/chat/completions``, JSON or server-sent events with
``data: [DONE]``, as llama-server and vLLM do, including llama.cpp's ``timings``), Ollama's
``POST /api/chat`` (JSON or NDJSON streaming) and the discovery endpoints ``GET /v1/models``,
``GET /health`` and ``GET /api/tags``, over HTTP/1.1 with chunked streams. It checks each request
like a real server would (messages present, the frame a base64 JPEG) and answers 400 otherwise.
Each request consumes the next ``ScriptedReply``: good or malformed text, slow prefill or decode,
HTTP errors, a dropped connection, a body of any shape sent verbatim (``raw_body``), or a body
trickled a few bytes at a time (``trickle_bytes``). Use it in tests, or to run the stack without
weights::

    python -m jaxfly.grounding.replay_server --port 8080 \\
        --reply '{"region": "center", "confidence": 0.9}' --delay 0.6
"""

from __future__ import annotations

import argparse
import base64
import binascii
import dataclasses
import json
import signal
import socket
import threading
import time
from collections.abc import Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

GOOD_REPLY = '{"region": "center", "confidence": 0.9}'


@dataclasses.dataclass(frozen=True)
class ScriptedReply:
    """One scripted answer.

    Attributes:
        content: the assistant's text.
        status: HTTP status; >= 400 answers with the protocol's error body instead.
        delay_s: wait before the response starts (emulates vision encoding + prefill, i.e. TTFT).
        token_delay_s: wait between streamed pieces (emulates decoding).
        chunk_chars: characters per streamed piece.
        drop_connection: close the socket without any response.
        raw_body: sent verbatim (with ``Content-Length`` and ``raw_content_type``) instead of the
            protocol's body: malformed payloads of every shape, for the clients' tests.
        raw_content_type: the Content-Type of ``raw_body``.
        trickle_bytes: when > 0, a whole (non-streamed or raw) body goes out this many bytes at a
            time, ``token_delay_s`` apart: a server that holds a client by trickling.
    """

    content: str = GOOD_REPLY
    status: int = 200
    delay_s: float = 0.0
    token_delay_s: float = 0.0
    chunk_chars: int = 4
    drop_connection: bool = False
    raw_body: bytes | None = None
    raw_content_type: str = "application/json"
    trickle_bytes: int = 0


def closed_port(host: str = "127.0.0.1") -> int:
    """A port on ``host`` that nothing listens on (connecting to it is refused)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def _is_jpeg_base64(text: object) -> bool:
    if not isinstance(text, str):
        return False
    try:
        return base64.b64decode(text, validate=True)[:3] == b"\xff\xd8\xff"
    except (binascii.Error, ValueError):
        return False


def _openai_request_problem(body: dict) -> str | None:
    """What a strict server would reject in a chat-completions body, or None."""
    messages = body.get("messages")
    if not isinstance(messages, list) or not messages:
        return "'messages' is required"
    for message in messages:
        content = message.get("content") if isinstance(message, dict) else None
        for part in content if isinstance(content, list) else []:
            if isinstance(part, dict) and part.get("type") == "image_url":
                url = (part.get("image_url") or {}).get("url", "")
                prefix = "data:image/jpeg;base64,"
                if not (url.startswith(prefix) and _is_jpeg_base64(url[len(prefix) :])):
                    return "image_url must be a base64 JPEG data URI"
    return None


def _ollama_request_problem(body: dict) -> str | None:
    messages = body.get("messages")
    if not isinstance(messages, list) or not messages or not body.get("model"):
        return "model and messages are required"
    for message in messages:
        for image in message.get("images") or [] if isinstance(message, dict) else []:
            if not _is_jpeg_base64(image):
                return "images must be base64 JPEG"
    return None


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    # Headers and body go out as separate writes; with Nagle's algorithm the body then waits for
    # the client's delayed ACK (~40 ms on Linux) on every non-streamed reply.
    disable_nagle_algorithm = True
    server: _Server

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - stdlib name
        """Silent: tests and the stack log what matters."""

    # -- plumbing -------------------------------------------------------------------------------
    def _send_json(self, status: int, payload: dict, reply: ScriptedReply | None = None) -> None:
        self._send_body(status, json.dumps(payload).encode(), "application/json", reply)

    def _send_body(
        self, status: int, data: bytes, content_type: str, reply: ScriptedReply | None = None
    ) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        step = reply.trickle_bytes if reply is not None else 0
        if step <= 0:
            self.wfile.write(data)
            return
        for i in range(0, len(data), step):
            if i and self.server.wait(reply.token_delay_s):
                return
            self.wfile.write(data[i : i + step])
            self.wfile.flush()

    def _start_chunked(self, content_type: str) -> None:
        self.send_response(200)
        self.send_header("Content-Type", content_type)
        self.send_header("Transfer-Encoding", "chunked")
        self.send_header("Cache-Control", "no-cache")
        self.end_headers()

    def _chunk(self, data: bytes) -> None:
        self.wfile.write(f"{len(data):x}\r\n".encode() + data + b"\r\n")
        self.wfile.flush()

    def _end_chunked(self) -> None:
        self.wfile.write(b"0\r\n\r\n")
        self.wfile.flush()

    def _read_body(self) -> dict | None:
        length = int(self.headers.get("Content-Length") or 0)
        try:
            body = json.loads(self.rfile.read(length) or b"null")
        except ValueError:
            return None
        return body if isinstance(body, dict) else None

    # -- routes ---------------------------------------------------------------------------------
    def do_GET(self) -> None:  # noqa: N802 - stdlib name
        """Discovery endpoints of llama-server/vLLM and Ollama."""
        model = self.server.model
        routes = {
            "/health": {"status": "ok"},
            "/v1/models": {"object": "list", "data": [{"id": model, "object": "model"}]},
            "/api/tags": {"models": [{"name": model, "model": model}]},
        }
        if self.path in routes:
            self._send_json(200, routes[self.path])
        else:
            self._send_json(404, {"error": {"code": 404, "message": "not found"}})

    def do_POST(self) -> None:  # noqa: N802 - stdlib name
        """Chat endpoints; each request consumes the next scripted reply."""
        body = self._read_body()
        if self.path not in ("/v1/chat/completions", "/api/chat"):
            self._send_json(404, {"error": {"code": 404, "message": "not found"}})
            return
        ollama = self.path == "/api/chat"
        if body is None:
            self._send_json(400, {"error": "request body is not a JSON object"})
            return
        problem = (_ollama_request_problem if ollama else _openai_request_problem)(body)
        if problem:
            self._send_json(
                400,
                {"error": problem}
                if ollama
                else {"error": {"code": 400, "message": problem, "type": "invalid_request_error"}},
            )
            return
        reply = self.server.take(self.path, body, dict(self.headers.items()))
        if reply.drop_connection:
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        if self.server.wait(reply.delay_s):
            return
        if reply.status >= 400:
            message = f"scripted error {reply.status}"
            error = (
                {"error": message}
                if ollama
                else {"error": {"code": reply.status, "message": message, "type": "server_error"}}
            )
            self._send_json(reply.status, error)
            return
        if reply.raw_body is not None:
            self._send_body(reply.status, reply.raw_body, reply.raw_content_type, reply)
            return
        stream = body.get("stream", ollama)  # Ollama streams unless told not to; OpenAI doesn't
        if ollama:
            self._ollama(reply, body, bool(stream))
        else:
            self._openai(reply, body, bool(stream))

    def _pieces(self, reply: ScriptedReply) -> list[str]:
        n = max(1, reply.chunk_chars)
        return [reply.content[i : i + n] for i in range(0, len(reply.content), n)] or [""]

    def _openai(self, reply: ScriptedReply, body: dict, stream: bool) -> None:
        model = body.get("model", self.server.model)
        t0 = time.perf_counter()
        pieces = self._pieces(reply)
        base = {"id": "chatcmpl-replay", "created": int(time.time()), "model": model}
        usage = {
            "prompt_tokens": 1,
            "completion_tokens": len(pieces),
            "total_tokens": 1 + len(pieces),
        }
        if not stream:
            if not reply.trickle_bytes and self.server.wait(reply.token_delay_s * len(pieces)):
                return
            message = {"role": "assistant", "content": reply.content}
            choice = {"index": 0, "message": message, "finish_reason": "stop"}
            self._send_json(
                200,
                {
                    **base,
                    "object": "chat.completion",
                    "choices": [choice],
                    "usage": usage,
                    "timings": self._timings(reply, pieces, t0),
                },
                reply,
            )
            return
        self._start_chunked("text/event-stream")

        def event(payload: dict) -> None:
            self._chunk(b"data: " + json.dumps(payload).encode() + b"\n\n")

        chunk = {**base, "object": "chat.completion.chunk"}
        event(
            {
                **chunk,
                "choices": [
                    {
                        "index": 0,
                        "delta": {"role": "assistant", "content": None},
                        "finish_reason": None,
                    }
                ],
            }
        )
        for i, piece in enumerate(pieces):
            if i and self.server.wait(reply.token_delay_s):
                return
            event(
                {
                    **chunk,
                    "choices": [{"index": 0, "delta": {"content": piece}, "finish_reason": None}],
                }
            )
        event(
            {
                **chunk,
                "choices": [{"index": 0, "delta": {}, "finish_reason": "stop"}],
                "timings": self._timings(reply, pieces, t0),
            }
        )
        if (body.get("stream_options") or {}).get("include_usage"):
            event({**chunk, "choices": [], "usage": usage})
        self._chunk(b"data: [DONE]\n\n")
        self._end_chunked()

    def _timings(self, reply: ScriptedReply, pieces: list[str], t0: float) -> dict:
        """llama.cpp-style timings of this (scripted) generation."""
        decode_ms = (time.perf_counter() - t0) * 1e3
        return {
            "prompt_n": 1,
            "prompt_ms": reply.delay_s * 1e3,
            "predicted_n": len(pieces),
            "predicted_ms": decode_ms,
        }

    def _ollama(self, reply: ScriptedReply, body: dict, stream: bool) -> None:
        model = body.get("model", self.server.model)
        t0 = time.perf_counter()
        pieces = self._pieces(reply)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

        def final() -> dict:
            eval_ns = int((time.perf_counter() - t0) * 1e9)
            prompt_ns = int(reply.delay_s * 1e9)
            return {
                "model": model,
                "created_at": stamp,
                "done": True,
                "done_reason": "stop",
                "total_duration": prompt_ns + eval_ns,
                "load_duration": 0,
                "prompt_eval_count": 1,
                "prompt_eval_duration": prompt_ns,
                "eval_count": len(pieces),
                "eval_duration": eval_ns,
            }

        if not stream:
            if not reply.trickle_bytes and self.server.wait(reply.token_delay_s * len(pieces)):
                return
            message = {"role": "assistant", "content": reply.content}
            self._send_json(200, {**final(), "message": message}, reply)
            return
        self._start_chunked("application/x-ndjson")
        for i, piece in enumerate(pieces):
            if i and self.server.wait(reply.token_delay_s):
                return
            line = {
                "model": model,
                "created_at": stamp,
                "message": {"role": "assistant", "content": piece},
                "done": False,
            }
            self._chunk(json.dumps(line).encode() + b"\n")
        done = {**final(), "message": {"role": "assistant", "content": ""}}
        self._chunk(json.dumps(done).encode() + b"\n")
        self._end_chunked()

    def handle(self) -> None:
        """Serves the connection; a client that gave up (timeout) is not an error."""
        try:
            super().handle()
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False
    allow_reuse_address = True

    def __init__(
        self, address: tuple[str, int], replies: Sequence[ScriptedReply], cycle: bool, model: str
    ) -> None:
        super().__init__(address, _Handler)
        self.replies, self.cycle, self.model = list(replies), cycle, model
        self.requests: list[dict] = []
        self.stopping = threading.Event()
        self._lock = threading.Lock()

    def take(self, path: str, body: dict, headers: dict) -> ScriptedReply:
        """Records the request and returns the next scripted reply."""
        with self._lock:
            index = len(self.requests)
            self.requests.append({"path": path, "body": body, "headers": headers})
            if not self.replies:
                return ScriptedReply()
            if self.cycle:
                return self.replies[index % len(self.replies)]
            return self.replies[min(index, len(self.replies) - 1)]

    def wait(self, seconds: float) -> bool:
        """Sleeps ``seconds`` unless the server stops first; True when stopping."""
        return self.stopping.wait(seconds) if seconds > 0 else self.stopping.is_set()


class ReplayServer:
    """A replaying VLM server on a background thread; use as a context manager.

    Args:
        replies: scripted replies, one per request, in order.
        host: interface to bind (loopback by default).
        port: port to bind (0: any free port).
        cycle: after the last reply, start over (True) or repeat the last one (False).
        model: model name reported by the discovery endpoints.
    """

    def __init__(
        self,
        replies: Sequence[ScriptedReply] = (),
        host: str = "127.0.0.1",
        port: int = 0,
        cycle: bool = True,
        model: str = "replay",
    ) -> None:
        self._server = _Server((host, port), replies, cycle, model)
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        """Base URL, e.g. ``http://127.0.0.1:PORT`` (Ollama style)."""
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    @property
    def openai_url(self) -> str:
        """OpenAI base URL, ``{url}/v1``."""
        return self.url + "/v1"

    @property
    def requests(self) -> list[dict]:
        """``{"path", "body", "headers"}`` of every valid chat request received so far."""
        with self._server._lock:
            return list(self._server.requests)

    def set_replies(self, replies: Sequence[ScriptedReply]) -> None:
        """Replaces the script and forgets the requests seen so far."""
        with self._server._lock:
            self._server.replies = list(replies)
            self._server.requests.clear()

    def start(self) -> ReplayServer:
        """Starts serving on the background thread."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stops serving, interrupting scripted waits, and closes the socket."""
        self._server.stopping.set()
        self._server.shutdown()
        self._server.server_close()

    def __enter__(self) -> ReplayServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: Sequence[str] | None = None) -> int:
    """Runs a replay server in the foreground until Ctrl-C."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument(
        "--reply",
        action="append",
        default=None,
        help="assistant text to replay (repeatable; cycled)",
    )
    parser.add_argument("--delay", type=float, default=0.0, help="seconds before each reply")
    parser.add_argument("--token-delay", type=float, default=0.0, help="seconds between pieces")
    args = parser.parse_args(argv)
    replies = [
        ScriptedReply(content=text, delay_s=args.delay, token_delay_s=args.token_delay)
        for text in (args.reply or [GOOD_REPLY])
    ]
    # Ctrl-C and SIGTERM stop it cleanly even when started in the background, where the shell
    # hands a child SIGINT ignored and Python then installs no handler for it.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    server = ReplayServer(replies, host=args.host, port=args.port).start()
    print(f"replaying {len(replies)} repl(y/ies) at {server.openai_url} and {server.url}/api/chat")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
