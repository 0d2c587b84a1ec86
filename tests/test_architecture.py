"""The package's dependency direction, read from every import of ``src/qdp`` (those inside functions too).

Rooms (the sub-packages of ``qdp``) are ordered as the design notes (DESIGN.md) draw them: a room
imports only the rooms below it. One difference, by what the code does: ``training`` (the generic
loop, its config, checkpoints) sits *below* ``policies``, whose training entry points call it; and
``rollout`` (the one episode runner), which the notes leave inside evaluation, is a room of its own
between ``expert`` and ``data``, since demonstration collection runs its episodes through it too.
``ROOMS`` is the one table of that order; the tests read every
``import`` statement with :mod:`ast` (nothing is imported) and check

* the direction of every import of a qdp module;
* that qdp modules import each other at module level: an import inside a function hides a cycle or
  a backward arrow, so it is allowed only where ``LAZY_QDP`` gives the reason;
* that optional extras (not installed by ``scripts/setup.sh``) are imported only inside functions;
* that the module-level imports between qdp modules have no cycle.

``KNOWN_VIOLATIONS`` / ``KNOWN_LAZY`` list what is still wrong in files other engineers are
restructuring (a TODO names the owner each); an entry that no longer occurs fails the test, so the
lists only shrink.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# room -> the rooms it may import directly; a room may also import whatever those may (closure).
ROOMS: dict[str, set[str]] = {
    "common": set(),                # files, videos: no qdp import at all
    "assembly": {"common"},         # pure domain: furniture, Skill / Query, transforms, predicates
    "sim": {"assembly"},            # MuJoCo scene, robots, threads, cameras, the environments
    "expert": {"sim"},              # the scripted FSM skills, assembly orders
    "rollout": {"expert"},          # the one episode runner: queries until done or time-out, judged
    "data": {"rollout"},            # the store, collection (runs the expert), sampler, replay
    "perception": {"assembly"},     # point clouds; the robot's hand reaches it as data, not from sim
    "models": {"common"},           # network blocks
    "training": {"models"},         # the generic loop, its config, checkpoints, metric sinks
    "policies": {"training", "perception", "data"},  # QDP, BC, DP3: configs, models, runtimes
    "evaluation": {"policies"},     # the policy factory, the harness, on-policy state collection, tables
    "planner": {"evaluation"},      # segmenters, marks, VLM clients and the rule-based planner
    "robot": {"evaluation"},        # arm and rig contracts, the simulator's and hardware back-ends, safety
    "agent": {"planner", "robot"},  # the hierarchy: planner -> query -> skill runtime; the deployment loop
    "cli": {"agent"},               # the ``qdp`` sub-commands; nothing imports it
}
ROOT_ROOM = "common"  # ``qdp/__init__.py``: version constants and the MuJoCo GL default

# Imports inside functions of qdp modules that are wanted, with the reason.
LAZY_QDP: dict[str, str] = {
    "qdp.cli": "each sub-command imports its rooms when it runs, so `qdp --help` and light commands "
               "(plan, report) do not load torch and MuJoCo",
}

# Optional extras: imported inside the function that needs them, never at module level, so the
# base install (scripts/setup.sh) imports every module.
OPTIONAL_EXTRAS = {
    "openai": "the OpenAI VLM client (an API key and the network)",
    "sam2": "SAM 2 segmentation for the planner (local weights)",
    "pyrealsense2": "live RealSense capture",
    "tensorboard": "TensorBoard metrics sink",
    "wandb": "offline wandb metrics sink",
    "ray": "a parallel back-end not in the base install",
    "accelerate": "multi-GPU training helpers",
    "open3d": "point-cloud viewers",
    "plotly": "figures, optional for the base install",
    "cv2": "OpenCV's ChArUco detector and hand-eye solver for qdp calibrate",
    "pyarrow": "LeRobot dataset export / import (qdp export lerobot)",
    "kortex_api": "Kinova's Kortex Python API (a wheel from Kinova, not on the package index)",
}

# (importer, imported room) pairs still pointing the wrong way, in files owned by other engineers.
KNOWN_VIOLATIONS: dict[tuple[str, str], str] = {
}

# qdp modules whose in-function qdp imports are still to be lifted (none hides a cycle), owned by others.
KNOWN_LAZY: dict[str, str] = {
}


@dataclass(frozen=True)
class Imp:
    module: str      # importer, dotted
    target: str      # imported module, dotted (``from a import b`` gives ``a``)
    in_function: bool
    line: int


def _module_name(path: Path) -> tuple[str, str]:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
        return ".".join(parts), ".".join(parts)
    return ".".join(parts), ".".join(parts[:-1])


@lru_cache(maxsize=1)
def all_imports() -> tuple[Imp, ...]:
    out = []
    for path in sorted((SRC / "qdp").rglob("*.py")):
        mod, pkg = _module_name(path)
        tree = ast.parse(path.read_text(), str(path))

        def visit(node, in_function: bool):
            for child in ast.iter_child_nodes(node):
                inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                if isinstance(child, ast.Import):
                    out.extend(Imp(mod, a.name, inside, child.lineno) for a in child.names)
                elif isinstance(child, ast.ImportFrom):
                    if child.level:
                        base = pkg.split(".")[: len(pkg.split(".")) - (child.level - 1)]
                        target = ".".join(base + ([child.module] if child.module else []))
                    else:
                        target = child.module
                    out.append(Imp(mod, target, inside, child.lineno))
                visit(child, inside)

        visit(tree, False)
    return tuple(out)


def room(module: str) -> str:
    parts = module.split(".")
    return ROOT_ROOM if len(parts) == 1 else parts[1]


@lru_cache(maxsize=None)
def may_import(r: str) -> frozenset[str]:
    seen: set[str] = set()
    todo = list(ROOMS[r])
    while todo:
        x = todo.pop()
        if x not in seen:
            seen.add(x)
            todo.extend(ROOMS[x])
    return frozenset(seen | {r})


def _qdp(imps):
    return [i for i in imps if i.target == "qdp" or i.target.startswith("qdp.")]


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def test_every_room_is_in_the_table():
    rooms = {p.name for p in (SRC / "qdp").iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert rooms == set(ROOMS), f"rooms on disk {sorted(rooms)} vs ROOMS {sorted(ROOMS)}"


def test_imports_point_down_the_room_order():
    bad, used = [], set()
    for i in _qdp(all_imports()):
        src, dst = room(i.module), room(i.target)
        if dst in may_import(src):
            continue
        if (i.module, dst) in KNOWN_VIOLATIONS:
            used.add((i.module, dst))
            continue
        bad.append(f"{i.module}:{i.line} ({src}) imports {i.target} ({dst})")
    assert not bad, "imports against the room order (ROOMS):\n" + "\n".join(bad)
    stale = set(KNOWN_VIOLATIONS) - used
    assert not stale, f"KNOWN_VIOLATIONS entries that no longer occur (delete them): {sorted(stale)}"


def test_qdp_modules_import_each_other_at_module_level():
    bad, used = [], set()
    for i in _qdp(all_imports()):
        if not i.in_function:
            continue
        if any(_under(i.module, p) for p in LAZY_QDP):
            continue
        owner = next((p for p in KNOWN_LAZY if _under(i.module, p)), None)
        if owner:
            used.add(owner)
            continue
        bad.append(f"{i.module}:{i.line} imports {i.target} inside a function")
    assert not bad, ("imports of qdp modules inside functions (lift them, or resolve the cycle they hide):\n"
                     + "\n".join(bad))
    stale = set(KNOWN_LAZY) - used
    assert not stale, f"KNOWN_LAZY entries with no in-function import left (delete them): {sorted(stale)}"


def test_optional_extras_are_imported_lazily():
    bad = [f"{i.module}:{i.line} imports {i.target} at module level"
           for i in all_imports() if not i.in_function and i.target.split(".")[0] in OPTIONAL_EXTRAS]
    assert not bad, "optional extras must be imported inside the function that needs them:\n" + "\n".join(bad)


def test_module_level_imports_have_no_cycle():
    modules = {i.module for i in all_imports()}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for i in _qdp(all_imports()):
        if i.in_function:
            continue
        t = i.target
        while t not in modules and "." in t:  # ``from qdp.assembly import predicates`` names a package
            t = t.rsplit(".", 1)[0]
        if t in modules and t != i.module:
            graph[i.module].add(t)
    # a package's __init__ importing its own sub-modules is not a cycle: drop child -> parent-package edges
    for m in graph:
        graph[m] = {t for t in graph[m] if not _under(m, t)}
    index, low, stack, on, sccs = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    assert not sccs, f"import cycles among qdp modules: {sccs}"


def test_the_allowed_exceptions_are_few():
    """The exceptions are a short, explicit list; growing it needs a reason, not a habit."""
    assert len(LAZY_QDP) <= 2 and len(KNOWN_VIOLATIONS) + len(KNOWN_LAZY) <= 20
