"""The package's house plan, checked from its source (ast; nothing is imported): docs/architecture.md.

Five rules, each a test that names every offence:

1. **No import circle** between the package's modules (every import counts, at any depth).
2. **Dependencies point down**: every module sits in one layer of `LAYERS` (bottom first) and imports only
   from its own layer or lower ones. A module missing from `LAYERS` fails too, so a new module is placed
   on purpose.
3. **No import inside a function** (a `def`, `async def` or `lambda` body), where it would hide a circle
   or an upward import from a reader: imports are at the top of the module. Exceptions: `IMPORT_EXCEPTIONS`
   (the CLI's import of its commands and of the cluster, for start-up time), each with its reason.
4. **No module-level mutable state**: no `global` statement; a module-level name bound to a mutable
   container (a list, dict or set display or comprehension, or a call of list, dict, set, bytearray or a
   collections container) must be an UPPER_CASE constant by convention, and nothing in the package
   mutates such a name (item assignment or deletion, augmented assignment, or a mutating method: append,
   extend, insert, remove, pop, popitem, clear, update, setdefault, add, discard, sort, reverse), in its
   module or through an import of it. A record of what ran belongs to the caller that records it; a
   cache is `functools.cache`. Exceptions: `STATE_EXCEPTIONS`, each with its reason.
5. **No module uses another module's private names** (`other._name` or `from other import _name`):
   what one module needs from another is public there, so a reader of `other` sees what depends on it.

Run as a script on any package folder to list the offences there:
`python tests/test_architecture.py /path/to/mjx_fable` (main's layout before issue 19 fails rules 1-4).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mjx_fable"

# Bottom first. A module may import from its own layer and the layers below it (circles are rule 1's).
LAYERS: tuple[tuple[str, ...], ...] = (
    # The package root (environment set-up before jax and MuJoCo load), files and errors, the cache, and
    # the processes a run is spread over (jax.distributed).
    ("mjx_fable", "mjx_fable.errors", "mjx_fable.files", "mjx_fable.cache", "mjx_fable.cluster"),
    # Physics engines: generic MuJoCo stepping (MJX on the JAX device, native MuJoCo on the host) behind
    # one interface, the rule that picks one, and where its program runs.
    ("mjx_fable.physics", "mjx_fable.physics.mjx", "mjx_fable.physics.native", "mjx_fable.physics.native_ffi",
     "mjx_fable.actuator"),
    # The Fable robot: MJCF, numbers, variants, friction schedules.
    ("mjx_fable.robot",),
    # Control: the CPG, the PID, the LWPR, the cerebellum and the controller registry.
    ("mjx_fable.control", "mjx_fable.control.cpg", "mjx_fable.control.pid", "mjx_fable.control.lwpr",
     "mjx_fable.control.cerebellum"),
    # One robot, one parameter set (the rollout); the genome; what a batch needs in memory; the torque
    # budget of a reference; the figures.
    ("mjx_fable.rollout", "mjx_fable.genome", "mjx_fable.memory", "mjx_fable.budget", "mjx_fable.plots"),
    # The configuration gathers the sections' dataclasses.
    ("mjx_fable.config",),
    # The study's configuration: its sweep (config's) and the tests after it.
    ("mjx_fable.study_config",),
    # What an evolution evaluates (config -> robot, variants, decoding, jitted evaluator), then what it
    # leaves in its folder (checkpoints, resume, logs), then the loop between them.
    ("mjx_fable.problem",),
    ("mjx_fable.runfolder",),
    ("mjx_fable.evolve",),
    ("mjx_fable.experiments",),
    ("mjx_fable.render",),
    # The study (stages, statistics, report) and the benchmarks, side by side.
    ("mjx_fable.study", "mjx_fable.study.records", "mjx_fable.study.stats", "mjx_fable.study.report", "mjx_fable.study.compare",
     "mjx_fable.study.reproduce",
     "mjx_fable.bench", "mjx_fable.bench.common", "mjx_fable.bench.throughput", "mjx_fable.bench.settings",
     "mjx_fable.bench.warm_start", "mjx_fable.bench.backends", "mjx_fable.bench.sweep", "mjx_fable.bench.crossing",
     "mjx_fable.bench.controller"),
    # The command line (light: the parser) above what each command does (the whole stack).
    ("mjx_fable.cli", "mjx_fable.cli.__main__", "mjx_fable.cli.commands", "mjx_fable.cli.common",
     "mjx_fable.cli.evolve_cmd", "mjx_fable.cli.evaluate_cmd", "mjx_fable.cli.study_cmd", "mjx_fable.cli.render_cmd"),
)

# "module:function" -> why its import cannot be at the top.
IMPORT_EXCEPTIONS: dict[str, str] = {
    "mjx_fable.cli:_main": "the command line answers --help and argument errors in a fraction of a second: "
                          "mjx_fable.cli.commands (jax, MuJoCo, pandas, matplotlib: 5-10 s) is imported only once the "
                          "arguments parse, for the command that runs (issue 26)",
    "mjx_fable.cli:join_cluster": "the same start-up time, and jax.distributed must start before the stack's "
                                  "modules make their first JAX arrays at import: mjx_fable.cluster (jax) is "
                                  "imported only when a cluster option is given (issue 28)",
}

STATE_EXCEPTIONS = {
    "mjx_fable.files._fault_counts": "the fault-injection hook counts how often a point was reached in this "
                                     "process (MJX_FABLE_FAULT=point@n); inert unless that variable is set",
}

_MUTABLE_CALLS = {"list", "dict", "set", "bytearray", "defaultdict", "OrderedDict", "Counter", "deque"}
_MUTATORS = {"append", "extend", "insert", "remove", "pop", "popitem", "clear", "update", "setdefault", "add",
             "discard", "sort", "reverse"}


# ---------------------------------------------------------------------------------------------- reading


def modules(package: Path) -> dict[str, Path]:
    """Module name -> file, for every .py file of the package."""
    out = {}
    for f in sorted(package.rglob("*.py")):
        parts = f.relative_to(package.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _resolve(mod: str, node: ast.ImportFrom, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = mod.split(".") if is_package else mod.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


class Import:
    def __init__(self, target: str, line: int, function: str | None):
        self.target, self.line, self.function = target, line, function


def imports(mods: dict[str, Path], mod: str) -> list[Import]:
    """The package modules `mod` imports, with the line and the enclosing function (None at module level).
    `from pkg import name` is an import of `pkg.name` when that is a module, else of `pkg`."""
    path = mods[mod]
    tree = ast.parse(path.read_text(), str(path))
    out: list[Import] = []

    def visit(node, function):
        for child in ast.iter_child_nodes(node):
            fn = function
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                fn = child.name if function is None else f"{function}.{child.name}"
            elif isinstance(child, ast.Lambda):
                fn = "<lambda>" if function is None else f"{function}.<lambda>"
            if isinstance(child, ast.Import):
                for a in child.names:
                    out.append(Import(a.name, child.lineno, function))
            elif isinstance(child, ast.ImportFrom):
                base = _resolve(mod, child, path.name == "__init__.py")
                for a in child.names:
                    sub = f"{base}.{a.name}"
                    out.append(Import(sub if sub in mods else base, child.lineno, function))
            visit(child, fn)

    visit(tree, None)
    return out


def internal(mods: dict[str, Path], mod: str) -> list[Import]:
    """`imports` restricted to the package's own modules (a submodule import names its module)."""
    out = []
    for imp in imports(mods, mod):
        target = imp.target
        while target and target not in mods:
            target = target.rpartition(".")[0]
        if target and (target == "mjx_fable" or target.startswith("mjx_fable.")) and target != mod:
            out.append(Import(target, imp.line, imp.function))
    return out


# ---------------------------------------------------------------------------------------------- rules


def circles(package: Path = PACKAGE) -> list[str]:
    """Rule 1: every import circle, as "a -> b -> ... -> a" (one per strongly connected group)."""
    mods = modules(package)
    graph = {m: sorted({i.target for i in internal(mods, m)}) for m in mods}
    index, low, stack, on, groups, counter = {}, {}, [], set(), [], [0]

    def strong(v):  # Tarjan
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in graph:
        if v not in index:
            strong(v)
    out = []
    for group in groups:
        members = set(group)
        path, seen = [group[0]], {group[0]}
        while True:  # walk inside the group until the path closes
            nxt = next(w for w in graph[path[-1]] if w in members)
            if nxt in seen:
                path = path[path.index(nxt):] + [nxt]
                break
            path.append(nxt)
            seen.add(nxt)
        out.append(" -> ".join(path) + f"  (circle group: {', '.join(group)})")
    return out


def upward(package: Path = PACKAGE) -> list[str]:
    """Rule 2: modules missing from LAYERS, and imports into a higher layer."""
    mods = modules(package)
    layer = {m: i for i, names in enumerate(LAYERS) for m in names}
    out = [f"{m}: in no layer of tests/test_architecture.py's LAYERS" for m in mods if m not in layer]
    for m in mods:
        for imp in internal(mods, m):
            if m in layer and imp.target in layer and layer[imp.target] > layer[m]:
                out.append(f"{m}:{imp.line} imports {imp.target}, a higher layer ({layer[m]} -> {layer[imp.target]})")
    return out


def imports_in_functions(package: Path = PACKAGE) -> list[str]:
    """Rule 3: every import statement inside a function body (not in IMPORT_EXCEPTIONS)."""
    mods = modules(package)
    out = []
    for m in mods:
        for imp in imports(mods, m):
            if imp.function is not None and f"{m}:{imp.function}" not in IMPORT_EXCEPTIONS:
                out.append(f"{m}:{imp.line} imports {imp.target} inside {imp.function}()")
    return list(dict.fromkeys(out))  # one line per statement


def _mutable(value) -> bool:
    if isinstance(value, (ast.List, ast.Dict, ast.Set, ast.ListComp, ast.DictComp, ast.SetComp)):
        return True
    if isinstance(value, ast.Call):
        f = value.func
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
        return name in _MUTABLE_CALLS
    return False


def _module_names(tree: ast.Module) -> dict[str, int]:
    """Module-level names bound to a mutable container -> line."""
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and _mutable(node.value):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    out[t.id] = node.lineno
        elif isinstance(node, ast.AnnAssign) and node.value is not None and _mutable(node.value):
            if isinstance(node.target, ast.Name):
                out[node.target.id] = node.lineno
    return out


def _aliases(mods: dict[str, Path], mod: str, tree: ast.Module) -> dict[str, str]:
    """Local name -> package module, for `import a.b as x` and `from a import b` of a module."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in mods and a.asname:
                    out[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(mod, node, mods[mod].name == "__init__.py")
            for a in node.names:
                if f"{base}.{a.name}" in mods:
                    out[a.asname or a.name] = f"{base}.{a.name}"
    return out


def _mutated(node) -> tuple[ast.expr, int] | None:
    """(the expression mutated, line) when `node` mutates a container in place."""
    if isinstance(node, (ast.Assign, ast.AugAssign, ast.AnnAssign, ast.Delete)):
        targets = node.targets if isinstance(node, (ast.Assign, ast.Delete)) else [node.target]
        for t in targets:
            if isinstance(t, ast.Subscript):
                return t.value, node.lineno
            if isinstance(node, ast.AugAssign) and isinstance(t, (ast.Name, ast.Attribute)):
                return t, node.lineno
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in _MUTATORS:
        return node.func.value, node.lineno
    return None


def mutable_state(package: Path = PACKAGE) -> list[str]:
    """Rule 4: `global` statements, lower-case module-level containers, and mutations of module-level
    containers anywhere in the package (not in STATE_EXCEPTIONS)."""
    mods = modules(package)
    trees = {m: ast.parse(p.read_text(), str(p)) for m, p in mods.items()}
    state = {m: _module_names(t) for m, t in trees.items()}
    out = []
    for m, tree in trees.items():
        for name, line in state[m].items():
            if f"{m}.{name}" in STATE_EXCEPTIONS:
                continue
            if not name.lstrip("_").isupper():
                out.append(f"{m}:{line} binds {name} to a mutable container at module level (a constant is "
                           "UPPER_CASE and never changed)")
        aliases = _aliases(mods, m, tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Global):
                out.append(f"{m}:{node.lineno} declares global {', '.join(node.names)}")
            hit = _mutated(node)
            if hit is None:
                continue
            expr, line = hit
            if isinstance(expr, ast.Name) and expr.id in state[m]:
                owner, name = m, expr.id
            elif isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name) and expr.value.id in aliases \
                    and expr.attr in state[aliases[expr.value.id]]:
                owner, name = aliases[expr.value.id], expr.attr
            else:
                continue
            if f"{owner}.{name}" not in STATE_EXCEPTIONS:
                out.append(f"{m}:{line} changes the module-level {owner}.{name}")
    return out


def _dotted(node: ast.expr) -> list[str] | None:
    """["a", "b", "c"] for the expression a.b.c (names and attributes only), else None."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return [node.id, *reversed(parts)]


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_names(package: Path = PACKAGE) -> list[str]:
    """Rule 5: a module that uses another module's private name (`other._name`, `from other import
    _name`), where a reader of `other` cannot see who depends on it: what one module needs from another
    is public there, with a docstring."""
    mods = modules(package)
    out = []
    for m, path in mods.items():
        tree = ast.parse(path.read_text(), str(path))
        aliases = _aliases(mods, m, tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                base = _resolve(m, node, path.name == "__init__.py")
                if base in mods and base != m:
                    out += [f"{m}:{node.lineno} imports {base}.{a.name}, a private name of another module"
                            for a in node.names if _private(a.name) and f"{base}.{a.name}" not in mods]
            if not isinstance(node, ast.Attribute) or not _private(node.attr):
                continue
            parts = _dotted(node.value)
            if not parts or parts[0] not in aliases:
                continue
            owner = aliases[parts[0]]
            for sub in parts[1:]:  # a.b.c: the module a.b where b is a submodule of a
                if f"{owner}.{sub}" not in mods:
                    owner = None
                    break
                owner = f"{owner}.{sub}"
            if owner is not None and owner != m:
                out.append(f"{m}:{node.lineno} uses {owner}.{node.attr}, a private name of another module")
    return sorted(set(out))


# ---------------------------------------------------------------------------------------------- tests


def test_no_import_circle():
    assert circles() == []


def test_dependencies_point_down_and_every_module_has_a_layer():
    assert upward() == []


def test_no_import_inside_a_function():
    assert imports_in_functions() == []


def test_no_module_level_mutable_state():
    assert mutable_state() == []


def test_no_module_uses_another_modules_private_names():
    assert private_names() == []


def test_docs_architecture_shows_every_module_of_the_package():
    """docs/architecture.md's layout block names every module (a new one is placed in the plan there too)."""
    text = (PACKAGE.parent / "docs" / "architecture.md").read_text()
    block = text.split("```")[1]
    missing = []
    for m, path in modules(PACKAGE).items():
        if m == "mjx_fable":
            continue
        rel = path.relative_to(PACKAGE)
        names = [f"{rel.parent.name}/"] if rel.name == "__init__.py" else [rel.name]
        if not all(n in block for n in names):
            missing.append(m)
    assert missing == []


def test_the_rules_catch_what_they_are_for(tmp_path):
    """Each rule fires on a small package that breaks it (a rule that cannot fail proves nothing)."""
    pkg = tmp_path / "mjx_fable"
    (pkg / "study").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "robot.py").write_text("from mjx_fable import config\nNOTED = []\n")
    (pkg / "config.py").write_text("import mjx_fable.robot\n_seen = {}\n\n"
                                   "def f():\n    from mjx_fable import study\n    global _seen\n")
    (pkg / "rollout.py").write_text("from mjx_fable import robot\n\ndef note(b):\n    robot.NOTED.append(b)\n")
    (pkg / "study" / "__init__.py").write_text("")
    (pkg / "stray.py").write_text("")
    assert circles(pkg) == ["mjx_fable.config -> mjx_fable.robot -> mjx_fable.config  "
                            "(circle group: mjx_fable.config, mjx_fable.robot)"]
    up = upward(pkg)
    assert "mjx_fable.stray: in no layer of tests/test_architecture.py's LAYERS" in up
    assert any(u.startswith("mjx_fable.robot:1 imports mjx_fable.config, a higher layer") for u in up)
    assert imports_in_functions(pkg) == ["mjx_fable.config:5 imports mjx_fable.study inside f()"]
    # The one exception covers exactly its function: cli._main may import its commands late, any other
    # function of cli may not.
    (pkg / "cli.py").write_text("def _main():\n    from mjx_fable import config\n\n"
                                "def other():\n    from mjx_fable import config\n")
    assert "mjx_fable.cli:_main" in IMPORT_EXCEPTIONS
    assert [f for f in imports_in_functions(pkg) if f.startswith("mjx_fable.cli")] == [
        "mjx_fable.cli:5 imports mjx_fable.config inside other()"]
    state = mutable_state(pkg)
    assert "mjx_fable.config:2 binds _seen to a mutable container at module level (a constant is UPPER_CASE " \
           "and never changed)" in state
    assert "mjx_fable.config:6 declares global _seen" in state
    assert "mjx_fable.rollout:4 changes the module-level mjx_fable.robot.NOTED" in state
    # Rule 5: another module's private name, by attribute (through a subpackage too) or by import; a
    # module's own private names, dunders and a private name of a non-module object are fine.
    (pkg / "study" / "stats.py").write_text("def _holm():\n    pass\n\n\ndef holm():\n    return _holm()\n")
    (pkg / "budget.py").write_text("import mjx_fable.study.stats\nfrom mjx_fable import config as cfg, study\n"
                                   "from mjx_fable.robot import _hidden\n\n"
                                   "def f(x):\n    return cfg._seen, study.stats._holm, mjx_fable.study.stats.holm, "
                                   "cfg.__name__, x._private\n")
    assert private_names(pkg) == [
        "mjx_fable.budget:3 imports mjx_fable.robot._hidden, a private name of another module",
        "mjx_fable.budget:6 uses mjx_fable.config._seen, a private name of another module",
        "mjx_fable.budget:6 uses mjx_fable.study.stats._holm, a private name of another module",
    ]


if __name__ == "__main__":
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else PACKAGE
    total = 0
    for rule, check in (("1. import circles", circles), ("2. upward imports / no layer", upward),
                        ("3. imports inside functions", imports_in_functions),
                        ("4. module-level mutable state", mutable_state),
                        ("5. another module's private names", private_names)):
        found = check(root)
        total += len(found)
        print(f"{rule}: {len(found)}")
        for line in found:
            print(f"    {line}")
    sys.exit(1 if total else 0)
