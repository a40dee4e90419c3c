"""The training modules import one way: trainer -> evaluate -> launch, never evaluate -> trainer."""
import ast
from pathlib import Path

import sgetaichi.training as training

PKG = Path(training.__file__).resolve().parent


def imported_modules(path: Path) -> set:
    """Names of the sibling modules ``path`` imports (``from .x import``, ``from sgetaichi.training.x import``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level == 1:
                found.add(mod.split(".")[0] if mod else "")
                if not mod:
                    found.update(a.name for a in node.names)
            elif mod.startswith("sgetaichi.training."):
                found.add(mod.split(".")[2])
    return found


def test_evaluate_does_not_import_the_trainer():
    assert "trainer" not in imported_modules(PKG / "evaluate.py")
    assert "evaluate" in imported_modules(PKG / "trainer.py")


def test_no_module_of_the_package_imports_in_a_circle():
    graph = {p.stem: imported_modules(p) & {q.stem for q in PKG.glob("*.py")} for p in PKG.glob("*.py")}
    graph.pop("__init__")

    def reaches(a, b, seen=()):
        return any(n == b or (n not in seen and reaches(n, b, (*seen, n))) for n in graph.get(a, ()))

    circles = [m for m in graph if reaches(m, m)]
    assert not circles, circles


def test_process_helpers_live_in_launch():
    from sgetaichi.training import launch, trainer

    for name in ("autocast_context", "set_threads", "seed_everything"):
        assert getattr(launch, name).__module__ == "sgetaichi.training.launch"
        assert name not in vars(trainer) or vars(trainer)[name] is getattr(launch, name)
