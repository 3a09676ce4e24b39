"""The import contract: ``lint-imports`` keeps the layers app > firmware_sim | export > drivers >
edge, and fails when a module breaks them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def lint_imports(config: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(cwd)}
    return subprocess.run([str(LINT_IMPORTS), "--config", str(config), "--no-cache"], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=300)


def test_the_package_keeps_its_import_contract() -> None:
    proc = lint_imports(REPO / "pyproject.toml", REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 broken" in proc.stdout


def test_a_core_module_importing_a_driver_breaks_the_contract(tmp_path: Path) -> None:
    # The repository's own contracts, over a tiny tree whose core imports a driver.
    contract = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]
    for package in contract["root_packages"]:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "drivers" / "myo.py").write_text("X = 1\n")
    (tmp_path / "edge" / "pipeline.py").write_text("from drivers.myo import X  # the breach\n")
    lines = ["[tool.importlinter]",
             f"root_packages = {contract['root_packages']!r}".replace("'", '"'),
             "include_external_packages = true"]
    for c in contract["contracts"]:
        lines.append("[[tool.importlinter.contracts]]")
        lines += [f"{k} = {v!r}".replace("'", '"') for k, v in c.items()]
    config = tmp_path / "pyproject.toml"
    config.write_text("\n".join(lines) + "\n")
    proc = lint_imports(config, tmp_path)
    assert proc.returncode != 0
    assert "edge.pipeline -> drivers.myo" in proc.stdout, proc.stdout
