"""Print the module map of docs/DEVELOPING.md: every module of tracelab with its line count
and the first sentence of its docstring (``python scripts/module_map.py``)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def first_sentence(doc: str | None) -> str:
    if not doc:
        return ""
    text = " ".join(doc.strip().split("\n\n")[0].split())
    cut = text.find(". ")
    return (text if cut < 0 else text[:cut + 1]).replace("|", "\\|")


def main() -> None:
    print("| module | lines | what |")
    print("|---|---|---|")
    for p in sorted((ROOT / "tracelab").rglob("*.py")):
        rel = p.relative_to(ROOT / "tracelab").as_posix()
        src = p.read_text()
        doc = ast.get_docstring(ast.parse(src))
        print(f"| `{rel}` | {len(src.splitlines())} | {first_sentence(doc)} |")


if __name__ == "__main__":
    main()
