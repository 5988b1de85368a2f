from hwattack.envs.follow import FollowAttackerEnv, FollowEnv

__all__ = ["FollowEnv", "FollowAttackerEnv"]
