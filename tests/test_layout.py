"""The floors of docs/design.md §1, read off the code: every import of every module (at the top and inside
functions) runs down the floors, no package or file imports itself round a cycle, the simulator is reached only by
the backend that opens it and the oracle's command, and the shared infrastructure (``xray6d/*.py``) imports nothing
of the packages."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("calibration", "dataset", "hardware", "acquire", "labeling", "model")

#: what each package may import of ours (design §1); ``hardware.sim`` is a node of its own, and ``infra`` the
#: modules at the namespace's root (errors, atomic writes, PNG, resources, config, the CLI error rule), which all
#: may import.
MAY_IMPORT = {
    "infra": set(),
    "calibration": set(),
    "dataset": {"calibration"},
    "hardware": {"calibration"},
    "hardware.sim": {"calibration", "dataset", "hardware"},
    "acquire": {"hardware", "calibration"},
    "labeling": {"acquire", "dataset", "calibration"},
    "model": {"dataset", "calibration"},
}
#: the only modules outside hardware/sim that may import it, and only inside a function (never at load time)
SIM_OPENERS = {"xray6d.acquire.backends", "xray6d.labeling.cli"}
#: labeling reads sessions and nothing else of acquire
LABELING_FROM_ACQUIRE = {"xray6d.acquire.session"}


def _modules() -> dict[str, Path]:
    mods = {}
    for p in (ROOT / "xray6d").glob("*.py"):
        mods["xray6d" if p.stem == "__init__" else f"xray6d.{p.stem}"] = p
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = "xray6d." + ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = p
    return mods


def _imports(path: Path) -> list[tuple[str, int, bool]]:
    """(module, line, inside a function) for every import of ours in ``path``; ``from a import b`` counts ``a`` and
    ``a.b`` (b may be a module)."""
    tree = ast.parse(path.read_text(), str(path))
    out = []

    def walk(node, nested: bool):
        for child in ast.iter_child_nodes(node):
            inner = nested or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, nested) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                assert child.level == 0, f"{path}:{child.lineno}: relative import; import xray6d.... by name"
                out.append((child.module, child.lineno, nested))
                out.extend((f"{child.module}.{a.name}", child.lineno, nested) for a in child.names)
            walk(child, inner)

    walk(tree, False)
    return [(m, ln, nested) for m, ln, nested in out if m.split(".")[0] in PACKAGES + ("xray6d",)]


def _node(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "xray6d" or len(parts) < 2:
        return None
    if parts[1] not in PACKAGES:
        return "infra" if (ROOT / "xray6d" / f"{parts[1]}.py").is_file() else None
    return "hardware.sim" if parts[1:3] == ["hardware", "sim"] else parts[1]


def _graph():
    mods = _modules()
    edges = defaultdict(set)
    arrows = []
    for name, path in mods.items():
        for target, line, nested in _imports(path):
            if target.split(".")[0] in PACKAGES:
                raise AssertionError(f"{path}:{line}: imports {target} by its bare name; write xray6d.{target}")
            if target in mods and target != name:
                edges[name].add(target)
            arrows.append((name, path, line, target, nested))
    return mods, edges, arrows


def test_every_import_runs_down_the_floors():
    mods, _, arrows = _graph()
    assert len(mods) > 80 and len(arrows) > 300  # the walk found the code
    bad = []
    for name, path, line, target, nested in arrows:
        src, dst = _node(name), _node(target)
        if dst is None or src == dst or dst == "infra":
            continue
        where = f"{path.relative_to(ROOT)}:{line} imports {target}"
        if dst == "hardware.sim" and src != "hardware.sim":
            if name not in SIM_OPENERS:
                bad.append(f"{where}: only the sim backend and the oracle's command import the simulator")
            elif not nested:
                bad.append(f"{where}: at load time; import the simulator where it is opened")
            continue
        if dst not in MAY_IMPORT[src]:
            bad.append(f"{where}: {src} may import only {sorted(MAY_IMPORT[src]) or 'nothing of ours'}")
        elif src == "labeling" and dst == "acquire" and not any(target.startswith(m) for m in LABELING_FROM_ACQUIRE):
            bad.append(f"{where}: labeling reads sessions ({', '.join(LABELING_FROM_ACQUIRE)}) and nothing else")
    assert not bad, "\n".join(bad)


def test_no_module_imports_itself_round_a_cycle():
    mods, edges, _ = _graph()
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def connect(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(mods):
        if v not in index:
            connect(v)
    assert sum(len(e) for e in edges.values()) > 200
    assert not cycles, cycles


def test_a_real_run_and_labeling_never_load_the_simulator():
    import subprocess
    import sys

    code = ("import sys, xray6d.acquire.run, xray6d.acquire.cli, xray6d.labeling.project, xray6d.labeling.cli, "
            "xray6d.model.cli, xray6d.calibration.cli; "
            "print(sorted(m for m in sys.modules if m.startswith('xray6d.hardware.sim')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
