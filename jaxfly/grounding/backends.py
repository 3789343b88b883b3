"""One registry of grounding backends: ``openai``, ``ollama`` and ``oracle``.

``make_backend(name, **options)`` builds one; ``options`` are the fields of the backend's config
dataclass (unknown names raise ValueError listing the valid ones). Every backend answers
``query(GroundingRequest) -> BackendReply`` with text in the output contract, so the parser, the
projection and the supervisor downstream are the same for a real VLM and for simulation.
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import numpy as np

from jaxfly.grounding.backend_types import Backend, BackendReply, GroundingRequest
from jaxfly.grounding.grid import NOT_VISIBLE, cell_name
from jaxfly.grounding.http_backends import OllamaBackend, OllamaConfig, OpenAIBackend, OpenAIConfig
from jaxfly.grounding.oracle import OracleParams, oracle_sample, true_cell, validate_oracle_params

# A reply a confused model might give: it names no region, so it must not parse.
MALFORMED_ORACLE_REPLY = "I believe the object is somewhere over there."


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """Settings of the ``oracle`` backend.

    Attributes:
        params: the noise model (defaults: the paper's Table IV).
        min_pixels: fewer referent pixels than this in the frame count as "not in view".
    """

    params: OracleParams = dataclasses.field(default_factory=OracleParams)
    min_pixels: int = 20

    def __post_init__(self) -> None:
        validate_oracle_params(self.params)
        if self.min_pixels < 1:
            raise ValueError(f"min_pixels must be >= 1, got {self.min_pixels}")


class OracleBackend(Backend):
    """Simulation backend: the true cell from ``request.segmentation``, through the noise model.

    Needs ``request.segmentation`` and ``request.key`` (one PRNG key per query, so runs are
    reproducible and vmappable upstream).
    """

    name = "oracle"

    def __init__(self, config: OracleConfig) -> None:
        self.config = config

    def query(self, request: GroundingRequest) -> BackendReply:
        """Answers from the segmentation; raises ValueError if the mask or the key is missing."""
        if request.segmentation is None:
            raise ValueError("the oracle backend needs request.segmentation (the referent mask)")
        if request.key is None:
            raise ValueError("the oracle backend needs request.key (a JAX PRNG key per query)")
        t0 = time.perf_counter()
        mask = np.asarray(request.segmentation, dtype=bool)
        cell, present = true_cell(mask, request.grid, self.config.min_pixels)
        answer, confidence, malformed = oracle_sample(
            self.config.params, request.key, cell, present, request.grid.n_cells
        )
        if bool(malformed):
            text = MALFORMED_ORACLE_REPLY
        else:
            region = NOT_VISIBLE if int(answer) < 0 else cell_name(request.grid, int(answer))
            text = json.dumps({"region": region, "confidence": round(float(confidence), 3)})
        timings = {"true_cell": int(cell), "present": bool(present)}
        return BackendReply(text=text, total_s=time.perf_counter() - t0, server_timings=timings)


# name -> (config class, backend class). One line per backend.
BACKENDS: dict[str, tuple[type, type]] = {
    "openai": (OpenAIConfig, OpenAIBackend),
    "ollama": (OllamaConfig, OllamaBackend),
    "oracle": (OracleConfig, OracleBackend),
}


def make_config(name: str, **options: object) -> object:
    """The config of backend ``name`` from keyword options; ValueError on unknown names."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; choose one of {sorted(BACKENDS)}")
    config_cls = BACKENDS[name][0]
    fields = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise ValueError(f"backend {name!r} has no option(s) {unknown}; valid: {sorted(fields)}")
    return config_cls(**options)


def make_backend(name: str, **options: object) -> Backend:
    """Builds backend ``name`` (see ``BACKENDS``) with config fields given as keywords."""
    config = make_config(name, **options)  # validates the name first
    return BACKENDS[name][1](config)


def oracle_key(seed: int, query_index: int) -> jax.Array:
    """The PRNG key of query ``query_index`` of a run seeded with ``seed``."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), query_index)
