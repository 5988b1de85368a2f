"""``hwattack record`` and ``hwattack view``: Rerun recordings of seeded episodes, and a viewer for them.

:func:`register` adds both commands to the main typer app (``hwattack.cli``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import typer

LEARNED = "learned"


def record(
    run_dir: Optional[Path] = typer.Argument(None, help="A run folder written by `hwattack train` (plays its models)."),
    defender: Optional[str] = typer.Option(
        None, "--defender", help="Baseline defender spec, e.g. kalman_gated; `learned` is the run's trained defender."
    ),
    attacker: Optional[str] = typer.Option(
        None, "--attacker", help="Scripted attacker spec, e.g. constant:beacon; `learned` is the run's trained attacker."
    ),
    scenario: Optional[str] = typer.Option(None, "--scenario", "-s", help="Scenario when no run folder is given (default follow)."),
    set_: list[str] = typer.Option([], "--set", help="Override a dotted key, e.g. scenario.duration=20 (repeatable)."),
    episodes: int = typer.Option(1, "--episodes", min=1, help="Episodes, seeds SEED, SEED+1, ..."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="First episode seed (default: the evaluation seed)."),
    out_file: Optional[Path] = typer.Option(None, "--out", help="The .rrd file to write (default: RUN_DIR/recordings/ or recordings/)."),
    frame_every: int = typer.Option(10, "--frame-every", min=0, help="Log the highway-env picture every K steps (0: never)."),
    png: bool = typer.Option(False, "--png", help="Also write a PNG summary of the first episode next to the .rrd."),
    label: Optional[str] = typer.Option(None, "--label", help="A label for the events, e.g. `round 2` (default: the run folder's name)."),
    trust_pickle: bool = typer.Option(False, "--trust-pickle", help="Also load an earlier version's SB3 .zip models: they are pickles, and loading one runs the code it holds."),
) -> None:
    """Record seeded episodes into one .rrd file for the Rerun viewer (no display needed)."""
    from hwattack import recording
    from hwattack.cli import common as cli
    from hwattack.config import ConfigError, override_config, resolve_train_config
    from hwattack.runs import RunFolder
    from hwattack.players import spec_factory, validate_spec
    from hwattack.training import learned_player

    if run_dir is not None:
        if scenario is not None:
            cli.fail("--scenario is for recordings without a run folder; a run folder brings its own scenario")
        try:
            cfg = override_config(RunFolder.open(run_dir).config(), set_)
        except ConfigError as e:
            cli.fail(str(e))
    else:
        if defender is None or defender == LEARNED or attacker is None or attacker == LEARNED:
            cli.fail(
                "without a run folder give both --defender SPEC and --attacker SPEC "
                "(e.g. --defender kalman_gated --attacker constant:beacon); `learned` needs a run folder"
            )
        try:
            cfg = resolve_train_config(scenario or "follow", None, set_)
        except ConfigError as e:
            cli.fail(str(e))
    if png and cfg.scenario.platoon.followers > 1:  # refused before anything is loaded or played
        cli.fail("--png draws one pair's episode; a platoon's recording has no such summary (open the .rrd)")
    defender = LEARNED if defender is None else defender  # an empty spec is refused below, not read as learned
    attacker = LEARNED if attacker is None else attacker

    factories = {}
    for role, spec in (("defender", defender), ("attacker", attacker)):
        if spec == LEARNED:
            model = cli.load_run_model(run_dir, cfg, role, trust_pickle)
            factories[role] = learned_player(cfg, model, role, LEARNED)
        else:
            try:
                validate_spec(spec, role)
            except ValueError as e:
                cli.fail(str(e))
            factories[role] = spec_factory(spec, role)

    if seed is None:
        seed = cfg.evaluation.seed
    if label is None and run_dir is not None:
        label = run_dir.resolve().name
    if out_file is None:
        base = (run_dir / "recordings") if run_dir is not None else Path("recordings")
        out_file = base / f"{_slug(defender)}_vs_{_slug(attacker)}_seed{seed}.rrd"
    if out_file.suffix != ".rrd":
        cli.fail(f"--out {str(out_file)!r}: the file name must end with .rrd")
    if out_file.is_dir():
        cli.fail(f"--out {str(out_file)!r} is a folder; give a .rrd file name")

    try:
        summary = recording.record_episodes(
            out_file,
            cfg.scenario,
            factories["defender"],
            factories["attacker"],
            episodes=episodes,
            seed=seed,
            frame_every=frame_every,
            round_label=label,
        )
    except (ConfigError, ValueError) as e:
        cli.fail(str(e))
    except OSError as e:  # a read-only or full disk: the temp file is gone already
        cli.os_error(e, f"--out {str(out_file)!r}")
    for r in summary.results:
        cli.console.print(
            f"seed {r.seed}: {r.defender} vs {r.attacker}, {r.steps} steps, mean |dev| {r.mean_abs_deviation:.3g} m, "
            f"{'collision' if r.collided else 'no collision'}",
            highlight=False,
            soft_wrap=True,
        )
    cli.console.print(
        f"wrote {summary.path} ({summary.steps} steps, {summary.frames} frames, {summary.bytes / 1e6:.2f} MB, "
        f"{summary.seconds:.1f} s); view it with `hwattack view {summary.path} --web`",
        highlight=False,
        soft_wrap=True,
    )
    if png:
        png_path = recording.write_png_summary(summary.path.with_suffix(".png"), summary.traces[0])
        cli.console.print(f"wrote {png_path}", highlight=False, soft_wrap=True)
    cli.out.print(str(summary.path), highlight=False, soft_wrap=True)


def view(
    target: Path = typer.Argument(..., help="A .rrd file, or a run folder (its newest .rrd)."),
    web: bool = typer.Option(False, "--web", help="Serve the web viewer on 127.0.0.1 and print its URL."),
    port: int = typer.Option(9090, "--port", min=1, max=65535, help="HTTP port of the web viewer (with --web)."),
    grpc_port: int = typer.Option(9876, "--grpc-port", min=1, max=65535, help="gRPC port the web viewer reads from (with --web)."),
) -> None:
    """Open a recording: a native viewer where there is a display, or `--web` on a headless machine."""
    from hwattack import recording
    from hwattack.cli import common as cli
    from hwattack.interrupt import call_child

    try:
        plan = recording.plan_view(target, web=web, port=port, grpc_port=grpc_port)
    except (ValueError, FileNotFoundError) as e:
        cli.fail(str(e))
    if plan.argv is None:
        cli.fail(plan.message)
    cli.console.print(plan.message, highlight=False, soft_wrap=True)
    if plan.url:
        cli.out.print(plan.url, highlight=False, soft_wrap=True)
    # SIGINT / SIGTERM raise here (the CLI boundary's handlers); call_child ends the server's
    # whole process group before the exception leaves, so no viewer is left listening
    raise typer.Exit(code=call_child(plan.argv))


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-") or "player"


def register(app: typer.Typer) -> None:
    """Add ``record`` and ``view`` to ``app``."""
    app.command("record")(record)
    app.command("view")(view)
