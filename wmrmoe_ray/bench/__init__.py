"""Benchmarks (``wmrmoe bench ...``): each prints its own reference measurement from the same run."""
