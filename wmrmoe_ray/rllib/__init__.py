"""RLlib adapters (layer 3): thin wrappers that call core/ for every piece of math."""
