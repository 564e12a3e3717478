"""Rules of the architecture (../shared/DESIGN.md) that code can check.

- services never import each other, and the library never imports a service;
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


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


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
