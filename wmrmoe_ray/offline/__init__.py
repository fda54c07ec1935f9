"""Offline checks of the method's parts on logged data (layer 4: imports core and envs only)."""
