"""A small AST-level mutation tester: mutate one file, run a chosen test subset per mutant.

Not part of CI. Run it on a *private copy* of the tree (other people edit the working tree)::

    git archive HEAD | tar -x -C /tmp/mut
    python tools/mutate.py --root /tmp/mut --file controller/law.py \\
        --tests tests/test_controller_law.py --timeout 60 --sample 60 --seed 1 --json /tmp/law.json

Mutation operators (each mutant changes one node of the module's AST, which is then unparsed):

* ``cmp``: a comparison flipped (``<`` <-> ``<=``, ``>`` <-> ``>=``, ``==`` <-> ``!=``, ``is`` <-> ``is not``,
  ``in`` <-> ``not in``);
* ``binop``: an arithmetic or bit operator swapped (``+`` <-> ``-``, ``*`` <-> ``/``, ``//`` -> ``/``,
  ``%`` -> ``//``, ``**`` -> ``*``, ``&`` <-> ``|``, ``^`` -> ``|``, ``<<`` <-> ``>>``), also in ``+=``-style
  statements;
* ``const``: an int or float constant ``c`` replaced by ``c + 1`` and by ``c - 1`` (bools flipped);
* ``boolop``: ``and`` <-> ``or``; ``not``: a ``not x`` replaced by ``x``;
* ``stmt``: a statement (assignment, expression, ``raise``, ``return``, ``del``, ``continue``/``break``)
  replaced by ``pass``.

Docstrings, annotations, ``__all__``, f-strings and string constants are never mutated. A mutant
that does not compile is dropped. Each mutant is written over the file in ``--root`` (the original is
restored afterwards, also on Ctrl-C), bytecode caching is off (a stale ``.pyc`` of the same size and
second would otherwise run the wrong code), Hypothesis runs derandomized, without deadlines and
without shrinking (a plugin written into ``--root``: the same examples for every mutant, no "deadline
exceeded" on a loaded machine, and a failure reported at once instead of after minutes of shrinking),
and the tests run with ``-x`` under a timeout:
``killed`` (the tests failed), ``survived`` (they passed), ``timeout``; a bare string statement (an
attribute docstring) replaced by ``pass`` is reported ``equivalent`` without a run. ``--sample N``
runs a random sample of N mutants (``--seed``) when the file has more.
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import os
import random
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

CMP_SWAP: dict[type[ast.cmpop], type[ast.cmpop]] = {
    ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In,
}
BIN_SWAP: dict[type[ast.operator], type[ast.operator]] = {
    ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Div,
    ast.Mod: ast.FloorDiv, ast.Pow: ast.Mult, ast.BitAnd: ast.BitOr, ast.BitOr: ast.BitAnd,
    ast.BitXor: ast.BitOr, ast.LShift: ast.RShift, ast.RShift: ast.LShift,
}
PLUGIN = "mutate_settings"
PLUGIN_SOURCE = '''"""pytest plugin of tools/mutate.py: Hypothesis derandomized, no deadline or shrink."""
try:
    from hypothesis import Phase, settings
except ImportError:
    pass
else:  # no shrink phase: a mutant needs a verdict, not a minimal example (shrinking took > 90 s)
    settings.register_profile("mutate", derandomize=True, deadline=None, print_blob=False,
                              phases=[Phase.explicit, Phase.reuse, Phase.generate])
    settings.load_profile("mutate")
'''
STMTS = (ast.Assign, ast.AugAssign, ast.AnnAssign, ast.Expr, ast.Raise, ast.Return, ast.Delete,
         ast.Continue, ast.Break)


@dataclass
class Mutant:
    """One mutation: ``index`` in the module's walk order, the operator, where, and what changed."""

    index: int
    op: str
    line: int
    col: int
    what: str
    status: str = "pending"  # killed | survived | timeout
    seconds: float = 0.0


def _protected(tree: ast.Module) -> set[int]:
    """ids of nodes never mutated: docstrings, annotations, __all__, f-strings and what is in them."""
    keep: set[int] = set()

    def mark(node: ast.AST | None) -> None:
        if node is not None:
            keep.update(id(n) for n in ast.walk(node))

    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body:
            first = body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                mark(first)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            mark(node.returns)
            for a in [*node.args.args, *node.args.posonlyargs, *node.args.kwonlyargs,
                      node.args.vararg, node.args.kwarg]:
                if a is not None:
                    mark(a.annotation)
        elif isinstance(node, ast.AnnAssign):
            mark(node.annotation)
        elif isinstance(node, ast.JoinedStr):
            mark(node)
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__"
                                                  for t in node.targets):
            mark(node)
        elif isinstance(node, ast.ImportFrom) and node.module == "__future__":
            mark(node)
    return keep


def _sites(tree: ast.Module) -> Iterator[tuple[ast.AST, str, str, object]]:
    """(node, op, description, argument) for every mutation of ``tree``."""
    keep = _protected(tree)
    for node in ast.walk(tree):
        if id(node) in keep:
            continue
        if isinstance(node, ast.Compare):
            for k, cop in enumerate(node.ops):
                if type(cop) in CMP_SWAP:
                    yield node, "cmp", f"{type(cop).__name__} -> {CMP_SWAP[type(cop)].__name__}", k
        elif isinstance(node, (ast.BinOp, ast.AugAssign)) and type(node.op) in BIN_SWAP:
            yield node, "binop", f"{type(node.op).__name__} -> {BIN_SWAP[type(node.op)].__name__}", None
        elif isinstance(node, ast.BoolOp):
            yield node, "boolop", "and <-> or", None
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            yield node, "not", "not x -> x", None
        elif isinstance(node, ast.Constant) and not isinstance(node.value, str):
            v = node.value
            if isinstance(v, bool):
                yield node, "const", f"{v} -> {not v}", not v
            elif isinstance(v, (int, float)) and not isinstance(v, complex):
                yield node, "const", f"{v!r} -> {v + 1!r}", v + 1
                yield node, "const", f"{v!r} -> {v - 1!r}", v - 1
        if isinstance(node, STMTS) and id(node) not in keep:
            yield node, "stmt", f"{type(node).__name__} -> pass", None


def _apply(tree: ast.Module, index: int) -> tuple[ast.Module, ast.AST]:
    """A deep copy of ``tree`` with mutation number ``index`` applied; returns (tree, mutated node)."""
    new = copy.deepcopy(tree)
    for k, (node, op, _what, arg) in enumerate(_sites(new)):
        if k != index:
            continue
        if op == "cmp":
            assert isinstance(node, ast.Compare) and isinstance(arg, int)
            node.ops[arg] = CMP_SWAP[type(node.ops[arg])]()
        elif op == "binop":
            assert isinstance(node, (ast.BinOp, ast.AugAssign))
            node.op = BIN_SWAP[type(node.op)]()
        elif op == "boolop":
            assert isinstance(node, ast.BoolOp)
            node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        elif op == "not":
            assert isinstance(node, ast.UnaryOp)
            _replace(new, node, node.operand)
        elif op == "const":
            assert isinstance(node, ast.Constant)
            node.value = arg
        elif op == "stmt":
            _replace(new, node, ast.Pass())
        return new, node
    raise IndexError(index)


def _replace(tree: ast.AST, old: ast.AST, new: ast.AST) -> None:
    for parent in ast.walk(tree):
        for field, value in ast.iter_fields(parent):
            if value is old:
                setattr(parent, field, new)
                return
            if isinstance(value, list) and any(v is old for v in value):
                value[next(i for i, v in enumerate(value) if v is old)] = new
                return
    raise LookupError("node not found")


def _is_string_statement(tree: ast.Module, m: Mutant) -> bool:
    """True if mutant ``m`` replaces a bare string expression (an attribute docstring) by ``pass``."""
    node = next(n for k, (n, _op, _w, _a) in enumerate(_sites(tree)) if k == m.index)
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) \
        and isinstance(node.value.value, str)


def mutants(source: str) -> tuple[ast.Module, list[Mutant]]:
    """Parse ``source``; return its tree and every mutant (not yet run)."""
    tree = ast.parse(source)
    out = [Mutant(k, op, getattr(n, "lineno", 0), getattr(n, "col_offset", 0), what)
           for k, (n, op, what, _arg) in enumerate(_sites(tree))]
    return tree, out


def run_one(root: Path, target: Path, code: str, tests: list[str], timeout_s: float) -> tuple[str, float]:
    """Write ``code`` over ``target`` and run ``tests``; return (status, seconds)."""
    target.write_text(code)
    env = dict(os.environ, PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1")
    t0 = time.monotonic()
    try:
        argv = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly",
                "-p", PLUGIN, *tests]
        proc = subprocess.run(argv, cwd=root, env=env, timeout=timeout_s, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - t0
    return ("survived" if proc.returncode == 0 else "killed"), time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, required=True,
                    help="a private copy of the tree (never the checkout)")
    ap.add_argument("--file", required=True, help="the file to mutate, relative to --root")
    ap.add_argument("--tests", nargs="+", required=True, help="pytest arguments: files or node ids")
    ap.add_argument("--timeout", type=float, default=120.0, help="per mutant, seconds")
    ap.add_argument("--sample", type=int, default=0, help="run only N random mutants (0: all)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--lines", default="", help="only mutants on these lines, e.g. 93-120,404-412")
    ap.add_argument("--only", default="", help="only these mutant numbers, e.g. 6,7,53 (from a report)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    args = ap.parse_args(argv)

    root = args.root.resolve()
    if (root / ".git").exists():
        ap.error(f"--root {root} is a git checkout: run on a private copy (git archive HEAD | tar -x -C DIR)")
    target = root / args.file
    original = target.read_text()
    tree, every = mutants(original)
    chosen = every
    if args.lines:
        spans = [tuple(int(x) for x in part.split("-")) for part in args.lines.split(",")]
        chosen = [m for m in chosen if any(lo <= m.line <= (hi[0] if hi else lo) for lo, *hi in spans)]
    if args.only:
        wanted = {int(x) for x in args.only.split(",")}
        chosen = [m for m in chosen if m.index in wanted]
    if args.sample and len(chosen) > args.sample:
        chosen = sorted(random.Random(args.seed).sample(chosen, args.sample), key=lambda m: m.index)
    if args.list:
        for m in chosen:
            print(f"#{m.index} {args.file}:{m.line}:{m.col} {m.op}: {m.what}")
        print(f"{len(chosen)} of {len(every)} mutants")
        return 0
    (root / f"{PLUGIN}.py").write_text(PLUGIN_SOURCE)
    for pyc in (target.parent / "__pycache__").glob(f"{target.stem}.*.pyc"):
        pyc.unlink()
    baseline, secs = run_one(root, target, original, args.tests, args.timeout)
    if baseline != "survived":
        print(f"the unmutated tests do not pass ({baseline}); fix that first", file=sys.stderr)
        return 2
    print(f"baseline passes in {secs:.1f} s; {len(chosen)} of {len(every)} mutants", flush=True)
    try:
        for m in chosen:
            new, _node = _apply(tree, m.index)
            if m.op == "stmt" and _is_string_statement(tree, m):
                m.status = "equivalent"  # an attribute docstring (a bare string) removed: a no-op
                continue
            try:
                code = ast.unparse(new)
                compile(code, str(target), "exec")
            except (SyntaxError, ValueError):
                m.status = "invalid"
                continue
            m.status, m.seconds = run_one(root, target, code, args.tests, args.timeout)
            if m.status != "killed":
                print(f"  {m.status.upper()} #{m.index} {args.file}:{m.line} {m.op}: {m.what}", flush=True)
    finally:
        target.write_text(original)
    counts = {s: sum(m.status == s for m in chosen)
              for s in ("killed", "survived", "timeout", "invalid", "equivalent")}
    tally = ", ".join(f"{v} {k}" for k, v in counts.items())
    print(f"{args.file}: {len(chosen)} run of {len(every)}: {tally}")
    if args.json is not None:
        args.json.write_text(json.dumps({"file": args.file, "tests": args.tests, "total": len(every),
                                         "run": len(chosen), "counts": counts,
                                         "mutants": [asdict(m) for m in chosen]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
