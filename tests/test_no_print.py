"""The library logs, the command line prints: no ``print()`` or rich console output in library code.

Output to the console is allowed only in the command-line layer: the CLI modules
(``train/cli.py``, ``train/cli_args.py``, ``train/*_cli.py``), the handlers of subcommands
elsewhere (functions whose first argument is an ``argparse.Namespace``) and ``main()`` functions.
Everything else in ``kalpose_env/``, ``agents/`` and ``train/`` reports through ``logging``
(which the CLI sends to stderr, ``-v`` / ``-q``) or returns what a caller may print.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("kalpose_env", "agents", "train")


def _is_cli_module(path: Path) -> bool:
    rel = path.relative_to(ROOT).as_posix()
    return rel in ("train/cli.py", "train/cli_args.py", "train/__main__.py") or (
        rel.startswith("train/") and path.name.endswith("_cli.py")
    )


def _is_handler(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    if fn.name == "main":
        return True
    args = fn.args.posonlyargs + fn.args.args
    if not args or args[0].annotation is None:
        return False
    return ast.unparse(args[0].annotation) in ("argparse.Namespace", "Namespace")


def _console_calls(tree: ast.AST) -> list[tuple[int, str, list[str]]]:
    """(line, what, enclosing function names) of every print(), x.print() on a console and Console()."""
    found: list[tuple[int, str, list[str]]] = []

    def visit(node: ast.AST, stack: list[ast.FunctionDef | ast.AsyncFunctionDef]) -> None:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            stack = [*stack, node]
        if isinstance(node, ast.Call):
            f = node.func
            what = None
            if isinstance(f, ast.Name) and f.id in ("print", "Console"):
                what = f"{f.id}()"
            elif (
                isinstance(f, ast.Attribute)
                and f.attr == "print"
                and "console" in ast.unparse(f.value).lower()
            ):
                what = f"{ast.unparse(f.value)}.print()"
            elif isinstance(f, ast.Attribute) and f.attr == "Console":
                what = "Console()"
            if what is not None:
                found.append((node.lineno, what, [fn.name for fn in stack if _is_handler(fn)]))
        for child in ast.iter_child_nodes(node):
            visit(child, stack)

    visit(tree, [])
    return found


def _is_main_guard(tree: ast.Module, line: int) -> bool:
    for node in tree.body:
        if isinstance(node, ast.If) and "__name__" in ast.unparse(node.test):
            if node.lineno <= line <= (node.end_lineno or node.lineno):
                return True
    return False


def test_no_console_output_in_library_code() -> None:
    bad = []
    checked = 0
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            checked += 1
            if _is_cli_module(path):
                continue
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for line, what, handlers in _console_calls(tree):
                if handlers or _is_main_guard(tree, line):
                    continue
                bad.append(f"{path.relative_to(ROOT)}:{line}: {what}")
    assert checked > 50
    assert not bad, "console output in library code (use logging):\n" + "\n".join(bad)


def test_the_checker_sees_prints(tmp_path: Path) -> None:
    """The rule catches a print in a library function, a console print and a Console() in a
    lambda, and lets a handler, main() and the __main__ guard print."""
    src = """
import argparse
from rich.console import Console

def lib(x):
    print(x)
    console = Console()
    run(progress=lambda n: console.print(n))

def handler(ns: argparse.Namespace) -> int:
    print("ok")

def main():
    print("ok")

if __name__ == "__main__":
    print("ok")
"""
    tree = ast.parse(src)
    flagged = [(line, what) for line, what, handlers in _console_calls(tree) if not handlers]
    flagged = [f for f in flagged if not _is_main_guard(tree, f[0])]
    assert [what for _, what in flagged] == ["print()", "Console()", "console.print()"]
