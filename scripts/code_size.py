"""Lines of code per module, class and function, docstrings and blank lines not counted.

    python -m scripts.code_size difftune_torch/tuner.py difftune_torch/optim [--class-limit 400 --function-limit 80]

Prints each file's lines of code, every class over ``--class-limit`` and every function over
``--function-limit`` (a method counts inside its class and on its own), and exits 1 if any is
over its limit.  A line of code is a non-blank line that is not part of a docstring or a comment.
"""

from __future__ import annotations

import argparse
import ast
import io
import sys
import tokenize
from pathlib import Path


def _docstring_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
                if isinstance(body[0].value.value, str):
                    lines.update(range(body[0].lineno, body[0].end_lineno + 1))
    return lines


def _code_lines(source: str, tree: ast.AST) -> set[int]:
    """The lines that hold a token other than a comment, newline or indentation, outside docstrings."""
    lines: set[int] = set()
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type not in skip:
            lines.update(range(token.start[0], token.end[0] + 1))
    return lines - _docstring_lines(tree)


def measure(path: Path) -> tuple[int, list[tuple[str, str, int]]]:
    """The file's lines of code and ``(kind, qualified name, lines of code)`` of its classes and functions."""
    source = path.read_text()
    tree = ast.parse(source)
    code = _code_lines(source, tree)
    found: list[tuple[str, str, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                kind = "class" if isinstance(child, ast.ClassDef) else "function"
                name = f"{prefix}{child.name}"
                first = min([child.lineno] + [d.lineno for d in child.decorator_list])
                found.append((kind, name, len(code & set(range(first, child.end_lineno + 1)))))
                visit(child, f"{name}.")

    visit(tree, "")
    return len(code), found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path)
    parser.add_argument("--class-limit", type=int, default=400)
    parser.add_argument("--function-limit", type=int, default=80)
    args = parser.parse_args(argv)
    files = sorted(p for path in args.paths for p in ([path] if path.is_file() else path.rglob("*.py")))
    total, over = 0, 0
    for path in files:
        lines, parts = measure(path)
        total += lines
        print(f"{lines:6d}  {path}")
        for kind, name, size in parts:
            limit = args.class_limit if kind == "class" else args.function_limit
            if size > limit:
                over += 1
                print(f"{size:6d}    {kind} {name} (over {limit})")
    print(f"{total:6d}  in all; {over} over their limit")
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
