"""The package's layout: no import cycle between the Baxter task and its data and kinematics,
one atomic writer, one helper that quiets Lightning. Imports are read from the source (every
import statement, function-level ones included), so a lazy import inside a function counts."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "eaip_torch"


@functools.cache
def _nodes(path: Path) -> tuple[ast.AST, ...]:
    """Every node of a source file's syntax tree (parsed once per test session)."""
    return tuple(ast.walk(ast.parse(path.read_text())))


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(name: str, path: Path, known) -> set[str]:
    deps = set()
    for node in _nodes(path):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            cands = [mod] + [f"{mod}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            cands = [a.name for a in node.names]
        else:
            continue
        deps.update(c for c in cands if c in known)
    return deps - {name}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: _imports(m, p, mods) for m, p in mods.items()}


def _reachable(graph, start) -> set[str]:
    seen, stack = set(), [start]
    while stack:
        for dep in graph[stack.pop()]:
            if dep not in seen:
                seen.add(dep)
                stack.append(dep)
    return seen


def test_the_baxter_task_is_imported_by_nothing_it_imports():
    graph = _graph()
    task = "eaip_torch.baxter.task"
    assert {"eaip_torch.data.baxter", "eaip_torch.kinematics"} <= graph[task]
    back = [m for m in _reachable(graph, task) if task in _reachable(graph, m)]
    assert not back, f"{task} is imported back by {back}"
    assert "eaip_torch.baxter_task" not in graph


def test_kinematics_imports_no_data_or_task_module():
    graph = _graph()
    for mod in ("eaip_torch.kinematics", "eaip_torch.kinematics.baxter"):
        bad = [
            m
            for m in _reachable(graph, mod)
            if m.startswith(("eaip_torch.data", "eaip_torch.baxter"))
        ]
        assert not bad, (mod, bad)


def _defs(name: str) -> list[str]:
    hits = []
    for p in PKG.rglob("*.py"):
        for node in _nodes(p):
            if isinstance(node, ast.FunctionDef | ast.ClassDef) and node.name == name:
                hits.append(str(p.relative_to(PKG)))
    return hits


def test_one_atomic_writer_and_one_lightning_quieter():
    assert _defs("write_atomic") == ["atomic.py"]
    assert _defs("atomic_file") == ["atomic.py"] and _defs("atomic_dir") == ["atomic.py"]
    for old in ("_atomic_file", "_atomic_dir", "_quiet_lightning"):
        assert _defs(old) == [], old
    assert _defs("quiet_lightning") == ["_lightning.py"]
    # every os.fsync / os.replace of the package is in the one writer
    for p in PKG.rglob("*.py"):
        text = p.read_text()
        if p.name != "atomic.py":
            assert "os.replace(" not in text and "os.fsync(" not in text, p


def test_atomic_writer_fsyncs_the_file_and_its_folder(tmp_path, monkeypatch):
    import os

    from eaip_torch import atomic

    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append("fsync-dir" if os.path.isdir(f"/proc/self/fd/{fd}") else "fsync-file")
        return real_fsync(fd)

    def replace(a, b):
        events.append("replace")
        return real_replace(a, b)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    atomic.write_atomic(tmp_path / "f.json", "{}")
    assert events == ["fsync-file", "replace", "fsync-dir"]
    events.clear()
    with atomic.atomic_dir(tmp_path / "folder", overwrite=False) as d:
        (d / "a.csv").write_text("t\n0\n")
    assert events[:2] == ["fsync-file", "fsync-dir"] and "replace" in events
    assert events[-1] == "fsync-dir"
    assert (tmp_path / "folder" / "a.csv").read_text() == "t\n0\n"
