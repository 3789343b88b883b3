"""Loops that join the stack's stages (planner, policy, dynamics) for simulation."""
