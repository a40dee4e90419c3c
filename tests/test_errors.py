"""sgetaichi.errors: the shared exception types, one class each, reachable from their old homes."""
import ast
from pathlib import Path

import sgetaichi.errors as errors

ROOT = Path(__file__).resolve().parents[1]


def test_old_import_paths_give_the_same_classes():
    from sgetaichi.config import ConfigError
    from sgetaichi.data import DatasetError as from_data
    from sgetaichi.data.errors import DatasetError
    from sgetaichi.training.checkpoint import CheckpointError, NonFiniteError

    assert DatasetError is from_data is errors.DatasetError and ConfigError is errors.ConfigError
    assert CheckpointError is errors.CheckpointError and NonFiniteError is errors.NonFiniteError
    assert issubclass(errors.DatasetError, ValueError) and issubclass(errors.ConfigError, ValueError)


def test_each_error_is_defined_once_and_the_module_imports_nothing():
    defined = {}
    for path in (ROOT / "sgetaichi").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.name in errors.__all__:
                defined.setdefault(node.name, []).append(path.relative_to(ROOT).as_posix())
    assert defined == {name: ["sgetaichi/errors.py"] for name in errors.__all__}
    tree = ast.parse((ROOT / "sgetaichi" / "errors.py").read_text())
    imports = [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert all(isinstance(n, ast.ImportFrom) and n.module == "__future__" for n in imports)


def test_metrics_take_the_error_from_below_not_from_the_data_package():
    for path in (ROOT / "sgetaichi" / "metrics").glob("*.py"):
        assert "sgetaichi.data.errors" not in path.read_text(), path
