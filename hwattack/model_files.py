"""Model files that load without running code.

An SB3 ``.zip`` unpickles its ``data`` entry (the spaces, the policy class, the schedules) with
cloudpickle, so a crafted file runs whatever it holds the moment it is loaded. A model file of
this package holds tensors and plain values only, written with ``torch.save`` and read with
``torch.load(weights_only=True)``, which refuses every other object; the model is then rebuilt
from the validated agent config the file names (algorithm, hyperparameters), the way training
built it, and its parameters and counters are put in place. Replay buffers go to ``.npz`` files
read with ``allow_pickle=False``.

Contract of a model file (``MODEL_SUFFIX``): a dict with ``format`` (``FORMAT``), ``role``,
``agent`` (an :class:`~hwattack.config.AlgoConfig` as JSON data), ``params``
(``model.get_parameters()``: the state dicts of the policy and its optimizers), ``variables``
(SB3's other torch variables, e.g. SAC's ``log_ent_coef``) and ``attributes`` (the model's plain
counters: ``num_timesteps``, ``_n_updates``, exploration rate, ...).

SB3 ``.zip`` files (an earlier version's run folders, or models from elsewhere) load only through
:func:`load_sb3_zip`, the one explicit path that unpickles; the CLI reaches it with
``--trust-pickle`` and warns.
"""

from __future__ import annotations

import collections
import io
import pickle
import warnings
import zipfile
from pathlib import Path

import numpy as np

from hwattack.config import AlgoConfig, ConfigError, one_line
from hwattack.runs import atomic_write_bytes

MODEL_SUFFIX = ".pt"
REPLAY_SUFFIX = ".npz"
FORMAT = "hwattack-model-1"
PLAIN = (bool, int, float, str, type(None))
#: Attributes of an SB3 model never restored from a file: set from the config and the env at build.
#: (``seed`` is saved: the rebuild seeds with it, as SB3's own load does.)
_BUILT = frozenset({"n_envs", "device", "verbose", "tensorboard_log", "policy_kwargs", "_last_obs",
                    "_last_episode_starts", "_last_original_obs", "start_time", "_stats_window_size"})


def model_path(folder: str | Path, name: str) -> Path:
    """``folder/name.pt``: where a model of this package is saved."""
    return Path(folder) / f"{name}{MODEL_SUFFIX}"


def save_model(model, path: str | Path, role: str, agent: AlgoConfig) -> Path:
    """``model`` (an SB3 model built from ``agent``) to ``path``, atomically, with no pickled object."""
    import torch
    from stable_baselines3.common.save_util import recursive_getattr

    state_dicts, variables = model._get_torch_save_params()
    attributes = {k: v for k, v in vars(model).items() if k not in _BUILT and isinstance(v, PLAIN)}
    episodes = getattr(model, "ep_info_buffer", None)
    if isinstance(episodes, collections.deque):
        attributes["ep_info_buffer"] = [{k: float(v) for k, v in e.items()} for e in episodes]
    state = {
        "format": FORMAT,
        "role": role,
        "agent": agent.model_dump(mode="json"),
        "params": model.get_parameters(),
        "variables": {name: recursive_getattr(model, name) for name in variables},
        "attributes": attributes,
    }
    assert set(state["params"]) == set(state_dicts)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return atomic_write_bytes(path, buffer.getvalue())


def is_sb3_zip(path: str | Path) -> bool:
    """An SB3 model file (its ``data`` entry is unpickled on load), not one of this package."""
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False
    return "data" in names and "policy.pth" in names


def read_model_file(path: str | Path, role: str | None = None) -> dict:
    """The contents of a model file, read without unpickling any object; anything else (an SB3
    zip, a pickle with a payload, a truncated file, a model of the other role) is a ConfigError."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"model file {str(path)!r} does not exist")
    if is_sb3_zip(path):
        raise ConfigError(f"{path} is an SB3 model file, whose loading unpickles (runs) the code it holds; "
                          "pass --trust-pickle to load it, only if you trust where it came from")
    try:
        with warnings.catch_warnings():  # torch's note on a foreign pickle protocol: refused below anyway
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ConfigError(f"{path} is not a model file of this package: it holds objects other than tensors "
                          f"and plain values, and was not loaded ({one_line(e, 160)})") from None
    except Exception as e:  # truncated, not a zip, another format
        raise ConfigError(f"{path} is not a model file of this package ({type(e).__name__}: {one_line(e, 160)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ConfigError(f"{path} is not a model file of this package (no {FORMAT!r} format tag)")
    if role is not None and state.get("role") != role:
        raise ConfigError(f"{path} holds a {state.get('role')!r} model, not a {role!r} one")
    return state


def agent_of(state: dict, path: str | Path) -> AlgoConfig:
    """The validated agent config a model file was built from."""
    from pydantic import ValidationError

    from hwattack.config import format_validation_error

    try:
        return AlgoConfig.model_validate(state.get("agent"))
    except ValidationError as e:
        raise ConfigError(f"{path}: its agent config: {format_validation_error(e)}") from None


def restore(model, state: dict, path: str | Path) -> None:
    """Put a model file's parameters, torch variables and counters into ``model``, a model built
    from the file's agent config."""
    import torch
    from stable_baselines3.common.save_util import recursive_getattr, recursive_setattr

    try:
        model.set_parameters(state["params"], exact_match=True, device="cpu")
        for name, value in (state.get("variables") or {}).items():
            current = recursive_getattr(model, name)
            if value is None or current is None:
                continue
            if not isinstance(value, torch.Tensor) or value.shape != current.shape:
                raise ValueError(f"{name}: {type(value).__name__} does not fit {tuple(current.shape)}")
            recursive_setattr(model, f"{name}.data", value.data)
    except (KeyError, ValueError, RuntimeError, TypeError) as e:
        raise ConfigError(f"{path} does not fit the model its config builds ({type(e).__name__}: {one_line(e, 200)})") from None
    fresh = vars(model)
    for key, value in (state.get("attributes") or {}).items():
        if key == "ep_info_buffer" and isinstance(fresh.get(key), collections.deque) and isinstance(value, list):
            fresh[key].clear()
            fresh[key].extend(dict(e) for e in value if isinstance(e, dict))
        elif key in fresh and key not in _BUILT and isinstance(fresh[key], PLAIN) and isinstance(value, PLAIN):
            fresh[key] = value


def save_replay_buffer(model, path: str | Path) -> Path:
    """The filled part of ``model.replay_buffer`` and its position, as arrays (no pickle)."""
    buffer = model.replay_buffer
    filled = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {k: v[:filled] for k, v in vars(buffer).items() if isinstance(v, np.ndarray)}
    data = io.BytesIO()
    np.savez(data, _pos=np.int64(buffer.pos), _full=np.bool_(buffer.full), **arrays)
    return atomic_write_bytes(path, data.getvalue())


def load_replay_buffer(model, path: str | Path) -> None:
    """A replay buffer saved by :func:`save_replay_buffer` into ``model``'s (built) buffer."""
    buffer = model.replay_buffer
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        pos, full = int(arrays.pop("_pos")), bool(arrays.pop("_full"))
        for key, value in arrays.items():
            target = getattr(buffer, key, None)
            if not isinstance(target, np.ndarray) or target.dtype != value.dtype or target.shape[1:] != value.shape[1:] \
                    or len(value) > len(target):
                raise ValueError(f"{key} {value.dtype}{value.shape} does not fit the buffer")
            target[: len(value)] = value
        if not 0 <= pos <= buffer.buffer_size:
            raise ValueError(f"position {pos} outside the buffer of {buffer.buffer_size}")
        buffer.pos, buffer.full = pos, full
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise ConfigError(f"{path} is not a replay buffer this run can load ({type(e).__name__}: {one_line(e, 200)})") from None


def load_sb3_zip(cls, path: str | Path, **kwargs):
    """The one loader that unpickles: an SB3 ``.zip`` (the CLI's ``--trust-pickle``)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"model file {str(path)!r} does not exist")
    try:
        return cls.load(path, device="cpu", **kwargs)
    except Exception as e:  # a truncated or foreign zip: say which file and why
        raise ConfigError(f"cannot load the SB3 model {str(path)!r}: {type(e).__name__}: {one_line(e, 200)}") from None
