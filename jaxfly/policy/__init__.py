"""Low-level policies (RAPTOR, a PX4-style cascade baseline) behind one step interface.

See :mod:`jaxfly.policy.registry` for the interface, :mod:`jaxfly.policy.raptor` for the RAPTOR
network, observation and 100/400 Hz modes, :mod:`jaxfly.policy.cascade` for the baseline.
"""

from jaxfly.policy.registry import POLICIES, Policy, get_policy

__all__ = ["POLICIES", "Policy", "get_policy"]
