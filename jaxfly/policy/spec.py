"""Policies named by a SPEC: a registry name, a checkpoint, a trained folder, ``module:function``.

What ``jaxfly sweep --policy SPEC[,SPEC...]`` and :class:`jaxfly.sim.sweep.SweepConfig` accept
(the contract a user's policy meets: docs/policies.md, a worked example in ``examples/``):

* a key of :data:`jaxfly.policy.registry.POLICIES` (``raptor``, ``cascade``);
* a path ending in ``.h5``: a RAPTOR-format checkpoint (rl-tools' export, as foundation-policy
  loads it), flown by jaxfly's RAPTOR network and observation;
* ``module:function``: an importable module and a function of it that takes no arguments and
  returns ``(Policy, params)``;
* a folder written by ``jaxfly train`` (:mod:`jaxfly.policy.trained`);
* in Python, also a :class:`Policy` (no weights) or a ``(Policy, params)`` pair.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from jaxfly.policy.registry import POLICIES, Policy, get_policy, make_raptor

EXPECTED = (
    f"a registry name ({', '.join(POLICIES)}), a RAPTOR-format .h5 checkpoint, a folder "
    "written by jaxfly train, or module:function returning (Policy, params)"
)


def split_specs(text: str) -> list[str]:
    """The SPECs of a comma-separated list (``raptor,cascade``), in order.

    Raises:
        ValueError: For an empty item or a SPEC named twice.
    """
    specs = [s.strip() for s in text.split(",")]
    if not all(specs):
        raise ValueError(f"--policy {text!r}: empty SPEC in the list; expected {EXPECTED}")
    if len(set(specs)) != len(specs):
        raise ValueError(f"--policy {text!r}: a SPEC is named twice")
    return specs


def _checkpoint(spec: str, control_rate_hz: int) -> tuple[Policy, Any]:
    path = Path(spec).expanduser()
    if not path.is_file():
        raise ValueError(f"policy {spec!r}: no such checkpoint file; expected {EXPECTED}")
    try:
        return make_raptor(checkpoint=path, control_rate_hz=control_rate_hz)
    except (OSError, KeyError, ValueError) as err:
        raise ValueError(
            f"policy {spec!r} is not a RAPTOR-format checkpoint (an rl-tools actor export with "
            f"actor/layers/0-2): {err}"
        ) from err


def _from_function(spec: str) -> tuple[Policy, Any]:
    module_name, _, function_name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(
            f"policy {spec!r}: cannot import module {module_name!r} ({err}); is its folder on "
            "PYTHONPATH?"
        ) from err
    function = getattr(module, function_name, None)
    if not callable(function):
        raise ValueError(
            f"policy {spec!r}: module {module_name!r} has no function {function_name!r}"
        )
    return _checked(function(), spec)


def _checked(made: object, spec: str) -> tuple[Policy, Any]:
    """``made`` as ``(Policy, params)``, or a ValueError saying what was expected."""
    if isinstance(made, Policy):
        return made, {}
    if isinstance(made, tuple) and len(made) == 2 and isinstance(made[0], Policy):
        return made
    raise ValueError(
        f"policy {spec!r} gave a {type(made).__name__}; expected a jaxfly.policy.Policy or a "
        "(Policy, params) pair (docs/policies.md)"
    )


def load_policy(
    spec: str | Policy | tuple[Policy, Any],
    *,
    checkpoint: str | None = None,
    control_rate_hz: int = 100,
) -> tuple[str, Policy, Any]:
    """The policy a SPEC names: ``(label, policy, shared params)``.

    Args:
        spec: A SPEC string (module docstring), a :class:`Policy` or a ``(Policy, params)`` pair.
        checkpoint: The checkpoint of ``raptor`` (None: foundation-policy's); the cascade
            refuses one, the other SPECs ignore it.
        control_rate_hz: The rate a registry policy or a checkpoint is built for (a user's
            function sets its own).

    Returns:
        The label (the SPEC, or the policy's name for an object), the policy and its weights.

    Raises:
        ValueError: For a SPEC that names nothing loadable (the message says what was expected).
    """
    if not isinstance(spec, str):
        policy, params = _checked(spec, repr(spec))
        return policy.name, policy, params
    if spec in POLICIES:
        options: dict[str, Any] = {"control_rate_hz": control_rate_hz}
        if checkpoint is not None:
            options["checkpoint"] = checkpoint
        return (spec, *get_policy(spec, **options))
    if spec.endswith(".h5"):
        return (spec, *_checkpoint(spec, control_rate_hz))
    if Path(spec).expanduser().is_dir():
        # Imported here: brax (and MuJoCo with it) add ~0.8 s to every start that names none.
        from jaxfly.policy import trained

        return (spec, *trained.load(Path(spec).expanduser()))
    if ":" in spec:
        return (spec, *_from_function(spec))
    raise ValueError(f"unknown policy {spec!r}; expected {EXPECTED}")


def load_policies(
    specs: str | Policy | tuple[Policy, Any] | Sequence[Any],
    *,
    checkpoint: str | None = None,
    control_rate_hz: int = 100,
) -> list[tuple[str, Policy, Any]]:
    """Every policy of a comma-separated SPEC list, one object, or a list of either.

    ``checkpoint`` goes to the ``raptor`` SPEC (there must be one).

    Raises:
        ValueError: As :func:`load_policy`, for two policies with one label, or for a
            checkpoint without a ``raptor`` SPEC.
    """
    if isinstance(specs, str):
        items: list[Any] = split_specs(specs)
    elif isinstance(specs, Policy) or (
        isinstance(specs, tuple) and len(specs) == 2 and isinstance(specs[0], Policy)
    ):
        items = [specs]
    else:
        items = list(specs)
    if checkpoint is not None and "raptor" not in items:
        raise ValueError(
            f"--checkpoint applies to --policy raptor only; the SPECs are {items} (a checkpoint "
            "of its own can be a SPEC: --policy path/to/checkpoint.h5)"
        )
    loaded = [
        load_policy(s, checkpoint=checkpoint if s == "raptor" else None,
                    control_rate_hz=control_rate_hz)
        for s in items
    ]  # fmt: skip
    labels = [label for label, _, _ in loaded]
    if len(set(labels)) != len(labels):
        raise ValueError(f"two policies share a label in {labels}; give each its own name")
    return loaded


__all__ = ["EXPECTED", "load_policies", "load_policy", "split_specs"]
