"""EGO-Planner in JAX: B-splines, the occupancy map, the optimiser, replanning and the bridge."""
