"""Sweeps on Ray Tune (layer 4): sweep files, trials, aggregation."""
