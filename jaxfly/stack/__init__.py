"""The onboard stack above grounding and the planner: the safety supervisor, and the loops.

``supervisor`` (with ``supervisor_codes`` and ``supervisor_events``) is the decision layer between
grounding and the planner, ``supervisor_jax`` its JAX port; ``flight`` joins the planner, policy
and dynamics in a loop for simulation.
"""
