"""The best-response scan: the strongest of several adaptive attackers decides a defender's worst case.

One best response is an optimistic bound: a weak attacker makes a defender look robust. ATLA
(Zhang et al. 2021) therefore trains several attacker configurations against the frozen defender
and keeps the strongest; so does this scan. Its members are learned attackers, each an algorithm
with its hyperparameters (``configs/algos/<algo>.yaml``'s attacker section, plus a member's own
overrides) and a seed of its own, and the search-based attacker (:mod:`hwattack.search`). Every
member plays within the threat model it is given (the env projects each injection onto it).

A member is written ``ALGO`` or ``ALGO:key=value:key=value`` (attacker hyperparameters, values in
YAML), e.g. ``ppo:learning_rate=3e-4:gamma=0.9``.

The figure reported is ``scan regret / strongest scripted regret``: the defender's mean regret under
the strongest member over its mean regret under the strongest scripted attack of the same threat
model, both on the same held-out episodes. Above 1 the learned attackers found something that the
scripted ones miss.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

from pydantic import ValidationError

from hwattack.config import ALGOS, ConfigError, TrainConfig, algo_yaml, deep_merge, format_validation_error, parse_yaml

#: algorithm x hyperparameters x seed. No SAC: at 20,000 steps a SAC attacker decided no worst case
#: in 16 scans (beacon, all, switching) and stayed near the unattacked deviation, at 3-10x a PPO's
#: time (docs/benchmarks.md, "Which attackers the scan trains"); a second PPO at gamma 0.9 is cheap
DEFAULT_MEMBERS = ("recurrent-ppo", "ppo", "ppo:gamma=0.9")
SEARCH = "search"  # the name of the search-based member in results


@dataclass(frozen=True)
class Member:
    algo: str
    hyperparams: dict = field(default_factory=dict, hash=False)

    @property
    def name(self) -> str:
        extra = "".join(f":{k}={v}" for k, v in self.hyperparams.items())
        return f"{self.algo.replace('_', '-')}{extra}"


def parse_member(text: str) -> Member:
    """``ALGO[:key=value...]`` -> Member; a bad algorithm or pair is a ConfigError naming it."""
    algo, *pairs = [part.strip() for part in text.strip().split(":")]
    algo = algo.replace("-", "_")
    if algo not in ALGOS or algo == "paper_dqn":
        valid = [a.replace("_", "-") for a in ALGOS if a != "paper_dqn"]
        raise ConfigError(f"best-response scan member {text!r}: unknown attacker algorithm {algo!r}; valid choices: {valid}")
    hyperparams = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"best-response scan member {text!r}: {pair!r} is not key=value")
        parsed = parse_yaml(value, f"best-response scan member {text!r}", not_yaml=value)
        hyperparams[key.strip()] = _number(parsed) if isinstance(parsed, str) else parsed
    return Member(algo, hyperparams)


def _number(text: str):
    """YAML 1.1 reads 3e-4 as text (it wants 3.0e-4); a hyperparameter written so is meant as a number."""
    try:
        return float(text)
    except ValueError:
        return text


def parse_members(text: str | list[str]) -> list[Member]:
    items = text.split(",") if isinstance(text, str) else text
    return [parse_member(t) for t in items if t.strip()]


def check_size(members: list[Member], search_trials: int) -> None:
    if search_trials < 0:
        raise ConfigError(f"search trials must be >= 0, got {search_trials}")
    if not members and not search_trials:
        raise ConfigError("a best-response scan of size 0: give at least one member or search trials > 0")


def check_members(cfg: TrainConfig, members: list[Member]) -> None:
    """Build every member's attacker once, so that a bad hyperparameter stops before anything trains."""
    from hwattack.training import check_constructible

    for member in members:
        try:
            check_constructible(member_config(cfg, member))
        except ConfigError as e:
            raise ConfigError(f"best-response scan member {member.name}: {e}") from None


def member_config(cfg: TrainConfig, member: Member) -> TrainConfig:
    """``cfg`` (a best-response config) with the attacker replaced by the member's: the run's own
    attacker section when the member has its algorithm (with whatever --set changed in it), else
    the algorithm's YAML; then the member's own hyperparameters."""
    dumped = cfg.model_dump()
    if member.algo == cfg.attacker.algo:
        base = dumped["attacker"]
    else:
        base = {"algo": member.algo, **algo_yaml(member.algo).get("attacker", {})}
    attacker = deep_merge(base, {"hyperparams": dict(member.hyperparams)})
    dumped["attacker"] = attacker
    try:
        return TrainConfig.model_validate(dumped)
    except ValidationError as e:
        raise ConfigError(f"best-response scan member {member.name}: {format_validation_error(e)}") from None


def member_seed(seed: int, index: int) -> int:
    """The env and model seed of the scan's member ``index`` (its model: this + 1)."""
    return seed + 1000 * index


@dataclass
class Adaptive:
    """One adaptive attacker the scan produced, to be scored on held-out episodes."""

    name: str  # e.g. "best response ppo (seed 7)" or "search"
    attacker: Callable  # a factory of Players
    info: dict  # what it is, its steps or trials, its seconds


def best_response_scan(
    cfg: TrainConfig,
    defender: Callable,
    steps: int,
    seed: int,
    members: list[Member] | None = None,
    search_trials: int = 32,
    progress: Callable[[], None] = lambda: None,
) -> list[Adaptive]:
    """Train every member ``steps`` env steps against the frozen ``defender`` (member i on env and
    model seed :func:`member_seed`) and run the search, all in ``cfg.scenario``'s threat model."""
    from hwattack.players import model_factory
    from hwattack.search import describe, search_attack
    from hwattack.training import train_best_response

    members = [parse_member(m) for m in DEFAULT_MEMBERS] if members is None else members
    check_size(members, search_trials)
    out = []
    for i, member in enumerate(members):
        started = time.perf_counter()
        env_seed = member_seed(seed, i)
        model = train_best_response(member_config(cfg, member), defender, steps, env_seed, env_seed + 1)
        name = f"best response {member.name} (seed {env_seed})"
        out.append(Adaptive(name, model_factory(model, "attacker", name),
                            {"member": member.name, "seed": env_seed, "steps": int(model.num_timesteps),
                             "seconds": round(time.perf_counter() - started, 1)}))
        progress()
    if search_trials:
        result = search_attack(cfg.scenario, defender, trials=search_trials, sampler_seed=seed)
        out.append(Adaptive(SEARCH, result.attacker(SEARCH),
                            {"member": SEARCH, "attack": describe(result.params), "params": result.params,
                             "trials": search_trials, "search_regret": result.regret, "seconds": round(result.seconds, 1)}))
        progress()
    return out
