"""The packages import in one direction: {config, streaming_stats} -> tactile -> data ->
model -> train -> {serve, sim} -> eval -> viz -> cli. Lazy imports inside functions count: they run
too."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src" / "univlat"
#: a module may import from its own rank or below, never above
RANK = {"config": 0, "streaming_stats": 0, "tactile": 1, "data": 2, "model": 3, "train": 4,
        "serve": 5, "sim": 5, "eval": 6, "demo": 6,
        "viz": 7, "cli_args": 7, "cli": 8, "cli_eval": 8, "cli_serve": 8, "cli_sim": 8,
        "cli_checkpoint": 8, "cli_viz": 8,
        "__main__": 9}


def _node(parts: list[str]) -> str | None:
    return parts[1] if len(parts) > 1 and parts[0] == "univlat" else None


def _edges() -> set[tuple[str, str, str]]:
    edges = set()
    for f in ROOT.rglob("*.py"):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        me = _node(parts)
        if me is None:
            continue
        for n in ast.walk(ast.parse(f.read_text(), str(f))):
            names = []
            if isinstance(n, ast.Import):
                names = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom) and n.module and not n.level:
                names = [n.module]
            for name in names:
                other = _node(name.split("."))
                if other is not None and other != me:
                    edges.add((me, other, str(f.relative_to(ROOT))))
    return edges


def test_every_package_has_a_rank():
    packages = {p.stem if p.is_file() else p.name for p in ROOT.iterdir()
                if (p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").is_file()))
                and p.name != "__init__.py"}
    assert packages <= set(RANK), sorted(packages - set(RANK))


def test_imports_go_one_way():
    upward = sorted(f"{where}: {me} (rank {RANK[me]}) imports {other} (rank {RANK[other]})"
                    for me, other, where in _edges() if RANK[other] > RANK[me])
    assert not upward, "\n".join(upward)


def test_no_cycles_between_siblings():
    graph: dict[str, set[str]] = {}
    for me, other, _ in _edges():
        graph.setdefault(me, set()).add(other)
    for a, outs in graph.items():
        for b in outs:
            assert a not in graph.get(b, set()), f"{a} <-> {b}"
