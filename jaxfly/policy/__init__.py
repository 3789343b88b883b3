"""Low-level policies (RAPTOR, a cascade baseline) behind one step interface."""
