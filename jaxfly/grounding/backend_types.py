"""What every grounding backend takes and returns."""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import numpy as np

from jaxfly.grounding.grid import GRID_MODES, GridSpec
from jaxfly.grounding.imageio import check_rgb
from jaxfly.grounding.prompt import validate_instruction


@dataclasses.dataclass(frozen=True, eq=False)
class GroundingRequest:
    """One grounding query.

    Attributes:
        image: (H, W, 3) uint8 RGB frame.
        instruction: the operator's instruction.
        grid: the grid the answer refers to.
        segmentation: (H, W) bool mask of the referent (the ``oracle`` backend only).
        key: JAX PRNG key for this query (the ``oracle`` backend only).
    """

    image: np.ndarray
    instruction: str
    grid: GridSpec = GRID_MODES["3x3"]
    segmentation: np.ndarray | None = None
    key: Any = None

    def __post_init__(self) -> None:
        check_rgb(self.image)
        validate_instruction(self.instruction)
        if self.segmentation is not None and np.shape(self.segmentation) != self.image.shape[:2]:
            raise ValueError(
                f"segmentation shape {np.shape(self.segmentation)} does not match the image "
                f"{self.image.shape[:2]}"
            )


@dataclasses.dataclass(frozen=True)
class BackendReply:
    """What a backend returned, with its timing; never an exception.

    Attributes:
        text: the reply's text (None when the query failed).
        error: None on success, else what went wrong (connection refused, timeout, HTTP 500...).
        ttft_s: request sent -> first content token [s] (streaming only, else None).
        total_s: request sent -> last byte [s] (excludes image encoding).
        encode_s: JPEG + base64 encoding of the frame [s].
        http_status: the HTTP status, if a response arrived.
        server_timings: what the server reported about itself (llama.cpp ``timings``, Ollama's
            durations in seconds), when it did.
    """

    text: str | None
    error: str | None = None
    ttft_s: float | None = None
    total_s: float = 0.0
    encode_s: float = 0.0
    http_status: int | None = None
    server_timings: dict = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when the backend produced text."""
        return self.error is None and self.text is not None


class Backend(abc.ABC):
    """Interface of a grounding backend: ``query(request) -> BackendReply``, then ``close()``."""

    name = "backend"

    @abc.abstractmethod
    def query(self, request: GroundingRequest) -> BackendReply:
        """Answers one request; reports failures in the reply instead of raising."""

    def close(self) -> None:  # noqa: B027 - optional hook: backends without connections keep it
        """Releases connections; the default holds none."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
