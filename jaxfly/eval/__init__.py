"""The paper's experiments in simulation (``jaxfly eval paper``): its tables beside its numbers."""
