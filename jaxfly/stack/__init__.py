"""The onboard stack above grounding and the planner: supervisor, planner tick, map fusion, loops.

``supervisor`` (with ``supervisor_codes`` and ``supervisor_events``) is the decision layer between
grounding and the planner, ``supervisor_jax`` its JAX port. ``tick`` (the replan FSM, then the
tracking bridge) and ``fusion`` (depth into the planner's map) are the one planner tick and the
one map fusion that simulation and the onboard runtime (``jaxfly.hw.onboard``) both fly;
``flight`` joins them with the policy and the dynamics in a loop for simulation.
"""
