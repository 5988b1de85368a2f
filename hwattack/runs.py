"""Run folders that reproduce themselves, and atomic writes.

Every write goes to a temporary file in the same folder and is renamed over the target, so an
interrupted run never leaves a half-written artefact.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shlex
import sys
import tempfile
from contextlib import contextmanager
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import yaml

PACKAGES = ("hwattack", "numpy", "torch", "gymnasium", "highway-env", "stable-baselines3", "sb3-contrib", "rerun-sdk", "pydantic")


def default_file_mode() -> int:
    """The mode a plain open() would give a new file (0666 less the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask



@contextmanager
def naming(path: str | Path):
    """OSErrors inside carry ``path`` when they name no file (a write() on a full disk names none),
    so the one-line error says which file could not be written."""
    try:
        yield
    except OSError as e:
        if e.filename is None:
            raise OSError(e.errno, e.strerror or str(e), str(path)) from None
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    with naming(path):
        return _atomic_write_bytes(path, data)


def _atomic_write_bytes(path: Path, data: bytes) -> Path:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, default_file_mode())  # mkstemp makes 0600 files; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, data) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def atomic_save_model(model, path: str | Path) -> Path:
    """``model.save`` to a temporary zip, then rename over ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.zip")
    try:
        with naming(path):
            model.save(tmp)
            os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def new_run_dir(root: str | Path, name: str) -> Path:
    """Create ``root/name_N`` with N one more than the highest existing; never reuse a folder."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    pattern = re.compile(rf"^{re.escape(name)}_(\d+)$")
    taken = [int(m.group(1)) for p in root.iterdir() if (m := pattern.match(p.name))]
    n = max(taken, default=0) + 1
    while True:
        run = root / f"{name}_{n}"
        try:
            run.mkdir()
            return run
        except FileExistsError:
            n += 1


def command_line(argv: list[str] | None = None) -> str:
    """The command as a user would type it again (``hwattack ...``), shell-quoted."""
    argv = sys.argv if argv is None else argv
    return shlex.join(["hwattack", *argv[1:]]) if argv and argv[0].endswith("hwattack") else shlex.join(argv)


def atomic_savefig(fig, path: str | Path, **savefig_kwargs) -> Path:
    """Save a matplotlib figure as PNG, atomically."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig_kwargs)
    return atomic_write_bytes(path, buf.getvalue())


def write_bundle(run: Path, config: dict, seed: int, argv: list[str] | None = None) -> None:
    """The reproducibility bundle: resolved config, the exact command, seed and versions."""
    command = command_line(argv)
    atomic_write_text(run / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    atomic_write_text(run / "command.txt", command + "\n")
    atomic_write_json(
        run / "run.json",
        {
            "seed": seed,
            "command": command,
            "cwd": os.getcwd(),
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "versions": versions(),
        },
    )


STATUS = "status.json"


def write_status(run: Path, state: str, **details) -> None:
    """The run's marker: running, interrupted (with where it stopped) or finished."""
    atomic_write_json(run / STATUS, {"state": state, **details})


def read_status(run: Path) -> dict:
    path = run / STATUS
    return read_json(path) if path.is_file() else {}


def read_json(path: str | Path) -> dict:
    """A JSON object this package wrote; a missing, truncated or foreign file is a one-line
    ConfigError that names it."""
    from hwattack.config import ConfigError

    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist") from None
    except OSError as e:
        raise ConfigError(f"{path} cannot be read: {e.strerror}") from None
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not UTF-8 text: the file is damaged") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path} is not valid JSON ({e.msg} at line {e.lineno}): truncated or damaged") from None
    except RecursionError:
        raise ConfigError(f"{path} is nested too deeply: the file is damaged") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} holds a JSON {type(data).__name__}, not an object: the file is damaged")
    return data
