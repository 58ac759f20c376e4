"""The import rules of the house, checked on the source (every import, also those inside functions).

Layers, lowest first (a module may import only from its own layer and the ones below):

- `schemas/`: message types; the stdlib, msgspec and numpy only.
- `services/common/`: the shared contracts (robot model, limits, reference and gain types, the plant
  gate, the service registry): the stdlib and numpy only — no zenoh, cvxpy, cv2, rerun, nothing of
  `twin/` or of a service.
- `services/vision/`: camera geometry (the OpenCV lens model the renderer and the localiser share):
  `services.common`, numpy and cv2 — no zenoh, cvxpy, rerun or `twin/`.
- `services/runtime/`: bus, config, launch, lockstep: zenoh and `schemas`, nothing of a service or `twin/`.
- pure cores (`services/<service>/core.py`): no zenoh, no python-can, no runtime, nothing of `twin/`.
- `twin/`: the plant twin, the worlds and the synthetic sensors: the layers above, never a service.

A robot install therefore carries no renderer and no simulator: nothing it runs imports `twin/`
except through a scenario (the catalogue of worlds) or the twin's own nodes.
"""

from __future__ import annotations

import ast
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
STDLIB = set(sys.stdlib_module_names) | {"__future__"}


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute dotted module) for every import in the file, relative imports resolved."""
    tree = ast.parse(path.read_text(), str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
                names = [f"{mod}.{a.name}" for a in node.names] if not node.module else [mod]
                out += [(node.lineno, n) for n in names]
            else:
                out.append((node.lineno, node.module))
    return out


def _modules(*globs: str) -> list[Path]:
    return sorted({p for g in globs for p in ROOT.glob(g) if ".venv" not in p.parts})


def _violations(files: list[Path], allowed) -> list[str]:
    bad = []
    for f in files:
        for line, mod in _imports(f):
            if not allowed(mod):
                bad.append(f"{f.relative_to(ROOT)}:{line} imports {mod}")
    return bad


#: Service packages made of a pure core (plus node and CLI); the recorder and the run are I/O by nature.
CORE_PACKAGES = ("bridge", "calibrate", "controller", "estimator", "gains", "localiser", "monitor", "planner",
                 "reference", "shadow", "switch", "ultrasonics")


def _top(mod: str) -> str:
    return mod.split(".")[0]


def _under(mod: str, *packages: str) -> bool:
    return any(mod == p or mod.startswith(p + ".") for p in packages)


def test_the_layers_exist():
    for pkg in ("services/common", "services/vision", "services/runtime", "services/sim", "twin", "schemas"):
        assert (ROOT / pkg / "__init__.py").is_file(), pkg
    assert _modules("services/common/*.py"), "the shared layer has modules"


def test_schemas_import_only_the_stdlib_msgspec_and_numpy():
    bad = _violations(_modules("schemas/**/*.py"),
                      lambda m: _top(m) in STDLIB | {"msgspec", "numpy"} or _under(m, "schemas"))
    assert not bad, "\n".join(bad)


def test_the_shared_layer_is_numpy_only():
    """No zenoh, cvxpy, cv2, rerun, no `twin/`, no service: the contracts a robot install and the twin share."""
    bad = _violations(_modules("services/common/**/*.py"),
                      lambda m: _top(m) in STDLIB | {"numpy"} or _under(m, "services.common"))
    assert not bad, "\n".join(bad)


def test_camera_geometry_imports_no_bus_no_solver_no_simulator():
    bad = _violations(_modules("services/vision/**/*.py"),
                      lambda m: _top(m) in STDLIB | {"numpy", "cv2"} or _under(m, "services.common", "services.vision"))
    assert not bad, "\n".join(bad)


def test_the_runtime_imports_no_service_and_no_twin():
    def ok(m: str) -> bool:
        if _under(m, "twin"):
            return False
        if _under(m, "services"):
            return _under(m, "services.common", "services.runtime")
        return True

    bad = _violations(_modules("services/runtime/**/*.py"), ok)
    assert not bad, "\n".join(bad)


def test_pure_cores_have_no_io_layer():
    """A core (`services/<service>/core.py` and the modules it is made of: everything but the node and the CLI)
    never imports zenoh, python-can, the runtime or the simulator package: the same core runs in the node and in
    the in-process simulators."""
    cores = [f for pkg in CORE_PACKAGES for f in _modules(f"services/{pkg}/*.py")
             if f.name not in ("__init__.py", "node.py", "cli.py") and not f.name.endswith("_cli.py")]
    assert len(cores) >= 15
    bad = _violations(cores, lambda m: not (_under(m, "zenoh", "can", "twin", "services.runtime", "rerun", "mcap")))
    assert not bad, "\n".join(bad)


def test_twin_imports_no_service():
    """`twin/` uses the shared contracts, camera geometry and the runtime; never a service core or node."""
    def ok(m: str) -> bool:
        if _under(m, "services"):
            return _under(m, "services.common", "services.vision", "services.runtime")
        return True

    bad = _violations(_modules("twin/**/*.py"), ok)
    assert not bad, "\n".join(bad)


def test_the_localiser_and_calibration_import_nothing_from_twin():
    """The real camera path runs on the robot without the renderer (the calibrate tool's `demo` renders with the
    twin, lazily, and is the one exception)."""
    files = _modules("services/localiser/*.py", "services/calibrate/core.py", "services/estimator/*.py",
                     "services/shadow/*.py")
    bad = _violations(files, lambda m: not _under(m, "twin"))
    assert not bad, "\n".join(bad)


def test_a_is_defined_once():
    """a = π/6 has one definition; everything else imports it."""
    from services.common.limits import A_SAFE

    assert A_SAFE == pytest.approx(math.pi / 6, rel=1e-15)
    hits = []
    for f in _modules("services/**/*.py", "twin/**/*.py", "schemas/**/*.py"):
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if "pi / 6" in line.replace("math.pi/6", "pi / 6").replace("np.pi / 6", "pi / 6"):
                hits.append(f"{f.relative_to(ROOT)}:{i}")
    assert hits == ["services/common/limits.py:" + str(_line_of("A_SAFE = math.pi / 6"))], hits


def _line_of(text: str) -> int:
    for i, line in enumerate((ROOT / "services/common/limits.py").read_text().splitlines(), 1):
        if line.startswith(text):
            return i
    raise AssertionError(f"{text!r} not in limits.py")
