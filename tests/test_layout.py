"""The dependency rules of the README's Layout section, checked on every import in the code base
(function-local ones included), and no import cycle among modules."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "controller_rt", "plant_fmu")
SUBSYSTEMS = ("can", "telemetry", "rt", "experiments", "ci")

# group -> the groups it may import (besides itself)
ALLOWED = {
    "foundation": set(),
    "hil.rt": {"foundation"},
    "hil.can": {"foundation"},
    "hil.telemetry": {"foundation", "hil.rt"},
    "hil.ci": {"foundation", "hil.can"},
    "controller_rt": {"foundation", "hil.can", "hil.rt", "hil.telemetry"},
    "plant_fmu": {"foundation", "hil.can", "hil.rt", "hil.telemetry"},
    "hil.experiments": {"foundation", "hil.can", "hil.rt", "hil.telemetry", "controller_rt", "plant_fmu"},
    "hil.cli": {"foundation", "hil.can", "hil.rt", "hil.telemetry", "hil.ci", "hil.experiments",
                "controller_rt", "plant_fmu"},
}


def group(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] in ("controller_rt", "plant_fmu"):
        return parts[0]
    if parts[0] != "hil":
        return None  # the standard library and third-party packages
    if len(parts) > 1 and parts[1] in SUBSYSTEMS:
        return f"hil.{parts[1]}"
    if len(parts) > 1 and parts[1] in ("cli", "cli_reference"):  # the command line and its reference
        return "hil.cli"
    return "foundation"  # hil.config, hil.errors, hil.record, ... (and the package hil itself)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path):
    """(imported module, line, at module level) for every import statement in the file."""
    me = module_name(path)
    tree = ast.parse(path.read_text(), str(path))
    top = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno, id(node) in top
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = me.split(".")
                if path.name != "__init__.py":
                    base = base[:-1]
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            yield mod, node.lineno, id(node) in top
            for a in node.names:  # `from hil.can import bus` imports the module hil.can.bus
                if (ROOT / Path(*f"{mod}.{a.name}".split("."))).with_suffix(".py").exists():
                    yield f"{mod}.{a.name}", node.lineno, id(node) in top


def source_files():
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def violations(edges) -> list[str]:
    """Every (importer, imported, where) that breaks ALLOWED, or imports one role from the other."""
    bad = []
    for importer, imported, where in edges:
        a, b = group(importer), group(imported)
        if b is None or a == b:
            continue
        if b not in ALLOWED[a]:
            bad.append(f"{where}: {importer} ({a}) imports {imported} ({b})")
    return bad


def all_edges():
    for path in source_files():
        me = module_name(path)
        for mod, line, _ in imports(path):
            yield me, mod, f"{path.relative_to(ROOT)}:{line}"


def test_every_import_follows_the_layout_rules():
    bad = violations(all_edges())
    assert not bad, "\n".join(bad)


def test_a_broken_import_is_caught():
    """The rule check itself: edges that break each kind of rule are reported."""
    broken = [("hil.config", "hil.can.bus", "x"),                # a foundation importing a subsystem
              ("plant_fmu.plant", "hil.experiments.reference", "x"),  # a role importing an experiment
              ("controller_rt.core", "plant_fmu.fmu", "x"),          # one role importing the other
              ("hil.telemetry.logger", "controller_rt.core", "x"),   # a subsystem importing a role
              ("hil.can.bus", "hil.cli", "x")]
    assert len(violations(broken)) == len(broken)
    assert violations([("hil.experiments.run", "plant_fmu.fmu", "x"), ("hil.can.bus", "hil.config", "x")]) == []


def test_no_import_cycle_at_module_level():
    graph: dict[str, set[str]] = {}
    known = {module_name(p) for p in source_files()}
    for path in source_files():
        me = module_name(path)
        graph[me] = {m for m, _, top in imports(path) if top and m in known and m != me}
    seen, stack, cycles = set(), [], []

    def visit(m):
        if m in stack:
            cycles.append([*stack[stack.index(m):], m])
            return
        if m in seen:
            return
        seen.add(m)
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            visit(n)
        stack.pop()

    for m in sorted(graph):
        visit(m)
    # a package's __init__ importing its own modules is not a cycle of the layout
    cycles = [c for c in cycles if not all(x.startswith(c[0] + ".") or x == c[0] for x in c)]
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_every_c_source_and_header_is_in_the_installed_packages():
    """A non-editable install (the Dockerfile's `pip install .`) ships the C the roles build on
    first use: each .c and .h of the packages matches a package-data glob of pyproject.toml,
    else the loops silently fall back to the Python cycle there."""
    import fnmatch
    import tomllib

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    missing = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.[ch]")):
            rel = path.relative_to(ROOT / package).as_posix()
            if not any(fnmatch.fnmatch(rel, glob) for glob in data.get(package, [])):
                missing.append(f"{package}/{rel}")
    assert not missing, f"not in [tool.setuptools.package-data]: {missing}"
