"""Benchmarks (``jaxfly bench NAME``): each writes a JSON report and prints a table."""
