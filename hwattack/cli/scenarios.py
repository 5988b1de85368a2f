"""``hwattack scenarios``: the scenario YAMLs, each with what it is."""

from __future__ import annotations

import typer

from hwattack.cli.common import out


def scenarios() -> None:
    """List the scenarios (YAML files in configs/), each with what it is."""
    from hwattack.config import scenario_description, scenario_names

    names = scenario_names()
    width = max(map(len, names))
    for name in names:
        out.print(f"{name:<{width}}  {scenario_description(name)}", highlight=False, markup=False)


def register(app: typer.Typer) -> None:
    app.command()(scenarios)
