"""The training schedule: warm-up against scripted attackers, then alternating best responses.

SB3 has no self-play, so each player learns in its own view of the game with the opponent frozen
inside the env (the RARL / ATLA pattern):

1. warm-up: the defender trains against a uniform pool of scripted attackers;
2. each round: the learning attacker trains against a frozen copy of the current defender, then the
   defender trains against a pool of scripted attackers and the last few attacker snapshots, so that
   it does not overfit a single adversary.
"""

from __future__ import annotations

import copy
import difflib
import functools
import hashlib
import inspect
import json
import math
import os
import re
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import VecMonitor

from hwattack.callbacks import BestDefenderCallback, GameMetricsCallback, ScheduleProgressCallback
from pydantic import ValidationError

from hwattack.config import (ALGOS, DISCRETE_ALGOS, THREAT_MODELS, ConfigError, ScenarioConfig, TrainConfig, deep_merge,
                             format_validation_error, one_line, quote)
from hwattack.envs.follow import FollowEnv
from hwattack.envs.batched import TRAINING_INFO_KEYS, batchable
from hwattack.envs.platoon import Platoon
from hwattack.vec_env import GameVecEnv, PlatoonAttackerVecEnv, PlatoonVecEnv
from hwattack.players import ModelPlayer, Player, model_factory, spec_factories, spec_factory
from hwattack import seeds
from hwattack.symmetry import FEATURES_EXTRACTORS
from hwattack.compute import DEVICE, trim_sb3_overhead, use_one_thread
from hwattack.interrupt import StopFlag
from hwattack import model_files
from hwattack.runs import atomic_write_bytes, naming, read_json

DEFAULT_POLICY = {"recurrent_ppo": "MlpLstmPolicy", "paper_dqn": "LstmHistoryPolicy"}


def algo_class(name: str):
    if name == "recurrent_ppo":
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO
    if name == "tqc":
        from sb3_contrib import TQC

        return TQC
    if name == "paper_dqn":
        from hwattack.paper_dqn import PaperDQN

        return PaperDQN
    import stable_baselines3 as sb3

    classes = {"ppo": sb3.PPO, "a2c": sb3.A2C, "sac": sb3.SAC, "td3": sb3.TD3, "ddpg": sb3.DDPG}
    if name not in classes:
        raise ConfigError(f"unknown algorithm {name!r}; valid choices: {list(ALGOS)}")
    return classes[name]


# Ranges SB3 does not check itself before training starts (a batch size of 0 fails mid-rollout; a
# learning rate of 1e308 turns the weights into NaN at the first update; 10^9 rollout steps ask for
# terabytes). The upper bounds are far past any value that trains, not tuning advice.
HYPERPARAM_RANGES = {
    "n_steps": (1, 2**20), "batch_size": (1, 2**20), "n_epochs": (1, 10_000), "buffer_size": (1, 10**8),
    "learning_starts": (0, 10**10), "gradient_steps": (1, 10**5), "learning_rate": (0, 1),
    "gamma": (0, 1), "gae_lambda": (0, 1), "ent_coef": (0, 100), "vf_coef": (0, 100),
    "max_grad_norm": (0, 1e6), "tau": (0, 1), "clip_range": (0, 100),
    "train_freq": (1, 10**6), "target_update_interval": (1, 10**10),
    "exploration_fraction": (0, 1), "exploration_initial_eps": (0, 1), "exploration_final_eps": (0, 1),
}
#: Transitions one rollout of an on-policy algorithm holds (n_steps * n_envs), and layer widths.
MAX_ROLLOUT = 2**22
MAX_WIDTH = 8192
STRICTLY_POSITIVE = ("learning_rate", "max_grad_norm", "clip_range")


def parse_schedule(key: str, value, role: str):
    """A number, or ``lin_<number>`` for a linear decay to 0 (learning_rate only), as rl-baselines3-zoo
    reads it: the value times SB3's progress_remaining (1 -> 0). Each ``learn`` call of a phase
    ends at 0; with ``reset_num_timesteps=False`` a later phase starts where the run's step count
    puts it (e.g. 0.4 after 60k of 100k steps)."""
    if not (isinstance(value, str) and key == "learning_rate"):
        return value
    text = value.removeprefix("lin_")
    try:
        initial = float(text) if value.startswith("lin_") else math.nan
    except ValueError:
        initial = math.nan
    if not (math.isfinite(initial) and initial > 0):
        raise ConfigError(f"{role}.hyperparams.learning_rate = {value!r}; give a number > 0 or lin_<number > 0>, e.g. lin_1e-3")
    return LinearSchedule(initial, 0.0, 1.0)


def check_hyperparams(algo: str, hyperparams: dict, role: str, n_envs: int = 1) -> None:
    """Unknown constructor arguments and out-of-range values are config errors, found before any
    run folder exists."""
    schedule = parse_schedule("learning_rate", hyperparams.get("learning_rate"), role)
    if isinstance(schedule, LinearSchedule) and schedule.start > 1:
        raise ConfigError(f"{role}.hyperparams.learning_rate = {hyperparams['learning_rate']!r}; lin_<x> needs x in (0, 1]")
    for key, (low, high) in HYPERPARAM_RANGES.items():
        value = hyperparams.get(key)
        if value is None or isinstance(value, (str, list, tuple)):  # "auto", lin_..., train_freq [4, step]
            continue
        # math.isfinite of an int past 1e308 raises OverflowError: only floats can be inf or nan
        bad = not isinstance(value, (int, float)) or isinstance(value, bool)
        bad = bad or (isinstance(value, float) and not math.isfinite(value))
        bad = bad or value < low or value > high or (key in STRICTLY_POSITIVE and value == 0)
        if bad:
            allowed = f"{'>' if key in STRICTLY_POSITIVE else '>='} {low} and <= {high:g}"
            if high <= 1:  # a fraction: the interval reads best
                allowed = f"in ({low}, {high}]" if key in STRICTLY_POSITIVE else f"in [{low}, {high}]"
            raise ConfigError(f"{role}.hyperparams.{key} = {quote(value)}; it must be a number {allowed}")
    n_steps = hyperparams.get("n_steps")
    if isinstance(n_steps, int) and n_steps * n_envs > MAX_ROLLOUT:
        raise ConfigError(f"{role}.hyperparams.n_steps = {n_steps} with n_envs = {n_envs}: a rollout of "
                          f"{n_steps * n_envs} transitions; at most {MAX_ROLLOUT}")
    check_widths(hyperparams.get("policy_kwargs"), role)
    cls = algo_class(algo)
    signature = inspect.signature(cls.__init__).parameters
    valid = sorted(p for p in signature if p not in ("self", "env"))
    valid = [p for p in valid if p not in ("seed", "tensorboard_log", "device", "verbose", "_init_setup_model")]
    unknown = sorted(set(hyperparams) - set(valid))
    if unknown:
        raise ConfigError(f"{role}.hyperparams: unknown {algo} hyperparameter(s) {unknown}; valid hyperparameters: {valid}")
    for key, value in hyperparams.items():
        if key == "policy" or (key == "learning_rate" and isinstance(value, str)):  # a name; lin_<x>: checked above
            continue
        check_type(f"{role}.hyperparams.{key}", value, signature[key].annotation)
    policy = hyperparams.get("policy", DEFAULT_POLICY.get(algo, "MlpPolicy"))
    if not isinstance(policy, str) or policy not in cls.policy_aliases:
        raise ConfigError(f"{role}.hyperparams.policy = {quote(policy)}; valid for {algo}: {sorted(cls.policy_aliases)}")
    policy_kwargs = hyperparams.get("policy_kwargs")
    if isinstance(policy_kwargs, dict):
        accepted = _init_parameters(cls.policy_aliases[policy])
        given = resolve_policy_classes(policy_kwargs, role)
        fixed = ("self", "observation_space", "action_space", "lr_schedule")  # the algorithm passes these
        valid = sorted(p for p in accepted if p not in fixed)
        unknown = sorted(set(given) - set(valid))
        if unknown:
            raise ConfigError(f"{role}.hyperparams.policy_kwargs: unknown {policy} argument(s) {unknown}; valid: {valid}")
        for key, value in given.items():
            check_type(f"{role}.hyperparams.policy_kwargs.{key}", value, accepted[key].annotation)
        # the keyword arguments the policy passes on to a class of its own: the same checks, one level down
        for kwargs_key, class_key in (("optimizer_kwargs", "optimizer_class"), ("features_extractor_kwargs", "features_extractor_class")):
            kwargs = given.get(kwargs_key)
            klass = given.get(class_key, accepted[class_key].default if class_key in accepted else None)
            if not isinstance(kwargs, dict) or not isinstance(klass, type):
                continue
            taken = _init_parameters(klass)
            valid = sorted(set(taken) - {"self", "params", "observation_space", "layout"})  # passed by SB3 or build_model
            unknown = sorted(set(kwargs) - set(valid))
            if unknown:
                raise ConfigError(f"{role}.hyperparams.policy_kwargs.{kwargs_key}: unknown {klass.__name__} argument(s) "
                                  f"{unknown}; valid: {valid}")
            for key, value in kwargs.items():
                check_type(f"{role}.hyperparams.policy_kwargs.{kwargs_key}.{key}", value, taken[key].annotation)


def _init_parameters(policy_class) -> dict[str, inspect.Parameter]:
    """The keyword arguments a policy class takes: its ``__init__``'s, and where that passes
    ``**kwargs`` on, its bases' too."""
    accepted: dict[str, inspect.Parameter] = {}
    for klass in policy_class.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters
        accepted |= {k: p for k, p in params.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD) and k not in accepted}
        if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
            break
    return accepted


def check_type(key: str, value, annotation) -> None:
    """``value`` (a YAML value) is one of the types ``annotation`` (of an SB3 signature) names, or a
    ConfigError that names ``key``: SB3 itself fails later with a TypeError that names none."""
    if _fits(annotation, value) is False:
        wanted = re.sub(r"\b(?:[a-z_][a-z0-9_]*\.)+(?=[A-Za-z_])", "", inspect.formatannotation(annotation))
        hint = ""
        if isinstance(value, str) and _fits(annotation, 0.5):
            try:
                float(value)
                hint = f" (YAML reads {value} as text: write it with a dot, e.g. 1.0e-5)"
            except ValueError:
                pass
        raise ConfigError(f"{key} = {quote(value)}; it must be of type {wanted}{hint}")


def _fits(annotation, value) -> bool | None:
    """Whether a YAML value is of the type ``annotation`` (a union: of one of its members); None
    where the annotation is a form this does not read: the constructor decides."""
    import collections.abc
    import types
    import typing

    if annotation in (inspect.Parameter.empty, typing.Any):
        return True
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        fits = [_fits(a, value) for a in args]
        return True if True in fits else (None if None in fits else False)
    simple = {type(None): lambda v: v is None, bool: lambda v: isinstance(v, bool), str: lambda v: isinstance(v, str),
              int: lambda v: isinstance(v, int) and not isinstance(v, bool),
              float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)}
    if annotation in simple:
        return simple[annotation](value)
    if annotation is dict or origin is dict:
        fits = [_fits(args[1], v) for v in value.values()] if isinstance(value, dict) and len(args) == 2 else []
        return isinstance(value, dict) and False not in fits
    if origin in (list, tuple) or annotation in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            pairs = list(zip(args, value)) if len(args) == len(value) else None
        else:
            pairs = [(args[0], v) for v in value] if args else []
        return pairs is not None and False not in [_fits(a, v) for a, v in pairs]
    if origin is type:
        return isinstance(value, type)
    if origin is collections.abc.Callable or annotation is collections.abc.Callable:
        return callable(value)
    if isinstance(annotation, type):  # a class of SB3's or torch's: no YAML value is one
        return isinstance(value, annotation)
    return None


#: Classes policy_kwargs may name in YAML, as rl-baselines3-zoo reads them ("ReLU", "nn.ReLU" or
#: "torch.nn.ReLU"; "Adam", "optim.Adam" or "torch.optim.Adam").
POLICY_CLASSES = {"activation_fn": "torch.nn", "optimizer_class": "torch.optim"}


def resolve_policy_classes(policy_kwargs: dict, role: str) -> dict:
    """``policy_kwargs`` with the class names of POLICY_CLASSES (and features_extractor_class) given
    as strings replaced by the classes; an unknown name is a ConfigError with the valid ones."""
    import torch

    resolved = dict(policy_kwargs)
    for key, module in POLICY_CLASSES.items():
        name = resolved.get(key)
        if not isinstance(name, str):
            continue
        owner = torch.nn if module == "torch.nn" else torch.optim
        base = torch.nn.Module if module == "torch.nn" else torch.optim.Optimizer
        valid = sorted(n for n in dir(owner) if isinstance(getattr(owner, n), type) and issubclass(getattr(owner, n), base)
                       and (module != "torch.nn" or getattr(owner, n).__module__ == "torch.nn.modules.activation"))
        short = name.removeprefix("torch.").removeprefix(module.split(".")[1] + ".")
        if short not in valid:
            hint = difflib.get_close_matches(short, valid, n=1, cutoff=0.5) or [n for n in valid if n.lower() == short.lower()]
            did = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ConfigError(f"{role}.hyperparams.policy_kwargs.{key} = {quote(name)}{did}; valid: {valid}")
        resolved[key] = getattr(owner, short)
    extractor = resolved.get("features_extractor_class")
    if isinstance(extractor, str):
        if extractor not in FEATURES_EXTRACTORS:
            raise ConfigError(f"{role}.hyperparams.policy_kwargs.features_extractor_class = {extractor!r}; "
                              f"valid: {sorted(FEATURES_EXTRACTORS)}")
        resolved["features_extractor_class"] = FEATURES_EXTRACTORS[extractor]
    return resolved


def check_widths(policy_kwargs, role: str) -> None:
    """Layer sizes in policy_kwargs (every integer under net_arch, and keys such as lstm_hidden_size
    or n_lstm_layers) in [1, MAX_WIDTH]: torch fails on -1 and 10^6 asks for a terabyte of weights."""

    def sizes(node, where: str, in_arch: bool):
        if isinstance(node, dict):
            for k, v in node.items():
                yield from sizes(v, f"{where}.{k}", in_arch or k == "net_arch")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                yield from sizes(v, f"{where}[{i}]", in_arch)
        elif isinstance(node, int) and not isinstance(node, bool) and (in_arch or where.endswith(("_size", "_dim", "_layers"))):
            yield where, node

    for where, v in sizes(policy_kwargs or {}, f"{role}.hyperparams.policy_kwargs", False):
        if not 1 <= v <= MAX_WIDTH:
            raise ConfigError(f"{where} = {quote(v)}; a layer size must be an integer in [1, {MAX_WIDTH}]")


def check_constructible(cfg: TrainConfig) -> None:
    """Build both models once on a one-env copy of their view, so that a bad hyperparameter value
    (or policy_kwargs entry) stops the command before any run folder exists."""
    for role in ("defender", "attacker"):
        algo = getattr(cfg, role)
        check_hyperparams(algo.algo, algo.hyperparams, role, algo.n_envs)
        env = make_role_env(cfg, role, 1, 0)
        try:
            with warnings.catch_warnings():  # e.g. PPO's batch-size hint, about this one-env copy only
                warnings.simplefilter("ignore", UserWarning)
                build_model(algo.algo, algo.hyperparams, env, seed=0, tensorboard_log=None)
        except ConfigError as e:
            raise ConfigError(f"{role}: {e}") from None
        finally:
            env.close()


#: benchmarks/train_speed.py --trim-ab turns it off for the A/B; the results are the same either way
TRIM_SB3_OVERHEAD = True


def build_model(algo: str, hyperparams: dict, env, seed: int, tensorboard_log: str | None):
    cls = algo_class(algo)
    hp = copy.deepcopy(hyperparams)  # SB3 writes into policy_kwargs (A2C adds its optimizer class)
    policy = hp.pop("policy", DEFAULT_POLICY.get(algo, "MlpPolicy"))
    if "learning_rate" in hp:
        hp["learning_rate"] = parse_schedule("learning_rate", hp["learning_rate"], "hyperparams")
    if isinstance(hp.get("train_freq"), list):  # YAML has no tuples: [4, step] is SB3's (4, "step")
        hp["train_freq"] = tuple(hp["train_freq"])
    policy_kwargs = hp.get("policy_kwargs")
    extractor = policy_kwargs.get("features_extractor_class") if isinstance(policy_kwargs, dict) else None
    if isinstance(policy_kwargs, dict):  # YAML names classes: resolve them, as the zoo does
        policy_kwargs = hp["policy_kwargs"] = resolve_policy_classes(policy_kwargs, "hyperparams")
    # these decode the observation by the env's own layout
    if policy == "LstmHistoryPolicy" or (isinstance(extractor, str) and "layout" in inspect.signature(FEATURES_EXTRACTORS[extractor]).parameters):
        kwargs = hp.setdefault("policy_kwargs", {}).setdefault("features_extractor_kwargs", {})
        if not isinstance(kwargs, dict):
            raise ConfigError(f"policy_kwargs.features_extractor_kwargs = {quote(kwargs)}; give a mapping, e.g. {{features_dim: 64}}")
        kwargs["layout"] = env.env_method("observation_layout")[0]
    try:
        model = cls(policy, env, seed=seed, tensorboard_log=tensorboard_log, device=DEVICE, verbose=0, **hp)
    except Exception as e:  # an unknown policy_kwargs entry, a RuntimeError of torch, a MemoryError
        raise ConfigError(f"{algo} hyperparameters {quote(hp)}: {type(e).__name__}: {one_line(e, 300)}") from None
    if tensorboard_log is None:
        # without it SB3's learn() makes an empty $TMPDIR/SB3-<time> folder at every call
        model.set_logger(Logger(folder=None, output_formats=[]))
    if TRIM_SB3_OVERHEAD:
        trim_sb3_overhead(model)
    return model


def load_model(cfg: TrainConfig, role: str, path: str | Path, env=None, trust_pickle: bool = False):
    """``role``'s model saved at ``path``, rebuilt from the validated agent config its file names on
    ``cfg``'s scenario (``env``: the VecEnv it trains in; None: a one-env copy, for playing only).
    No object is unpickled (hwattack.model_files); ``trust_pickle`` also takes an SB3 ``.zip``
    (with cfg's algorithm for ``role``), whose loading runs the code it holds."""
    path = Path(path)
    if trust_pickle and (path.suffix == ".zip" or model_files.is_sb3_zip(path)):
        kwargs = {} if env is None else {"env": env}
        model = model_files.load_sb3_zip(algo_class(getattr(cfg, role).algo), path, **kwargs)
    else:
        state = model_files.read_model_file(path, role)
        agent = model_files.agent_of(state, path)
        built = cfg.model_copy(update={role: agent})
        play_env = make_role_env(built, role, 1, 0) if env is None else env
        try:
            seed = state["attributes"].get("seed")
            with warnings.catch_warnings():  # e.g. PPO's batch-size hint, about a one-env copy
                warnings.simplefilter("ignore", UserWarning)
                model = build_model(agent.algo, agent.hyperparams, play_env, seed if isinstance(seed, int) else 0, None)
            model_files.restore(model, state, path)
        finally:
            if env is None:
                play_env.close()
        if env is None:
            model.env = None  # as an SB3 model loaded without an env: it plays, it does not learn
        return model
    if TRIM_SB3_OVERHEAD:
        trim_sb3_overhead(model)
    return model


def save_model(cfg: TrainConfig, role: str, model, path: str | Path) -> Path:
    """``role``'s model to ``path`` (a ``.pt`` file of hwattack.model_files), atomically."""
    return model_files.save_model(model, path, role, getattr(cfg, role))


def save_run_models(run: str | Path, cfg: TrainConfig, defender, attacker) -> None:
    """A run folder's trained models: ``defender.pt`` and ``attacker.pt``."""
    save_model(cfg, "defender", defender, model_files.model_path(run, "defender"))
    save_model(cfg, "attacker", attacker, model_files.model_path(run, "attacker"))


def load_run_model(run: str | Path, cfg: TrainConfig, role: str, trust_pickle: bool = False):
    """A run folder's trained model of ``role``: ``role.pt``; an earlier version's SB3 ``role.zip``
    only with ``trust_pickle`` (its loading runs the code it holds)."""
    path, legacy = model_files.model_path(run, role), Path(run) / f"{role}.zip"
    if not path.is_file() and legacy.is_file():
        if not trust_pickle:
            raise ConfigError(f"{legacy} is an SB3 model file of an earlier version, whose loading unpickles (runs) "
                              "the code it holds; pass --trust-pickle to load it, only if you trust where it came from")
        return load_model(cfg, role, legacy, trust_pickle=True)
    return load_model(cfg, role, path)


def role_env_config(cfg: TrainConfig, role: str) -> dict:
    """The scenario as ``role``'s learner sees it: its own history length, the other role embedded."""
    algo = getattr(cfg, role)
    env_config = {**cfg.scenario.model_dump(), "player": role}
    env_config["opponent"] = "none" if role == "defender" else "inverse_variance"
    if role == "attacker":  # the learning attacker's own threat model
        env_config["attack"] = {**env_config["attack"], "surface": cfg.learned_attacker_surface,
                                "max_attacked": cfg.learned_attacker_max_attacked}
    elif cfg.schedule.attack_sign == "random":
        env_config["attack"] = {**env_config["attack"], "sign": "random"}
    if algo.history is not None:
        env_config["observation"] = {**env_config["observation"], "history": algo.history}
    return env_config


#: Train on the batched engine (hwattack.envs.batched) wherever it plays the scenario: every pair of
#: the VecEnv stepped as arrays, step for step the FollowEnvs' game (tests/test_platoon.py).
#: benchmarks/train_speed.py --no-batched-pairs turns it off to measure what it saves.
BATCHED_PAIRS = True


def make_role_env(cfg: TrainConfig, role: str, n_envs: int, seed: int):
    """``role``'s training VecEnv. A pair's: ``n_envs`` pairs of the batched engine (FollowEnvs in a
    GameVecEnv for what it does not play: the idm law, the opt-in feedback through the weights, or
    with BATCHED_PAIRS off; a discrete-action algorithm's grid indices are mapped to moves on either).
    A platoon's: the defender's view (one slot per follower of n_envs // followers platoons, at least
    one) or the attacker's (n_envs platoons)."""
    algo = getattr(cfg, role)
    followers = cfg.scenario.platoon.followers
    discrete = algo.algo in DISCRETE_ALGOS
    if followers > 1 and discrete:
        raise ConfigError(f"{role}.algo {algo.algo!r}: the platoon trains continuous-action algorithms only "
                          f"(valid: {[a for a in ALGOS if a not in DISCRETE_ALGOS]})")
    if followers > 1 or (BATCHED_PAIRS and batchable(cfg.scenario)):
        count = max(1, n_envs // followers) if role == "defender" else n_envs
        platoon = Platoon(cfg.scenario, role, role_env_config(cfg, role), count)
        platoon.batch.step_info_keys = TRAINING_INFO_KEYS
        vec_env = PlatoonVecEnv(platoon) if role == "defender" else PlatoonAttackerVecEnv(platoon)
        vec_env.seed(seed)
        if discrete:
            from hwattack.paper_dqn import DiscreteVecActions

            vec_env = DiscreteVecActions(vec_env, role, algo.action_grid)
        return VecMonitor(vec_env)  # the episode returns and lengths SB3 logs, as Monitor gives a GameVecEnv
    wrapper, wrapper_kwargs = None, None
    if discrete:
        from hwattack.paper_dqn import DiscreteGameActions

        wrapper, wrapper_kwargs = DiscreteGameActions, {"role": role, "grid": algo.action_grid}
    return make_vec_env(
        FollowEnv, n_envs=n_envs, seed=seed, env_kwargs={"config": role_env_config(cfg, role)},
        vec_env_cls=GameVecEnv, wrapper_class=wrapper, wrapper_kwargs=wrapper_kwargs,
    )


def set_pool(vec_env, pool: list[Callable[[], Player]], probabilities=None) -> None:
    """The embedded opponents of ``vec_env`` (a pair's GameVecEnv or a platoon's view), drawn per episode."""
    vec_env.set_pool(pool, probabilities)


def scripted(specs: list[str], role: str = "attacker") -> list[Callable[[], Player]]:
    """One factory per entry, repeats kept: a spec listed twice is drawn twice as often."""
    return [spec_factory(spec, role) for spec in specs]


def frozen_player(model, role: str, name: str, surface: list[str] | None = None,
                  max_attacked: int | None = None) -> Callable[[], Player]:
    return model_factory(model, role, name, surface, max_attacked)


def learned_player(cfg: TrainConfig, model, role: str, name: str = "learned") -> Callable[[], Player]:
    """A run's trained model of ``role`` as a player factory; an attacker keeps the threat model it
    was trained under (schedule.attacker_max_attacked)."""
    if role == "defender":
        return frozen_player(model, role, name)
    return frozen_player(model, role, name, cfg.learned_attacker_surface, cfg.learned_attacker_max_attacked)


@dataclass
class Phase:
    name: str
    role: str
    steps: int
    seconds: float
    episodes: list[dict] = field(default_factory=list)
    curve: list[list[float]] = field(default_factory=list)

    def summary(self) -> dict:
        """What the phase did: deterministic for a given seed (wall-clock figures are in timing())."""
        out = {"phase": self.name, "role": self.role, "steps": self.steps, "episodes": len(self.episodes)}
        for key in ("mean_abs_deviation", "mean_regret", "collided"):
            if self.episodes:
                out[f"train/{key}"] = float(np.mean([e[key] for e in self.episodes]))
        out["curve"] = self.curve  # [learner's env steps, mean |deviation| per step of the chunk]
        return out

    def timing(self) -> dict:
        rate = round(self.steps / self.seconds, 1) if self.seconds > 0 else None
        return {"phase": self.name, "seconds": round(self.seconds, 3), "env_steps_per_s": rate}


@dataclass(frozen=True)
class PlannedPhase:
    index: int
    name: str
    role: str  # the player that learns
    round: int  # 0 for the warm-up
    steps: int


def schedule_plan(cfg: TrainConfig) -> list[PlannedPhase]:
    """The schedule as a list of phases: warm-up, then per round the attacker and the defender."""
    s = cfg.schedule
    plan = [PlannedPhase(0, "warm-up", "defender", 0, s.warmup_steps)]
    for r in range(1, s.rounds + 1):
        if s.attacker_steps > 0:
            plan.append(PlannedPhase(len(plan), f"round {r} attacker", "attacker", r, s.attacker_steps))
        plan.append(PlannedPhase(len(plan), f"round {r} defender", "defender", r, s.defender_steps))
    return plan


def scale_schedule(cfg: TrainConfig, timesteps: int) -> TrainConfig:
    """The schedule scaled to ``timesteps`` env steps, give or take one rollout, in whole rollouts
    (so that what is asked is what trains): the rounds' phases keep their share, rounded to whole
    rollouts, and the warm-up takes the rest. Every phase keeps at least one rollout; where that
    (or rounds without a warm-up to take the rest) cannot come within one rollout of
    ``timesteps``, it is a ConfigError that says by how much, not a silently larger run."""
    s = cfg.schedule
    total = s.total_steps
    if total == 0:
        raise ConfigError("--timesteps: the schedule has no steps to scale (all step counts are 0)")
    d, a = rollout_size(cfg.defender), rollout_size(cfg.attacker)
    f = timesteps / total

    def rollouts(steps: int, chunk: int) -> int:
        return max(1, round(steps * f / chunk)) if steps > 0 else 0

    per_round = {"defender_steps": rollouts(s.defender_steps, d) * d, "attacker_steps": rollouts(s.attacker_steps, a) * a}
    if s.rounds == 0:
        per_round = {"defender_steps": s.defender_steps, "attacker_steps": s.attacker_steps}
    rest = timesteps - s.rounds * sum(per_round.values())
    if s.warmup_steps > 0:
        warmup = max(1, round(rest / d)) * d
    else:  # no warm-up to take the rest: the defender's phases take it
        warmup = 0
        if s.rounds and s.defender_steps > 0:
            share = per_round["defender_steps"] + rest / s.rounds
            per_round["defender_steps"] = max(1, round(share / d)) * d
    update = {"warmup_steps": warmup, **per_round}
    try:
        scaled = TrainConfig.model_validate({**cfg.model_dump(), "schedule": {**s.model_dump(), **update}})
    except ValidationError as e:
        raise ConfigError(f"--timesteps {timesteps}: {format_validation_error(e)}") from None
    taken, slack = schedule_env_steps(scaled), max(d, a if s.rounds and s.attacker_steps else 0)
    if abs(taken - timesteps) > slack:
        least = (d if s.warmup_steps else 0) + s.rounds * ((a if s.attacker_steps else 0) + (d if s.defender_steps else 0))
        why = (f"every phase takes at least one rollout ({'a warm-up and ' if s.warmup_steps else ''}schedule.rounds = "
               f"{s.rounds} round(s) of {'attacker + ' if s.attacker_steps else ''}defender; rollouts of {d} defender"
               f"{f' and {a} attacker' if s.attacker_steps else ''} env steps), so the least it trains is {least}")
        if taken < least + slack and s.warmup_steps:
            hint = f"give --timesteps >= {least} or fewer schedule.rounds"
        else:
            why = (f"without a warm-up to take the rest, each of the {s.rounds} round(s) trains whole defender rollouts "
                   f"of {d} env steps, {taken} in all")
            hint = f"give --timesteps {taken} or a schedule.warmup_steps > 0"
        raise ConfigError(f"--timesteps {timesteps}: {why}: {abs(taken - timesteps)} env steps "
                          f"{'more' if taken > timesteps else 'fewer'} than asked; {hint}")
    return scaled


def phase_seed(seed: int, index: int) -> int:
    """Every phase starts from its own seed (and fresh env resets), so that a phase's outcome
    depends only on the models it starts from: a resumed run repeats an uninterrupted one."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0] % (2**31 - 1))


@dataclass
class TrainResult:
    defender: object
    attacker: object
    attacker_steps: int
    phases: list[dict]  # Phase.summary() of every phase that took steps
    timings: list[dict]  # Phase.timing() of the same phases (of this process, when resumed)
    snapshots: list[Path]
    validation: dict | None = None  # BestDefenderCallback.state_dict() and the step kept
    searched: list[dict] = field(default_factory=list)  # the rounds' searched attacks (schedule.search_trials)


def whole_rollouts(steps: int, chunk: int) -> int:
    """``steps`` rounded up to whole chunks of ``chunk`` env steps (0 stays 0)."""
    return math.ceil(steps / chunk) * chunk if steps > 0 else 0


def rollout_size(agent) -> int:
    """Env steps of one ``learn`` chunk for an agent config: n_steps * n_envs on-policy, n_envs off."""
    n_steps = agent.hyperparams.get("n_steps")
    return int(n_steps) * agent.n_envs if n_steps else agent.n_envs


def schedule_env_steps(cfg: TrainConfig) -> int:
    """The env steps the schedule really takes, each phase rounded up to whole rollouts (as
    :func:`effective_steps` does for a built model)."""
    s, d, a = cfg.schedule, rollout_size(cfg.defender), rollout_size(cfg.attacker)
    return whole_rollouts(s.warmup_steps, d) + s.rounds * (
        whole_rollouts(s.attacker_steps, a) + whole_rollouts(s.defender_steps, d))


def effective_steps(model, steps: int) -> int:
    """Env steps that ``model.learn(steps)`` really takes: on-policy algorithms collect whole
    rollouts of n_steps * n_envs, off-policy ones whole vec-env steps."""
    return whole_rollouts(steps, model.n_steps * model.n_envs if hasattr(model, "n_steps") else model.n_envs)


CHECKPOINT = "checkpoint"
MANIFEST = "manifest.json"
CHECKPOINT_FORMAT = 3  # 3: model files without pickles (hwattack.model_files)


class Checkpoint:
    """The state at a phase boundary: both models (with optimiser state, and replay buffers for
    off-policy algorithms), the best validated defender, the attacker snapshots so far and the phase
    summaries. Saved after every phase, so an interrupted run loses at most the phase in progress.

    One atomic unit, whatever kills the process when: every file goes into a fresh folder
    ``checkpoint-<k>/`` and is synced, then its ``manifest.json`` (the size and SHA-256 of each
    file, and of the snapshots it names) last; only then is the symlink ``checkpoint`` renamed to
    point at it. Until that rename the previous unit is the checkpoint, after it the new one (and
    the old one is deleted). A resume verifies every hash and refuses anything else.
    """

    def __init__(self, run: Path):
        self.run = run
        self.dir = run / CHECKPOINT  # the symlink to the current unit
        self.manifest = self.dir / MANIFEST
        #: the best validated defender so far, written in the middle of a phase (each unit keeps a copy)
        self.best_path = model_files.model_path(run, "defender_best")

    def exists(self) -> bool:
        return self.manifest.is_file()

    def save(self, cfg: TrainConfig, completed: int, defender, attacker, phases: list[dict], timings: list[dict],
             snapshots: list[Path], validation: dict | None = None, searched: list[dict] | None = None) -> None:
        unit = self.run / f"{CHECKPOINT}-{completed}"
        current = self._current_unit()
        assert unit.name != current, "a unit is never rewritten"
        self._prune(keep=current)  # units of saves killed before their rename
        unit.mkdir()
        try:
            for role, model in (("defender", defender), ("attacker", attacker)):
                self._write(model_files.model_path(unit, role), functools.partial(save_model, cfg, role, model))
                if getattr(model, "replay_buffer", None) is not None:
                    self._write(unit / f"{role}_replay{model_files.REPLAY_SUFFIX}",
                                functools.partial(model_files.save_replay_buffer, model))
            if self.best_path.is_file():
                self._write(unit / self.best_path.name, lambda path: shutil.copyfile(self.best_path, path))
            state = {
                "completed": completed,
                "phases": phases,
                "timings": timings,
                "snapshots": [str(p.relative_to(self.run)) for p in snapshots],
                "validation": validation,
                "searched": searched or [],
            }
            self._write(unit / "state.json", lambda path: Path(path).write_text(json.dumps(state, indent=2) + "\n"))
            files = {p.name: _digest(p) for p in sorted(unit.iterdir())}
            files |= {str(p.relative_to(self.run)): _digest(p) for p in snapshots}
            manifest = {"format": CHECKPOINT_FORMAT, "completed": completed, "files": files}
            self._write(unit / MANIFEST, lambda path: Path(path).write_text(json.dumps(manifest, indent=2) + "\n"))
            _fsync_dir(unit)
            self._commit(unit)
        except BaseException:
            if self._current_unit() != unit.name:
                shutil.rmtree(unit, ignore_errors=True)
            raise
        self._prune(keep=unit.name)

    @staticmethod
    def _write(path: Path, write: Callable[[Path], None]) -> None:
        """One file of a unit: written, then synced (the manifest that follows vouches for it)."""
        with naming(path):
            write(path)
            with open(path, "rb+") as f:
                os.fsync(f.fileno())

    def _commit(self, unit: Path) -> None:
        """The rename that makes ``unit`` the checkpoint: a new symlink renamed over the old one."""
        tmp = self.run / f".{CHECKPOINT}.{unit.name}.tmp"
        tmp.unlink(missing_ok=True)
        with naming(self.dir):
            os.symlink(unit.name, tmp)  # relative: the run folder can be moved
            try:
                os.replace(tmp, self.dir)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            _fsync_dir(self.run)

    def _prune(self, keep: str | None) -> None:
        for p in self.run.glob(f"{CHECKPOINT}-*"):
            if p.name != keep:
                shutil.rmtree(p, ignore_errors=True)
        for p in self.run.glob(f".{CHECKPOINT}.*.tmp"):  # a link a killed commit left
            p.unlink(missing_ok=True)

    def _current_unit(self) -> str | None:
        return os.readlink(self.dir) if self.dir.is_symlink() else None

    def verify(self) -> tuple[Path, dict]:
        """The current unit, with every hash checked, and its state; else a ConfigError that says
        what is wrong (the run folder is left as it is)."""
        if self.dir.is_dir() and not self.dir.is_symlink():
            raise ConfigError(f"cannot resume: {self.dir} is a checkpoint of an older format (a folder, not a link "
                              "to a verified unit); start the run again")
        if not self.dir.is_symlink():
            raise ConfigError(f"cannot resume: {self.run} holds no complete checkpoint (no {CHECKPOINT} link)")
        target = os.readlink(self.dir)
        unit = self.run / target
        if "/" in target or not unit.is_dir():
            raise ConfigError(f"cannot resume: {self.dir} points at {target!r}, not a checkpoint unit of this run folder")
        manifest = read_json(unit / MANIFEST)
        files = manifest.get("files")
        if manifest.get("format") != CHECKPOINT_FORMAT or not isinstance(files, dict) or "state.json" not in files:
            raise ConfigError(f"cannot resume: {unit / MANIFEST} is not a checkpoint manifest of format {CHECKPOINT_FORMAT}")
        for name, expected in files.items():
            path = (unit if "/" not in name else self.run) / name
            if not path.is_file() or _digest(path) != expected:
                raise ConfigError(f"cannot resume: {path} is missing or differs from {unit / MANIFEST} "
                                  "(the checkpoint is damaged)")
        state = read_json(unit / "state.json")
        if state.get("completed") != manifest.get("completed") or not isinstance(state.get("phases"), list):
            raise ConfigError(f"cannot resume: {unit / 'state.json'} does not match {unit / MANIFEST}")
        return unit, state

    def load(self, cfg: TrainConfig, defender_env, attacker_env):
        unit, state = self.verify()
        self._prune(keep=unit.name)
        models = {}
        for role, env in (("defender", defender_env), ("attacker", attacker_env)):
            path = model_files.model_path(unit, role)
            try:
                models[role] = load_model(cfg, role, path, env=env)
                replay = unit / f"{role}_replay{model_files.REPLAY_SUFFIX}"
                if replay.is_file():
                    model_files.load_replay_buffer(models[role], replay)
            except ConfigError as e:
                raise ConfigError(f"cannot resume: {e}") from None
        # the best defender as it was at the boundary, not one the interrupted phase saved later
        best = unit / self.best_path.name
        if best.is_file():
            atomic_write_bytes(self.best_path, best.read_bytes())
        else:
            self.best_path.unlink(missing_ok=True)
        return state, models["defender"], models["attacker"]


def _digest(path: Path) -> dict:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"bytes": path.stat().st_size, "sha256": h.hexdigest()}


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


CANDIDATES = "candidates"  # the run folder's validated defenders with validation.keep_candidates


def keep_candidate(cfg: TrainConfig, run: Path, model, step: int) -> Path:
    """Save a validated defender as ``run/candidates/step_<step>.pt``."""
    (run / CANDIDATES).mkdir(exist_ok=True)
    return save_model(cfg, "defender", model, model_files.model_path(run / CANDIDATES, f"step_{step}"))


def train(
    cfg: TrainConfig,
    run: Path,
    seed: int,
    advance: Callable[[int], None] = lambda n: None,
    log: Callable[[str], None] = print,
    set_total: Callable[[int], None] = lambda n: None,
    stop: StopFlag | None = None,
    resume: bool = False,
    on_validation: Callable[[int, float], None] | None = None,
) -> TrainResult:
    """Run the schedule in ``run``; with ``resume``, continue from its checkpoint. ``on_validation``
    hears every validation score (a tuning trial prunes on it by raising).

    ``stop`` is polled at every env step: when it is set the phase in progress is dropped and
    :class:`~hwattack.interrupt.Interrupted` is raised; the checkpoint holds the last completed phase.
    """
    use_one_thread()
    stop = stop or StopFlag()
    sched = cfg.schedule
    tb = str(run / "tb")
    snapshots_dir = run / "snapshots"
    snapshots_dir.mkdir(exist_ok=True)
    checkpoint = Checkpoint(run)

    defender_env = make_role_env(cfg, "defender", cfg.defender.n_envs, seed)
    attacker_env = make_role_env(cfg, "attacker", cfg.attacker.n_envs, seed + seeds.ATTACKER_ENVS)
    if resume:
        state, defender, attacker = checkpoint.load(cfg, defender_env, attacker_env)
        completed, phases, timings = state["completed"], state["phases"], state["timings"]
        snapshot_paths = [run / p for p in state["snapshots"]]
        searched = state.get("searched", [])
        log(f"resuming after {completed} completed phase(s)")
    else:
        defender = build_model(cfg.defender.algo, cfg.defender.hyperparams, defender_env, seed, tb)
        attacker = build_model(cfg.attacker.algo, cfg.attacker.hyperparams, attacker_env, seed + seeds.ATTACKER_MODEL, tb)
        completed, phases, timings, snapshot_paths, searched = 0, [], [], [], []
        state = {}
        checkpoint.save(cfg, 0, defender, attacker, phases, timings, snapshot_paths)
    attacker_snapshots = [load_model(cfg, "attacker", p) for p in snapshot_paths]

    best_path = checkpoint.best_path
    selector = None

    def score(model):
        found: list[tuple[str, float]] = []
        value = validation_score(cfg, model, found)
        return (value, found[0][0]) if found else value  # the worst cell's name goes with the score

    if cfg.validation.every > 0:
        selector = BestDefenderCallback(
            score=score,
            save=functools.partial(save_model, cfg, "defender", path=best_path),
            every=cfg.validation.every,
            # on resume, the best score of the last completed phase (a better model saved in the
            # interrupted phase stays on disk and is only replaced by a better one)
            state=state.get("validation"),
            report=on_validation,
            keep=functools.partial(keep_candidate, cfg, run) if cfg.validation.keep_candidates else None,
            prefer_later_within=cfg.validation.prefer_later_within,
        )

    plan = schedule_plan(cfg)
    models = {"defender": defender, "attacker": attacker}
    set_total(sum(effective_steps(models[p.role], p.steps) for p in plan))
    advance(sum(effective_steps(models[p.role], p.steps) for p in plan[:completed]))
    progress = ScheduleProgressCallback(advance, stop=stop)

    def learn(model, phase: PlannedPhase) -> None:
        if phase.steps <= 0:
            return
        model.set_random_seed(phase_seed(seed, phase.index))
        model._last_obs = None  # start the phase from fresh, seeded env resets
        metrics = GameMetricsCallback(prefix="game" if phase.role == "defender" else "attack")
        validate = selector is not None and phase.role == "defender" and {
            "all": True, "rounds": phase.round > 0,
        }[cfg.validation.candidates]
        callbacks = [progress, metrics] + ([selector] if validate else [])
        start, before = time.perf_counter(), model.num_timesteps
        model.learn(phase.steps, callback=callbacks, reset_num_timesteps=False, tb_log_name=phase.role)
        stop.check(phase.name)
        taken = model.num_timesteps - before
        done = Phase(phase.name, phase.role, taken, time.perf_counter() - start, metrics.episodes, metrics.curve)
        phases.append(done.summary())
        timings.append(done.timing())
        dev = phases[-1].get("train/mean_abs_deviation")
        log(
            f"{phase.name}: {taken} steps in {done.seconds:.1f} s ({timings[-1]['env_steps_per_s']} env-steps/s)"
            + (f", train mean |deviation| {dev:.2f} m" if dev is not None else "")
        )

    def record(round_index: int) -> None:
        rec = cfg.recording
        if not rec.enabled or round_index % rec.every:
            return
        from hwattack.recording import record_episodes

        path = run / "recordings" / f"round{round_index}.rrd"
        summary = record_episodes(
            path,
            cfg.scenario,
            defender=frozen_player(defender, "defender", "learned"),
            attacker=spec_factory(rec.attack, "attacker"),
            episodes=rec.episodes,
            seed=cfg.evaluation.seed,
            frame_every=rec.frame_every,
            round_label=f"round {round_index}",
        )
        dev = np.mean([r.mean_abs_deviation for r in summary.results])
        log(f"recorded {path.relative_to(run)} against {rec.attack}: mean |deviation| {dev:.2f} m ({summary.seconds:.1f} s)")

    for phase in plan[completed:]:
        if phase.role == "attacker":
            frozen = _freeze(cfg, "defender", defender, model_files.model_path(snapshots_dir, f"defender_round{phase.round}"))
            set_pool(attacker_env, [frozen_player(frozen, "defender", f"defender@round{phase.round}")])
            learn(attacker, phase)
            path = model_files.model_path(snapshots_dir, f"attacker_round{phase.round}")
            attacker_snapshots.append(_freeze(cfg, "attacker", attacker, path))
            snapshot_paths.append(path)
        else:
            if phase.steps == 0:
                pass  # a warm-up of 0 steps learns nothing: it needs no (and may have no) attackers
            elif phase.round == 0:
                set_pool(defender_env, scripted(sched.warmup_pool))
            else:
                if sched.search_trials:
                    searched.append(search_round(cfg, defender, phase, seed, log))
                    timings.append({"phase": f"round {phase.round} search", "seconds": searched[-1]["seconds"],
                                    "env_steps_per_s": None})
                recent = attacker_snapshots[-sched.pool_snapshots :] if sched.pool_snapshots else []
                set_pool(defender_env, *attacker_pool(sched.pool_scripted, recent, sched.snapshot_probability,
                                                      cfg.learned_attacker_surface, cfg.learned_attacker_max_attacked,
                                                      searched_attackers(cfg, searched), sched.search_probability))
            learn(defender, phase)
            record(phase.round)
        checkpoint.save(cfg, phase.index + 1, defender, attacker, phases, timings, snapshot_paths,
                        selector.state_dict() if selector is not None else None, searched)

    defender_env.close()
    attacker_env.close()
    validation = None
    if selector is not None and selector.best_step is not None:
        validation = selector.state_dict() | {"kept_step": selector.best_step, "final_step": int(defender.num_timesteps)}
        unit = " m" if cfg.validation.aggregate == "mean" else "x the best reference"
        worst = selector.best_label  # the worst cell's name (validation.aggregate: worst)
        where = f", in {worst}" if worst else ""
        log(f"validation: kept the defender of step {selector.best_step} (score {selector.best_score:.3f}{unit}{where}; "
            f"the last, step {defender.num_timesteps}, scored {selector.history[-1][1]:.3f}{unit})")
        if worst and selector.best_score > WEAK_VALIDATION:
            log(f"warning: the kept defender's mean |deviation| under {worst} is {selector.best_score:.2f}x the best "
                f"reference's on the validation episodes: it is weak there; a longer run (--timesteps) or "
                f"another --seed may not be")
        defender = load_model(cfg, "defender", best_path)
    return TrainResult(defender, attacker, attacker.num_timesteps, phases, timings, snapshot_paths, validation,
                       [{k: v for k, v in x.items() if k != "seconds"} for x in searched])


def best_response_config(cfg: TrainConfig, threat: str | None = None) -> TrainConfig:
    """``cfg`` with the scenario's threat model replaced by the named one (config.THREAT_MODELS; None:
    the scenario's own) and the attacker learning in all of it, whatever ``schedule.attacker_max_attacked``
    restricted the run's own learning attacker to. The scripted spec
    lists become ``none``, valid under any threat model: a best response uses none of them."""
    attack = {} if threat is None else dict(THREAT_MODELS[threat])
    return TrainConfig.model_validate(deep_merge(cfg.model_dump(), {
        "scenario": {"attack": attack},
        "schedule": {"warmup_attackers": None, "pool_scripted": ["none"], "attacker_max_attacked": None},
        "validation": {"attacks": ["none"]}, "evaluation": {"attacks": ["none"]},
        "recording": {"attack": "none"},
    }))


def train_best_response(cfg: TrainConfig, defender: Callable[[], Player], steps: int, env_seed: int,
                        model_seed: int | None = None):
    """A fresh attacker (cfg's attacker algorithm and hyperparameters, on the sensors its learning
    attacker reaches) trained ``steps`` env steps against one frozen defender: the exploitability test."""
    env = make_role_env(cfg, "attacker", cfg.attacker.n_envs, env_seed)
    set_pool(env, [defender])
    model = build_model(cfg.attacker.algo, cfg.attacker.hyperparams, env, env_seed if model_seed is None else model_seed, None)
    model.learn(steps)
    env.close()
    return model


#: A kept defender whose worst validation cell is above this ratio to the best reference gets a
#: warning: the loosest of the defender-quality targets (docs/benchmarks.md) is 1.5x the oracle.
WEAK_VALIDATION = 1.5


def validation_score(cfg: TrainConfig, model, worst: list | None = None) -> float:
    """The defender's validation score (``validation.aggregate``): the mean over ``validation.attacks``
    of its mean |deviation| [m] on the validation seeds, or its worst ratio to the best reference
    (then ``worst``, when given, receives that cell's (name, ratio)).

    The evaluation engine polls the StopFlag in force at every step: once it is set (before or
    during the validation) nothing more is played and the score is +inf, which keeps no model; the
    training then drops the phase in progress at its own stop check (:func:`train`)."""
    from hwattack.evaluation import mean_abs_deviation_batched, stop_in_force
    from hwattack.interrupt import Interrupted

    v = cfg.validation
    stop = stop_in_force()
    if stop is not None and stop():
        return math.inf
    try:
        if v.aggregate == "mean":
            attackers = spec_factories(v.attacks, "attacker")
            scores = mean_abs_deviation_batched(cfg.scenario, ModelPlayer(model, "defender"), attackers, v.episodes, v.seed)
            return float(np.mean(list(scores.values())))
        learned = ModelPlayer(model, "defender")
        scores = {name: value for scenario, attackers in validation_cells(cfg)
                  for name, value in mean_abs_deviation_batched(scenario, learned, attackers, v.episodes, v.seed).items()}
        reference = _validation_reference(cfg)
    except Interrupted:
        return math.inf
    name, ratio = max(((name, scores[name] / reference[name]) for name in scores), key=lambda cell: cell[1])
    if worst is not None:
        worst.append((name, ratio))
    return ratio


def validation_cells(cfg: TrainConfig) -> list[tuple[ScenarioConfig, dict[str, Callable[[], Player]]]]:
    """The cells of ``validation.aggregate: worst``, grouped by the scenario they play in: the
    attacks in both signs (an attack without a sign once) and the held biases on every sensor of the
    surface, both signs."""
    from hwattack.players import ATTACKERS, FixedBiasAttack, validate_spec

    v, scenario = cfg.validation, cfg.scenario
    groups = []
    for sign in (1, -1):
        signed = scenario.model_copy(update={"attack": scenario.attack.model_copy(update={"sign": sign})})
        attackers = {f"{spec} ({sign:+d})": spec_factory(spec, "attacker") for spec in v.attacks
                     if sign == 1 or ATTACKERS[validate_spec(spec, "attacker")[0]].signed}
        attackers |= {f"{sensor} {sign * size:+g} tau": functools.partial(FixedBiasAttack, sign * size, (sensor,))
                      for sensor in scenario.attack.surface for size in v.held_biases}
        groups.append((signed, attackers))
    return groups


_VALIDATION_REFERENCE: dict[str, dict[str, float]] = {}


def _validation_reference(cfg: TrainConfig) -> dict[str, float]:
    """Per validation cell, the lower mean |deviation| of the oracle and of the best single sensor,
    computed once per game and validation set (every validation of a run plays the same episodes)."""
    from hwattack.evaluation import evaluate, summarize

    v = cfg.validation
    key = json.dumps([cfg.scenario.model_dump(mode="json"), v.model_dump(mode="json")], sort_keys=True)
    if key not in _VALIDATION_REFERENCE:
        references = spec_factories(["oracle", *(f"static:{s}" for s in cfg.scenario.attack.surface)], "defender")
        best: dict[str, float] = {}
        for scenario, attackers in validation_cells(cfg):
            for r in summarize(evaluate(scenario, references, attackers, v.episodes, v.seed)):
                best[r.attacker] = min(best.get(r.attacker, math.inf), r.mean_abs_deviation)
        _VALIDATION_REFERENCE[key] = best
    return _VALIDATION_REFERENCE[key]


def attacker_pool(scripted_specs: list[str], snapshots: list, snapshot_probability: float, surface=None,
                  max_attacked: int | None = None, searched: list[Callable[[], Player]] = (),
                  search_probability: float = 0.0):
    """Snapshots share p of the draws, searched attacks q, scripted attackers the rest; a group
    that is empty leaves its share to the others (in proportion)."""
    learned = [frozen_player(m, "attacker", f"attacker_snapshot{i}", surface, max_attacked) for i, m in enumerate(snapshots)]
    groups = [(scripted(scripted_specs), None), (learned, snapshot_probability), (list(searched), search_probability)]
    groups = [(members, share) for members, share in groups if members]
    if len(groups) == 1:
        return groups[0][0], None
    fixed = sum(share for _, share in groups if share is not None)
    pool, probs = [], []
    for members, share in groups:
        share = max(0.0, 1.0 - fixed) if share is None else share
        pool += members
        probs += [share / len(members)] * len(members)
    probs = np.asarray(probs)
    if probs.sum() <= 0:  # every non-empty group has a share of 0: draw uniformly
        return pool, None
    return pool, probs / probs.sum()


def search_threat_model(cfg: TrainConfig) -> ScenarioConfig:
    """The scenario with the learning attacker's threat model (schedule.attacker_max_attacked): the
    training search plays by the learning attacker's rules."""
    attack = cfg.scenario.attack.model_copy(update={"surface": list(cfg.learned_attacker_surface),
                                                    "max_attacked": cfg.learned_attacker_max_attacked})
    return cfg.scenario.model_copy(update={"attack": attack})


def search_round(cfg: TrainConfig, defender, phase: PlannedPhase, seed: int, log: Callable[[str], None]) -> dict:
    """The strongest parametric attack on the current defender from schedule.search_trials proposals,
    on episodes seeded from the run seed and the phase (a resumed run finds the same)."""
    from hwattack.search import describe, search_attack

    phase_key = phase_seed(seed, seeds.SEARCH_PHASE + phase.index)
    result = search_attack(search_threat_model(cfg), frozen_player(defender, "defender", "learned"),
                           trials=cfg.schedule.search_trials, seed=seeds.TRAINING_SEARCH + phase_key % 1_000_000,
                           sampler_seed=phase_key)
    found = {"round": phase.round, "attack": describe(result.params), "params": result.params,
             "search_regret": result.regret, "search_mean_abs_deviation": result.mean_abs_deviation,
             "trials": result.trials, "seconds": round(result.seconds, 1)}
    log(f"round {phase.round} search: {found['attack']} (mean |deviation| {result.mean_abs_deviation:.2f} m on its "
        f"search episodes, {result.trials} proposals in {result.seconds:.1f} s)")
    return found


def searched_attackers(cfg: TrainConfig, searched: list[dict]) -> list[Callable[[], Player]]:
    from hwattack.search import wave_attack

    most = cfg.learned_attacker_max_attacked
    return [functools.partial(wave_attack, x["params"], f"searched@round{x['round']}", most) for x in searched]


def _freeze(cfg: TrainConfig, role: str, model, path: Path):
    """An independent, frozen copy of ``role``'s ``model`` (saved to ``path`` as a snapshot artefact)."""
    save_model(cfg, role, model, path)
    return load_model(cfg, role, path)
