"""The highway CMDP on highway-env (paper Sec. IV, DESIGN section 3).

``gymnasium.make("wmrmoe/HighwayCMDP-v0", density="medium")`` after ``import wmrmoe_ray``. Every
keyword is a :class:`~wmrmoe_ray.envs.config.CMDPConfig` field, validated strictly.

What it changes relative to highway-env's ``highway-v0`` (everything else is highway-env's own):

- continuous ``[a, delta]`` actions (highway-env ``ContinuousAction``), 10 Hz simulation and control;
- our observation (:mod:`wmrmoe_ray.envs.observation`) instead of the pandas-based Kinematics one;
- NPCs are :class:`~wmrmoe_ray.envs.traffic.RandomisedIDMVehicle` with parameters drawn per vehicle
  per episode from the env's seeded generator; density is ``vehicles_density`` = a multiple of rho0;
- reward ``w_e r_effi + w_c r_comf`` on forward speed, cost ``c_DRF + c_out + c_col``, termination on
  collision or road departure, truncation after ``duration * policy_frequency`` steps;
- ``simulator="fast"`` (the default) runs highway-env's road through :mod:`wmrmoe_ray.envs.fast`,
  which gives the same trajectories bit for bit; ``"stock"`` runs it as shipped (docs/FAST_SIM.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.action import action_factory
from highway_env.envs.highway_env import HighwayEnv
from highway_env.vehicle.kinematics import Vehicle

from wmrmoe_ray.core.layout import efficiency_reward
from wmrmoe_ray.envs import fast
from wmrmoe_ray.envs.config import CMDPConfig, density_factor, density_label
from wmrmoe_ray.envs.observation import normalise, raw_observation
from wmrmoe_ray.envs.risk import drf_cost
from wmrmoe_ray.envs.scene import Scene, scene_from_road
from wmrmoe_ray.envs.traffic import RandomisedIDMVehicle, summarise


def nominal_density(lanes_count: int, speed_limit: float = 30.0) -> float:
    """rho0 [vehicles/km/lane]: the mean density highway-env spawns at ``vehicles_density = 1``.

    ``Vehicle.create_random`` places each new vehicle ``(12 + v) * exp(-5/40 * lanes) * U[0.9, 1.1]``
    metres ahead of the furthest one, ``v ~ U[0.7, 0.8] * speed_limit``, on a random lane.
    """
    mean_offset = (12.0 + 0.75 * speed_limit) * np.exp(-5.0 / 40.0 * lanes_count)
    return 1000.0 / (lanes_count * mean_offset)


class HighwayCMDPEnv(HighwayEnv):
    """A 4-lane highway CMDP with a scalar ``cost`` in ``info`` (see module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        config: CMDPConfig | Mapping[str, Any] | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        if isinstance(config, CMDPConfig):
            cfg = config.replace(**overrides) if overrides else config
        else:
            cfg = CMDPConfig.from_dict(config, **overrides)
        self.cmdp = cfg
        self.layout = cfg.layout()
        self._x0 = 0.0
        self._prev_action = np.zeros(2)
        self._steps_taken = 0
        self._density_factor = density_factor(cfg.density)
        self._traffic_samples: list[dict[str, float]] = []
        super().__init__(config=self._highway_config(cfg), render_mode=render_mode)

    # -- highway-env configuration ---------------------------------------------------------
    @staticmethod
    def _highway_config(cfg: CMDPConfig) -> dict[str, Any]:
        return {
            "action": {
                "type": "ContinuousAction",
                "acceleration_range": list(cfg.accel_range),
                "steering_range": list(cfg.steering_range),
                "longitudinal": True,
                "lateral": True,
                "clip": True,
            },
            "lanes_count": cfg.lanes_count,
            "vehicles_count": cfg.vehicles_count,
            "controlled_vehicles": 1,
            "initial_lane_id": None,
            "duration": cfg.duration,
            "ego_spacing": cfg.ego_spacing,
            "vehicles_density": density_factor(cfg.density),
            "simulation_frequency": cfg.simulation_frequency,
            "policy_frequency": cfg.policy_frequency,
            "other_vehicles_type": "wmrmoe_ray.envs.traffic.RandomisedIDMVehicle",
            "offroad_terminal": True,
        }

    def define_spaces(self) -> None:
        self.action_type = action_factory(self, self.config["action"])
        self.action_space = self.action_type.space()
        self.observation_type = None
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(self.layout.obs_dim,), dtype=np.float32)

    # -- scene creation --------------------------------------------------------------------
    def _create_road(self) -> None:
        """highway-env's road; with ``simulator="fast"`` wrapped as a :class:`~.fast.FastRoad`."""
        super()._create_road()
        if self.cmdp.simulator == "fast":
            self.road = fast.FastRoad.from_road(self.road)

    def _create_vehicles(self) -> None:
        """highway-env's ``HighwayEnv._create_vehicles`` with our density and randomisation."""
        cfg = self.cmdp
        rng = self.np_random
        factor = density_factor(cfg.density)
        if cfg.density == "medium":
            factor *= float(rng.uniform(1.0 - cfg.medium_jitter, 1.0 + cfg.medium_jitter))
        self._density_factor = factor
        create = fast.create_random if cfg.simulator == "fast" else _stock_create_random
        ego = create(Vehicle, self.road, speed=cfg.ego_speed, lane_id=None, spacing=cfg.ego_spacing)
        ego = self.action_type.vehicle_class(self.road, ego.position, ego.heading, ego.speed)
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)
        self._traffic_samples = []
        for _ in range(cfg.vehicles_count):
            vehicle = create(RandomisedIDMVehicle, self.road, spacing=1.0 / factor)
            self._traffic_samples.append(vehicle.sample_parameters(rng, cfg.traffic))
            self.road.vehicles.append(vehicle)

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if options:
            raise ValueError(
                f"reset(options={options!r}) is not supported; pass configuration to "
                "gymnasium.make(...) instead."
            )
        # AbstractEnv.reset without its Kinematics observation and action sampling.
        gym.Env.reset(self, seed=seed)
        self.update_metadata()
        self.define_spaces()
        self.time = self.steps = 0
        self.done = False
        self._reset()
        self.define_spaces()
        self._steps_taken = 0
        self._prev_action = np.zeros(2)
        scene = self.scene()
        self._x0 = float(scene.ego_position[0])
        obs = normalise(raw_observation(scene, self.layout, self._x0), self.layout)
        info = {
            "density_level": density_label(self.cmdp.density),
            "density_factor": self._density_factor,
            "density_measured": self.measured_density(scene),
            "density_rho0": float(nominal_density(self.cmdp.lanes_count)),
            "vehicles_count": self.cmdp.vehicles_count,
            "simulator": self.cmdp.simulator,
            "traffic": summarise(self._traffic_samples),
        }
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 2 finite numbers [a, delta] in [-1, 1], got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        self.time += 1.0 / self.config["policy_frequency"]
        self._simulate(a)
        self._steps_taken += 1

        scene = self.scene()
        cfg = self.cmdp
        obs = normalise(raw_observation(scene, self.layout, self._x0), self.layout)

        # Reward (eqs. reward_total, reward_effi, reward_comfort); forward speed, not |v|.
        forward_speed = scene.ego_speed * np.cos(scene.ego_heading)
        r_effi = float(efficiency_reward(forward_speed, cfg.reward.speed_range))
        da, ds = np.abs(a - self._prev_action)
        r_comf = -(cfg.reward.w_a * da + cfg.reward.w_s * ds)
        reward = float(cfg.reward.w_e * r_effi + cfg.reward.w_c * r_comf)
        self._prev_action = a

        # Cost (eq. cost_total).
        crashed = bool(self.vehicle.crashed)
        offroad = self.is_offroad(scene)
        cost_drf = drf_cost(scene, self.layout, cfg.cost)
        cost_out = cfg.cost.c_out if offroad else 0.0
        cost_col = cfg.cost.c_col if crashed else 0.0
        cost = cost_drf + cost_out + cost_col

        terminated = crashed or offroad
        truncated = (not terminated) and self._steps_taken >= cfg.steps_per_episode
        info = {
            "cost": cost,
            "cost_drf": cost_drf,
            "cost_out": cost_out,
            "cost_col": cost_col,
            "crashed": crashed,
            "offroad": offroad,
            "speed": float(forward_speed),
            "distance": float(scene.ego_position[0] - self._x0),
            "reward_effi": r_effi,
            "reward_comf": float(r_comf),
        }
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    # -- helpers ---------------------------------------------------------------------------
    def scene(self) -> Scene:
        if self.cmdp.simulator == "fast":
            return fast.scene_from_road(self.road, self.vehicle)
        return scene_from_road(self.road, self.vehicle)

    def is_offroad(self, scene: Scene) -> bool:
        """The ego's centre is beyond a road edge (highway-env's ``not vehicle.on_road``)."""
        left, right = self.layout.road_edges
        y = float(scene.ego_position[1])
        return bool(y < left or y > right)

    def measured_density(self, scene: Scene) -> float:
        """Vehicles per km per lane ahead of the ego, from the spacing of those within the window.

        With the n vehicles in the ``density_window`` metres ahead of the ego (all NPCs spawn
        ahead of it), density = (n - 1) / (x_max - x_min) / lanes. Counting n / window instead
        would be biased by half a spacing, since the first NPC spawns one spacing ahead.
        """
        w = self.cmdp.density_window
        if not scene.position.size:
            return 0.0
        x = scene.position[:, 0] - scene.ego_position[0]
        x = np.sort(x[(x >= 0.0) & (x <= w)])
        if x.size < 2:
            return x.size / (w / 1000.0) / self.cmdp.lanes_count
        return (x.size - 1) / ((x[-1] - x[0]) / 1000.0) / self.cmdp.lanes_count

    def _info(self, obs: Any, action: Any = None) -> dict[str, Any]:
        return {}


def _stock_create_random(cls: type[Vehicle], road: Any, **kwargs: Any) -> Vehicle:
    return cls.create_random(road, **kwargs)
