"""Tables and figures rebuilt from saved per-episode records (layer 4)."""
