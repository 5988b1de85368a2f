"""hwattack: cyber-physical attacks on autonomous-vehicle car following, and robust defenders."""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENV_IDS = {
    "hwattack/follow-v0": "hwattack.envs.follow:FollowEnv",
    "hwattack/follow-attacker-v0": "hwattack.envs.follow:FollowAttackerEnv",
    "hwattack/platoon-v0": "hwattack.envs.platoon:PlatoonEnv",
}


def _register() -> None:
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point)


_register()
