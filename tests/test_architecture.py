"""The package's shape: no import circles, and scripts that use only public names."""

from __future__ import annotations

import ast
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parents[1]


def test_the_package_has_no_import_circle():
    # imports under `if TYPE_CHECKING:` never run, so they make no circle
    graph = grimp.build_graph("hwattack", exclude_type_checking_imports=True)
    circles = sorted(
        (importer, imported)
        for importer in graph.modules
        for imported in graph.find_modules_directly_imported_by(importer)
        if importer < imported and graph.chain_exists(importer=imported, imported=importer)
    )
    assert circles == []


def test_a_command_imports_the_shared_cli_module_not_another_command():
    graph = grimp.build_graph("hwattack", exclude_type_checking_imports=True)
    commands = [m for m in graph.find_children("hwattack.cli") if m not in ("hwattack.cli.common", "hwattack.cli.__main__")]
    assert len(commands) >= 6
    for command in commands:
        cli_imports = {m for m in graph.find_modules_directly_imported_by(command) if m.startswith("hwattack.cli")}
        assert cli_imports <= {"hwattack.cli.common"}, command


def test_benchmarks_import_no_private_name_of_the_package():
    private = []
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        for node in ast.walk(ast.parse(script.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("hwattack"):
                private += [f"{script.name}: {node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
    assert private == []
