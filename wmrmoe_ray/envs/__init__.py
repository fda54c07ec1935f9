"""The highway CMDP (layer 2): highway-env plus our observation, reward, cost and traffic."""

from wmrmoe_ray.envs.config import CMDPConfig, CostConfig, RewardConfig, TrafficConfig

ENV_ID = "wmrmoe/HighwayCMDP-v0"


def register() -> None:
    """Register ``wmrmoe/HighwayCMDP-v0`` with gymnasium (idempotent)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="wmrmoe_ray.envs.highway_cmdp:HighwayCMDPEnv",
            disable_env_checker=False,
        )


__all__ = ["ENV_ID", "CMDPConfig", "CostConfig", "RewardConfig", "TrafficConfig", "register"]
