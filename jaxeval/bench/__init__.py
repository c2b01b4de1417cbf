"""Benchmarks: ``python -m jaxeval.bench {chamfer,align,d1} [options]`` (table on stdout + JSON)."""
