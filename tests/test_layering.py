"""Dependencies run one way: protocol <- daemon <- {sim_bridge, tools}; nothing imports tools but
tools itself (the CLI lives there); the model mathematics does no I/O."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "protocol": {"protocol"},
    "daemon": {"protocol", "daemon"},
    "sim_bridge": {"protocol", "daemon", "sim_bridge"},
    "tools": {"protocol", "daemon", "sim_bridge", "tools"},
}
IO_MODULES = {"zenoh", "rerun", "mujoco", "pinocchio", "socket", "subprocess", "msgpack"}


def imports_of(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_dependencies_point_one_way(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in imports_of(path):
            parts = name.split(".")
            if parts[0] == "intentd" and len(parts) > 1 and parts[1] not in ALLOWED[package]:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_model_mathematics_does_no_io():
    bad = []
    for path in sorted((ROOT / "daemon" / "model").rglob("*.py")):
        for name in imports_of(path):
            if name.split(".")[0] in IO_MODULES:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
        if "open(" in path.read_text(encoding="utf-8") and path.name != "loader.py":
            bad.append(f"{path.relative_to(ROOT)} opens files")
    assert not bad, "\n".join(bad)
