"""Rules of the architecture (../shared/DESIGN.md) that code can check.

- services never import each other, and the library never imports a service;
- the library's layers: the algorithm cores (fusion, registration, errormodel, sim and the pure
  modules beside them) import neither the mesh, the supervisor, the capture sources, the CLI nor
  the evaluation wing, and never read the environment; the pipeline sits above the cores and
  below the mesh; nothing in the library but the evaluation wing and the CLI imports the wing;
- every package on disk is listed in pyproject.toml (they are listed by hand);
- every service folder has the shape `fusionkit up` and the smoke tests rely on.
"""

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SERVICES = ROOT / "services"
LIBRARY = ROOT / "shared" / "fusionkit"


def _module_name(path: Path) -> str:
    """``shared/fusionkit/fusion/fuser.py`` -> ``fusionkit.fusion.fuser`` (packages: their
    ``__init__`` stands for the package)."""
    if path.is_relative_to(LIBRARY):
        parts = ("fusionkit", *path.relative_to(LIBRARY).with_suffix("").parts)
    else:
        parts = ("fusionkit_services", *path.relative_to(SERVICES).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, module: str | None = None) -> set[str]:
    """Every module ``path`` imports, wherever in the file (functions too), relative imports
    resolved against the file's own package; ``from pkg import name`` also counts as
    ``pkg.name`` (it may be a module)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    module = module or _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            names.add(target)
            names.update(f"{target}.{a.name}" for a in node.names)
    return names


def _reads_environment(path: Path) -> list[str]:
    """``os.environ`` / ``os.getenv`` / ``os.putenv`` uses in ``path``, as ``line: text``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    hits = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and node.attr in ("environ", "getenv", "putenv", "unsetenv")
            and isinstance(node.value, ast.Name)
            and node.value.id == "os"
        ) or (isinstance(node, ast.ImportFrom) and node.module == "os"):
            hits.append(f"{node.lineno}")
    return hits


def _service_dirs() -> list[Path]:
    return sorted(p for p in SERVICES.iterdir() if (p / "__init__.py").exists())


@pytest.mark.parametrize("service", _service_dirs(), ids=lambda p: p.name)
def test_a_service_imports_no_other_service(service):
    for path in service.rglob("*.py"):
        for name in _imports(path):
            if name.startswith("fusionkit_services."):
                other = name.split(".")[1]
                assert other == service.name, f"{path.relative_to(ROOT)} imports {name}"


def test_the_library_imports_no_service():
    for path in LIBRARY.rglob("*.py"):
        bad = [n for n in _imports(path) if n.split(".")[0] == "fusionkit_services"]
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


#: The algorithm cores (layer 1 of DESIGN.md): pure, synchronous, no I/O beyond their own files.
CORES = (
    "fusion",
    "markers",
    "registration",
    "errormodel",
    "sim",
    "skeleton.py",
    "geometry.py",
    "camera_model.py",
    "frames.py",
    "heuristics.py",
    "timesync.py",
)
#: What a core must not import: the mesh and what runs it, the capture sources (I/O), the
#: command line and the evaluation wing above it.
ABOVE_THE_CORES = (
    "fusionkit.mesh",
    "fusionkit.supervisor",
    "fusionkit.capture",
    "fusionkit.cli",
    "fusionkit.cli_mesh",
    "fusionkit.cli_common",
    "fusionkit.cli_fuser",
    "fusionkit.cli_model",
    "fusionkit.cli_registration",
    "fusionkit.cli_rigid",
    "fusionkit.cli_capture",
    "fusionkit.cli_offline",
    "fusionkit.offline_runs",
    "fusionkit.evaluation",
    "fusionkit.pipeline",
    "fusionkit_services",
)


def _files(*names: str) -> list[Path]:
    out = []
    for name in names:
        path = LIBRARY / name
        out.extend(sorted(path.rglob("*.py")) if path.is_dir() else [path])
    return out


def test_every_core_named_exists():
    missing = [name for name in (*CORES, "pipeline", "evaluation") if not (LIBRARY / name).exists()]
    assert not missing, f"the layer lists name what is not there: {missing}"


def _under(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("path", _files(*CORES), ids=lambda p: str(p.relative_to(LIBRARY)))
def test_a_core_imports_nothing_above_it_and_reads_no_environment(path):
    bad = sorted(n for n in _imports(path) if _under(n, ABOVE_THE_CORES))
    assert not bad, f"{path.relative_to(ROOT)} (a core) imports {bad}"
    env = _reads_environment(path)
    assert not env, f"{path.relative_to(ROOT)} (a core) reads the environment at lines {env}"


def test_the_pipeline_sits_between_the_cores_and_the_mesh():
    for path in _files("pipeline"):
        bad = sorted(
            n
            for n in _imports(path)
            if _under(n, ABOVE_THE_CORES)
            and n != "fusionkit.pipeline"
            and not n.startswith("fusionkit.pipeline.")
        )
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"
        assert not _reads_environment(path), f"{path.relative_to(ROOT)} reads the environment"


def test_only_the_command_line_imports_the_evaluation_wing():
    allowed = {"evaluation", "cli.py"}
    for path in LIBRARY.rglob("*.py"):
        if path.relative_to(LIBRARY).parts[0] in allowed:
            continue
        bad = sorted(n for n in _imports(path) if _under(n, ("fusionkit.evaluation",)))
        assert not bad, f"{path.relative_to(ROOT)} imports the evaluation wing: {bad}"


def test_the_import_check_sees_relative_and_deferred_imports(tmp_path):
    # The check itself: a relative import inside a function resolves to the absolute name,
    # and a read of the environment is found.
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from ..mesh import keys\n    import os\n    os.environ\n")
    assert "fusionkit.mesh.keys" in _imports(probe, module="fusionkit.fusion.probe")
    assert _reads_environment(probe) == ["4"]


@pytest.mark.parametrize("service", _service_dirs(), ids=lambda p: p.name)
def test_a_service_has_a_main_and_documents_its_keys(service):
    assert (service / "__main__.py").exists()
    doc = ast.get_docstring(ast.parse((service / "__init__.py").read_text())) or ""
    for word in ("Publishes", "Answers"):
        assert word in doc, f"{service.name}/__init__.py docstring should list what it {word}"


def test_every_package_is_listed_in_pyproject():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(cfg["packages"])
    on_disk = (
        {
            ".".join(p.parent.relative_to(ROOT / "shared").parts)
            for p in LIBRARY.rglob("__init__.py")
        }
        | {
            "fusionkit_services." + ".".join(p.parent.relative_to(SERVICES).parts)
            for p in SERVICES.rglob("__init__.py")
            if p.parent != SERVICES
        }
        | {"fusionkit_services"}
    )
    assert on_disk == listed, f"missing: {on_disk - listed}, stale: {listed - on_disk}"
