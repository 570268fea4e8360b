"""Issue #15's size rules, kept: no function over 80 lines, no module over 500, in ``src/`` and ``flows/``."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([*(ROOT / "src" / "ralpmr").rglob("*.py"), *(ROOT / "flows").rglob("*.py")])
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 500


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT))


def test_no_module_over_500_lines():
    assert len(SOURCES) > 100
    sizes = {_name(p): len(p.read_text(encoding="utf-8").splitlines()) for p in SOURCES}
    assert not {k: n for k, n in sizes.items() if n > MAX_MODULE_LINES}


def test_no_function_over_80_lines():
    too_long = [
        f"{_name(p)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
        for p in SOURCES
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8")))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not too_long
