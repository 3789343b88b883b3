"""One HTTP exchange of a grounding query under a deadline, and the checks of what comes back.

The HTTP backends (:mod:`jaxfly.grounding.http_backends`) run each query's exchange on a worker
thread; :class:`Exchange` is what that thread and the waiting caller share. The body is read as it
arrives and cut at the deadline, at ``MAX_BODY_BYTES`` or when the caller stops waiting, and every
shape a payload can take is checked (``json_object``, ``json_text``) so that a malformed one is a
``ValueError`` with what it was, which :func:`failure_reply` turns into an error reply.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import httpx

from jaxfly.grounding.backend_types import BackendReply

MAX_BODY_BYTES = 1 << 20  # a contract reply streams in ~10 kB; anything far larger is not one
MAX_ERROR_BODY_BYTES = 4096  # of an HTTP error's body, for its message


class Deadline(Exception):
    """The whole-query deadline passed (or the caller stopped waiting) while bytes came in."""


def failure_reply(err: Exception, timeout_s: float, total_s: float) -> BackendReply:
    """Maps an httpx or decoding failure to an error reply."""
    if isinstance(err, httpx.ConnectError):
        message = f"connection failed: {err}"
    elif isinstance(err, httpx.TimeoutException | Deadline):
        message = f"timeout after {timeout_s:g} s"
    elif isinstance(err, ValueError):  # json.JSONDecodeError and malformed payload shapes
        message = f"malformed response: {err}"
    else:
        message = f"{type(err).__name__}: {err}"
    return BackendReply(text=None, error=message, total_s=total_s)


def json_object(value: object, what: str, optional: bool = False) -> dict:
    """``value`` if it is a JSON object (or null, when ``optional``: {}), else ValueError."""
    if optional and value is None:
        return {}
    if not isinstance(value, dict):
        raise ValueError(f"{what} is {type(value).__name__}, not an object")
    return value


def json_text(value: object, what: str) -> str:
    """A text field: a string, or "" for null/missing; ValueError for anything else."""
    if value is None:
        return ""
    if not isinstance(value, str):
        raise ValueError(f"{what} is {type(value).__name__}, not text")
    return value


def scalar_timings(value: object) -> dict:
    """A server's timings object, keeping only scalar entries (anything else: none)."""
    if not isinstance(value, dict):
        return {}
    scalar = (str, int, float, bool, type(None))
    return {str(k): v for k, v in value.items() if isinstance(v, scalar)}


class Exchange:
    """One query's HTTP exchange, shared by the worker thread and the caller waiting for it."""

    def __init__(self, deadline: float) -> None:
        self.deadline = deadline
        self.abandoned = threading.Event()
        self.reply: BackendReply | None = None
        self.response: httpx.Response | None = None

    def chunks(self, response: httpx.Response, limit: int = MAX_BODY_BYTES) -> Iterator[bytes]:
        """The body's bytes as they arrive, cut at the deadline and at ``limit`` bytes."""
        size = 0
        for chunk in response.iter_bytes():
            if self.abandoned.is_set() or time.perf_counter() > self.deadline:
                raise Deadline
            size += len(chunk)
            if size > limit:
                raise ValueError(f"body longer than {limit} bytes")
            yield chunk

    def body(self, response: httpx.Response, limit: int = MAX_BODY_BYTES) -> bytes:
        """The whole body, under the same limits."""
        return b"".join(self.chunks(response, limit))

    def lines(self, response: httpx.Response) -> Iterator[str]:
        """The body's lines (SSE, NDJSON) as they complete (linear in the body, however cut)."""
        pending: list[bytes] = []  # the unfinished line, in pieces: no re-scan per chunk
        for chunk in self.chunks(response):
            if b"\n" not in chunk:
                pending.append(chunk)
                continue
            *complete, rest = b"".join([*pending, chunk]).split(b"\n")
            pending = [rest]
            for line in complete:
                yield line.rstrip(b"\r").decode("utf-8", "replace")
        if tail := b"".join(pending):
            yield tail.decode("utf-8", "replace")

    def abandon(self) -> None:
        """The caller stopped waiting: stop reading and close the response."""
        self.abandoned.set()
        response = self.response
        if response is not None:
            try:
                response.close()
            except Exception:  # noqa: BLE001, S110 - closing a half-read stream may fail; moot
                pass
