"""jaxfly: a JAX-vectorized quadrotor simulator and the onboard stack of *VLN on the Fly*.

Subpackages, bottom to top:

* :mod:`jaxfly.dynamics`: airframes, the l2f-exact analytic model and the MJX model.
* :mod:`jaxfly.policy`, :mod:`jaxfly.planner`, :mod:`jaxfly.grounding`: the three stages of the
  stack; each uses only :mod:`jaxfly.dynamics` types and plain arrays.
* :mod:`jaxfly.sim` (closed loops that join the stages), :mod:`jaxfly.hw` (MAVLink I/O), the
  benchmarks and the CLI sit on top.
"""

__version__ = "0.1.0"
