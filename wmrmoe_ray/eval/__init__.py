"""Evaluation harness (layer 4): policies, episodes, seed banks and the Ray fan-out."""
