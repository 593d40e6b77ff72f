"""The layer rules of docs/design.md, checked by walking every module's imports (Orekit's ArchUnit habit).

Every ``import`` statement counts, at module level or inside a function (a lazy import is still a
dependency), and so does ``importlib.import_module("...")`` with a literal name.

(1) ``hil`` never imports ``firmware_sim``: the dependency runs one way, device → estimator.  The CAN
    interface both sides share (DBC, codec, candump log) is ``hil.can``.
(2) ``firmware_sim`` imports only hil's library layers: ``hil.physics``, ``hil.geomag``, ``hil.can``,
    ``hil.scenario``, ``hil.truth_csv`` and ``hil.errors`` — never ``hil.estimation``, ``hil.io``,
    the pipeline or a command module.
(3) The library layers import, of ``hil``, only each other (and the package's data and JIT
    helpers), so (2) holds transitively.
(4) hil.physics, hil.geomag and hil.estimation import nothing from hil.io, the CLI, the command
    modules or firmware_sim, and none of the heavy adapter libraries (zenoh, rerun, mcap, can,
    cantools).
"""

from __future__ import annotations

import ast
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: hil's library layers: what firmware_sim may import.
LIBRARY = ("hil.physics", "hil.geomag", "hil.can", "hil.scenario", "hil.truth_csv", "hil.errors")
#: Package infrastructure the library layers may use besides each other (``hil/__init__`` imports the
#: JIT-cache helper; ``hil._jit`` is the kernels' ``njit``; ``hil.data`` locates the shipped data files).
LIBRARY_SUPPORT = ("hil", "hil.data", "hil._jit_cache", "hil._jit")

CORE = ("hil/physics", "hil/geomag", "hil/estimation")
FORBIDDEN_IN_CORE = ("hil.io", "hil.cli", "hil.serve", "hil.demo", "hil.pipeline", "hil.estimate",
                     "hil.review", "hil.paper", "hil.bench", "hil.sweep", "hil.campaign", "hil.watch",
                     "hil.vcan", "firmware_sim", "can", "zenoh", "rerun", "mcap", "cantools")


def _imports(path: Path) -> list[str]:
    """Every absolute module name ``path`` imports, anywhere in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (the walker reads absolute ones only)"
            if node.module:
                names.append(node.module)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if fname in ("import_module", "__import__"):
                names.append(node.args[0].value)
    return names


def _modules(prefix: str) -> list[Path]:
    p = ROOT / prefix
    return [p] if p.is_file() else sorted(p.rglob("*.py"))


def _path_of(module: str) -> str:
    """``hil.scenario`` → ``hil/scenario.py``, ``hil.can`` → ``hil/can`` (a package)."""
    rel = module.replace(".", "/")
    return rel + ".py" if (ROOT / (rel + ".py")).is_file() else rel


def _hits(name: str, forbidden: tuple[str, ...]) -> bool:
    return any(name == f or name.startswith(f + ".") for f in forbidden)


def _violations(prefixes: tuple[str, ...], bad: Callable[[str], bool]) -> list[str]:
    out = []
    for prefix in prefixes:
        for path in _modules(prefix):
            out += [f"{path.relative_to(ROOT)} imports {n}" for n in _imports(path) if bad(n)]
    return out


def test_hil_never_imports_firmware_sim() -> None:
    bad = _violations(("hil",), lambda n: _hits(n, ("firmware_sim",)))
    assert not bad, "\n".join(bad)


def test_firmware_sim_imports_only_hil_library_layers() -> None:
    bad = _violations(("firmware_sim",), lambda n: _hits(n, ("hil",)) and not _hits(n, LIBRARY))
    assert not bad, "\n".join(bad)


def test_library_layers_import_only_each_other() -> None:
    def bad(n: str) -> bool:
        if _hits(n, ("firmware_sim",)):
            return True
        return _hits(n, ("hil",)) and not _hits(n, LIBRARY) and n not in LIBRARY_SUPPORT

    bad_imports = _violations(tuple(_path_of(m) for m in LIBRARY), bad)
    assert not bad_imports, "\n".join(bad_imports)


def test_core_layers_import_no_adapter_cli_or_firmware() -> None:
    bad = _violations(CORE, lambda n: _hits(n, FORBIDDEN_IN_CORE))
    assert not bad, "\n".join(bad)


def test_walker_sees_real_imports(tmp_path: Path) -> None:
    """Guard the guard: the walker must find imports where they certainly exist, lazy ones too."""
    names = _imports(Path(__file__))
    assert "ast" in names and "pathlib" in names
    assert len(_modules("hil")) >= 5 and len(_modules("firmware_sim")) >= 5
    assert all((ROOT / _path_of(m)).exists() for m in LIBRARY)
    probe = tmp_path / "probe.py"
    probe.write_text("import importlib\n\ndef f():\n    from firmware_sim.player import play\n"
                     "    return importlib.import_module('firmware_sim.truth')\n")
    assert {"firmware_sim.player", "firmware_sim.truth"} <= set(_imports(probe))
