"""wmrmoe_ray: WM-RMoE for safe highway overtaking, trained and evaluated on Ray.

Importing the package registers the gymnasium id ``wmrmoe/HighwayCMDP-v0``; it imports no Ray.
"""

from wmrmoe_ray.envs import ENV_ID, register

register()

__version__ = "0.1.0"
__all__ = ["ENV_ID", "__version__"]
