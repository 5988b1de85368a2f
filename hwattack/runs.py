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

PACKAGES = ("hwattack", "numpy", "torch", "gymnasium", "highway-env", "stable-baselines3", "sb3-contrib", "rerun-sdk", "pydantic", "optuna", "rliable")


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


@contextmanager
def atomic_target(path: str | Path, suffix: str = ".tmp"):
    """The one atomic writer: yields a temporary path next to ``path`` for the caller (or a library:
    SB3's save, rerun's file sink) to write; on success it gets the usual file mode and is renamed
    over ``path``, on any error it is removed, so ``path`` is never half-written."""
    path = Path(path)
    with naming(path):
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
        os.close(fd)
        tmp = Path(name)
        try:
            yield tmp
            os.chmod(tmp, default_file_mode())  # mkstemp makes 0600 files; give the usual mode
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


#: The names atomic_target gives its temporary files: ".<target name>.<mkstemp's 8 characters><suffix>".
_TEMPORARY = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.[A-Za-z0-9]+$")


def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporary files a killed writer left under ``folder`` (its writer lock held: no
    other process is writing there); returns them."""
    stale = [p for p in Path(folder).rglob(".*") if _TEMPORARY.match(p.name) and (p.is_file() or p.is_symlink())]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_target(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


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


def cpu() -> str:
    """The CPU model and the instruction set torch's kernels use: the same seed trains other
    policies on another CPU (float sums in other orders), so a run's bundle names it, with the
    family and model numbers: a virtual machine's model name ("AMD EPYC") does not tell one
    generation from the next."""
    import torch

    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            fields = dict(line.split(":", 1) for line in info.read().split("\n\n", 1)[0].splitlines() if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        model = fields.get("model name", model)
        if "cpu family" in fields and "model" in fields:
            model += f" (family {fields['cpu family']}, model {fields['model']})"
    except OSError:
        pass
    return f"{model}, torch {torch.backends.cpu.get_cpu_capability()}"


def versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform(), "cpu": cpu()}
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
    # the console script, or `python -m hwattack` / `python -m hwattack.cli` (argv[0] is then the
    # path of the __main__.py, which names the machine, not the command)
    entry = Path(argv[0]).parts[-3:] if argv else ()
    if argv and (argv[0].endswith("hwattack") or entry[-2:] == ("hwattack", "__main__.py")
                 or entry == ("hwattack", "cli", "__main__.py")):
        return shlex.join(["hwattack", *argv[1:]])
    return shlex.join(argv)


def atomic_savefig(fig, path: str | Path, **savefig_kwargs) -> Path:
    """Save a matplotlib figure as PNG, atomically."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig_kwargs)
    return atomic_write_bytes(path, buf.getvalue())


def write_bundle(run: Path, config: dict, seed: int, argv: list[str] | None = None, **run_info) -> None:
    """The reproducibility bundle: resolved config, the exact command, seed and versions
    (``run_info``: more entries of run.json, e.g. the pass of ``hwattack reproduce``)."""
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
            **run_info,
        },
    )


STATUS = "status.json"


def _flock_holder(folder: Path) -> int | None:
    """The PID holding a flock on ``folder``: the kernel's table (/proc/locks, on Linux), else the
    ``pid`` a run's status.json names."""
    inode = os.stat(folder).st_ino
    try:
        with open("/proc/locks", encoding="ascii") as table:
            for line in table:
                fields = line.split()  # "1: FLOCK  ADVISORY  WRITE 4242 08:01:1234 0 EOF"
                if len(fields) > 5 and fields[1] == "FLOCK" and fields[5].rsplit(":", 1)[-1] == str(inode):
                    return int(fields[4])
    except (OSError, ValueError):
        pass
    try:
        pid = read_status(folder).get("pid") if (folder / STATUS).is_file() else None
    except Exception:  # a damaged status.json: the lock still refuses, without a name
        pid = None
    return pid if isinstance(pid, int) else None


@contextmanager
def writer_lock(folder: str | Path, what: str = "run folder"):
    """Hold the one writer's lock on ``folder`` while the block runs: an OS lock (flock) on the
    folder itself, which the kernel releases when the process ends however it ends, so a killed
    writer never leaves a stale lock and no lock file is left behind. A second writer gets a
    one-line ConfigError naming the holder's PID. Readers never take it."""
    import fcntl

    from hwattack.config import ConfigError

    folder = Path(folder)
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _flock_holder(folder)
            by = f"process {holder}" if holder is not None else "another process"
            raise ConfigError(f"{what} {str(folder)!r} is being written by {by}; wait for it to end, or stop it "
                              "(Ctrl-C or kill), then try again") from None
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def write_status(run: Path, state: str, **details) -> None:
    """The run's marker: running (with the writer's PID), interrupted (with where it stopped) or finished."""
    if state == "running":
        details = {"pid": os.getpid(), **details}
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


class RunFolder:
    """A run folder: its reproducibility bundle, a status marker, the two models and the results,
    every file written atomically. ``hwattack train``, ``reproduce`` and ``compare`` write one;
    ``evaluate``, ``record`` and the benchmarks read it."""

    CONFIG = "config.yaml"

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def __fspath__(self) -> str:
        return str(self.path)

    def __str__(self) -> str:
        return str(self.path)

    @classmethod
    def create(cls, root: str | Path, name: str, config: dict, seed: int, argv: list[str] | None = None,
               **run_info) -> RunFolder:
        """A new numbered folder ``root/name_N`` with its bundle; an error leaves no half-made folder."""
        return cls.with_bundle(new_run_dir(root, name), config, seed, argv, **run_info)

    @classmethod
    def create_at(cls, path: str | Path, config: dict, seed: int, argv: list[str] | None = None,
                  replace: bool = False, **run_info) -> RunFolder:
        """The run folder ``path`` (its parents made); ``replace`` starts an unfinished one again."""
        import shutil

        path = Path(path)
        if replace and path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        return cls.with_bundle(path, config, seed, argv, **run_info)

    @classmethod
    def with_bundle(cls, path: Path, config: dict, seed: int, argv: list[str] | None = None, **run_info) -> RunFolder:
        """The bundle written into the new, empty folder ``path``; on an error the folder goes."""
        import shutil

        try:
            write_bundle(path, config, seed, argv, **run_info)
        except BaseException:
            shutil.rmtree(path, ignore_errors=True)
            raise
        return cls(path)

    @classmethod
    def open(cls, path: str | Path) -> RunFolder:
        """An existing run folder; anything else is a one-line ConfigError."""
        from hwattack.config import ConfigError

        path = Path(path)
        if not path.is_dir():
            raise ConfigError(f"run folder {str(path)!r} does not exist")
        if not (path / cls.CONFIG).is_file():
            raise ConfigError(f"{str(path)!r} is not a run folder: it has no {cls.CONFIG}")
        return cls(path)

    def config(self):
        """The run's resolved TrainConfig, validated again."""
        from pydantic import ValidationError

        from hwattack.config import ConfigError, TrainConfig, format_validation_error, load_yaml

        path = self / self.CONFIG
        try:
            return TrainConfig.model_validate(load_yaml(path))
        except ValidationError as e:
            raise ConfigError(f"{path}: {format_validation_error(e)}") from None

    def status(self) -> dict:
        return read_status(self.path)

    def writer_lock(self):
        """The one-writer lock of this folder (:func:`writer_lock`), for ``with``."""
        return writer_lock(self.path)

    def set_status(self, state: str, **details) -> None:
        write_status(self.path, state, **details)

    def metrics(self) -> dict:
        return read_json(self / "metrics.json")

    def has_metrics(self) -> bool:
        return (self / "metrics.json").is_file()

    def write_training(self, result, seed: int, train_seconds: float, metrics: dict | None = None,
                       timings: dict | None = None) -> dict:
        """metrics.json (deterministic for a seed: the phases and whatever ``metrics`` adds) and
        timings.json (the wall clock) of a finished training; returns the metrics."""
        written = {
            "seed": seed,
            "total_steps": sum(p["steps"] for p in result.phases),
            "attacker_trained_steps": result.attacker_steps,
            "phases": result.phases,
            **(metrics or {}),
        }
        atomic_write_json(self / "metrics.json", written)
        atomic_write_json(self / "timings.json",
                          {"train_seconds": round(train_seconds, 2), **(timings or {}), "phases": result.timings})
        return written

    def write_table(self, rows, caption: str) -> None:
        """The evaluation table as evaluation.md and evaluation.csv."""
        from hwattack import evaluation

        atomic_write_text(self / "evaluation.md", evaluation.to_markdown(rows, caption=caption))
        atomic_write_text(self / "evaluation.csv", evaluation.to_csv(rows))
