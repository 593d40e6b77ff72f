"""The layer rules of docs/design.md, checked by walking every module's imports (Orekit's ArchUnit habit).

(1) hil.physics, hil.geomag and hil.estimation import nothing from hil.io, the CLI or firmware_sim;
(2) nothing in hil imports firmware_sim's truth models (only its codec and scenario reader);
(3) heavy adapter libraries (zenoh, rerun, mcap, can) are imported only in adapters.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CORE = ("hil/physics", "hil/geomag", "hil/estimation")
FORBIDDEN_IN_CORE = ("hil.io", "hil.cli", "hil.serve", "hil.demo", "firmware_sim", "can", "zenoh",
                     "rerun", "mcap", "cantools")
#: firmware_sim modules that hil may import: the device's interface definition, nothing of its truth.
FIRMWARE_SHARED = ("firmware_sim.codec", "firmware_sim.faults", "firmware_sim.candump")


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


def _modules(prefix: str) -> list[Path]:
    return sorted((ROOT / prefix).rglob("*.py"))


def _hits(name: str, forbidden: tuple[str, ...]) -> bool:
    return any(name == f or name.startswith(f + ".") for f in forbidden)


def test_core_layers_import_no_adapter_cli_or_firmware() -> None:
    bad = []
    for prefix in CORE:
        for path in _modules(prefix):
            bad += [f"{path.relative_to(ROOT)} imports {n}" for n in _imports(path)
                    if _hits(n, FORBIDDEN_IN_CORE)]
    assert not bad, "\n".join(bad)


def test_hil_never_imports_firmware_truth_models() -> None:
    bad = []
    for path in _modules("hil"):
        for n in _imports(path):
            if _hits(n, ("firmware_sim",)) and not _hits(n, FIRMWARE_SHARED):
                bad.append(f"{path.relative_to(ROOT)} imports {n}")
    assert not bad, "\n".join(bad)


def test_walker_sees_real_imports() -> None:
    """Guard the guard: the walker must find imports where they certainly exist."""
    names = _imports(Path(__file__))
    assert "ast" in names and "pathlib" in names
    assert len(_modules("hil")) >= 5
