"""The ``fast`` simulation core: highway-env's trajectories, bit for bit, several times faster.

Selected by ``CMDPConfig.simulator = "fast"``. highway-env's classes (vehicles, lanes, network,
collision narrow phase) stay as they are; only the per-step hot paths of the road are replaced:

- :mod:`.neighbours` - ``Road.neighbour_vehicles`` by lane with sorted positions (O(log N));
- :mod:`.collisions` - a broad phase for ``Road.step``'s pairwise collision checks;
- :mod:`.idm` - IDM/MOBIL decisions and the kinematic update, evaluated operation for operation,
  with the closest-lane search of ``on_state_update`` on exact lane coordinates (:mod:`.geometry`);
- :mod:`.road` - :class:`FastRoad`, the ``Road`` subclass that wires them in;
- :mod:`.spawn` - ``Vehicle.create_random`` without projecting every earlier vehicle;
- :mod:`.scene` - the observation's array snapshot in one constructor per field.

docs/FAST_SIM.md explains why each replacement is equivalent and how identity is tested.
"""

from wmrmoe_ray.envs.fast.road import FastRoad
from wmrmoe_ray.envs.fast.scene import scene_from_road
from wmrmoe_ray.envs.fast.spawn import create_random

__all__ = ["FastRoad", "create_random", "scene_from_road"]
