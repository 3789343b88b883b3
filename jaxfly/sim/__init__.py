"""Closed loops that join a policy and a dynamics backend: scenarios, rollouts, sweeps."""
