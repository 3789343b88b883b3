"""The planner's numerical kernels, free of planning.

Banded and Givens solves, the L-BFGS memory, index queries on masks, and conditionals that stay
cheap under ``vmap``.
"""
