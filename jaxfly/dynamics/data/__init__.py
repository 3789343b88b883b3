"""Data files shipped with jaxfly.dynamics (l2f parameter template)."""
