"""The package rules of ../shared/design/ARCHITECTURE.md ("Packages and what each may import"),
checked on the source with ``ast`` (nothing is imported):

| package       | imports                                                    |
|---------------|------------------------------------------------------------|
| `sitl/`       | numpy, scipy; nothing of ours but shared types             |
| `estimators/` | numpy, scipy; never `sitl` or `protocol`                   |
| `protocol/`   | pymavlink, pyserial; never `sitl` or `estimators`          |
| the wiring    | the only code that sees two packages                       |

and "Physics and filters do no I/O and read no clock: time and randomness are passed in".

The shared types are ``quadsitl.frames`` (the conventions, "one place in code") and
``quadsitl.samples`` (the sample types sitl produces, protocol converts and estimators consume);
the rest of ``quadsitl`` is the wiring. Every import counts, also one inside a function: a lazy
import is still a dependency. Relative imports are resolved; ``from pkg import name`` counts as
an import of ``pkg.name`` when that is a module of ours.
"""

from __future__ import annotations

import ast
import sys
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OUR_PACKAGES = ("sitl", "estimators", "protocol", "quadsitl")
SHARED_TYPES = frozenset({"quadsitl.frames", "quadsitl.samples"})
# importing quadsitl.frames runs quadsitl/__init__.py first: it belongs to the shared layer too
SHARED_LAYER = SHARED_TYPES | {"quadsitl"}
PYPI_MODULE = {"pyserial": "serial"}  # distribution name in the table -> import name


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@lru_cache(maxsize=None)
def modules() -> dict:
    """{module name: path} of every module of ours."""
    out = {}
    for pkg in OUR_PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


def _is_package(name: str) -> bool:
    return modules()[name].name == "__init__.py"


@lru_cache(maxsize=None)
def imports_of(name: str) -> tuple:
    """Every module name ``name`` imports (ours resolved to modules, others as written), with
    the line: ``((imported, lineno), ...)``."""
    tree = ast.parse(modules()[name].read_text(), filename=str(modules()[name]))
    package = name if _is_package(name) else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            if target == "__future__":
                continue
            found.append((target, node.lineno))
            for a in node.names:  # from pkg import submodule
                if f"{target}.{a.name}" in modules():
                    found.append((f"{target}.{a.name}", node.lineno))
    return tuple(found)


def _top(name: str) -> str:
    return name.split(".")[0]


def _ours(name: str) -> bool:
    return _top(name) in OUR_PACKAGES


def _third_party(name: str) -> bool:
    return not _ours(name) and _top(name) not in sys.stdlib_module_names


def _owning_module(name: str) -> str:
    """The module of ours that ``import name`` executes last (``a.b.c`` with ``c`` a function: a.b)."""
    while name not in modules():
        name = name.rpartition(".")[0]
    return name


def _executed(name: str) -> set:
    """Modules of ours that importing ``name`` runs: its parent packages' __init__ and itself."""
    parts = _owning_module(name).split(".")
    return {".".join(parts[: i + 1]) for i in range(len(parts))}


@lru_cache(maxsize=None)
def closure(name: str) -> frozenset:
    """Every module of ours that importing ``name`` can run, transitively."""
    seen, todo = set(), [name]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        for imp, _ in imports_of(m):
            if _ours(imp):
                todo += sorted(_executed(imp) - seen)
    return frozenset(seen - {name})


def in_package(pkg: str) -> list:
    return [m for m in modules() if _top(m) == pkg]


def _offences(pkg: str, bad) -> list:
    """``module:line imports X`` for every direct import of ``pkg``'s modules that ``bad`` flags."""
    return [f"{m}:{line} imports {imp}" for m in in_package(pkg) for imp, line in imports_of(m) if bad(imp)]


def _none(found):
    assert not found, "\n".join(["against ARCHITECTURE.md:"] + [str(f) for f in found])


def test_every_package_is_found_and_parsed():
    # the rules below are vacuous if the walk finds nothing: each package has its modules
    for pkg in ("sitl", "estimators", "protocol"):
        assert len(in_package(pkg)) >= 5, pkg
    assert SHARED_TYPES <= set(modules())


@pytest.mark.parametrize("pkg, never", [("estimators", ("sitl", "protocol")),
                                        ("protocol", ("sitl", "estimators")),
                                        ("sitl", ("estimators", "protocol"))], ids=["estimators", "protocol", "sitl"])
def test_package_never_imports_the_other_two(pkg, never):
    # directly ...
    _none(_offences(pkg, lambda imp: _top(imp) in never))
    # ... or through anything it imports (a wiring module would bring sitl and protocol along)
    leaks = {m: sorted(x for x in closure(m) if _top(x) in never) for m in in_package(pkg)}
    _none([f"{m} reaches {v}" for m, v in leaks.items() if v])


@pytest.mark.parametrize("pkg", ["sitl", "estimators", "protocol"])
def test_of_quadsitl_only_the_shared_types(pkg):
    # sitl: "nothing of ours but shared types". estimators and protocol: the rest of quadsitl is
    # the wiring, "the only code that sees two packages"; importing it would make them see those
    # packages too (and they must never see sitl / each other).
    _none(_offences(pkg, lambda imp: _top(imp) == "quadsitl" and _owning_module(imp) not in SHARED_LAYER))


def test_shared_types_import_nothing_of_ours():
    # the shared layer is a leaf, or "nothing of ours but shared types" would not hold
    # transitively (quadsitl/__init__.py runs on every import of quadsitl.frames)
    _none([f"{m}:{line} imports {imp}" for m in sorted(SHARED_LAYER) for imp, line in imports_of(m)
           if _ours(imp) and _owning_module(imp) not in SHARED_LAYER])


def test_only_the_wiring_sees_two_packages():
    # any module whose transitive imports reach two of sitl / estimators / protocol is wiring
    # (quadsitl outside the shared layer)
    found = []
    for m in modules():
        seen = {_top(x) for x in closure(m) | {m}} & {"sitl", "estimators", "protocol"}
        if len(seen) >= 2 and (_top(m) != "quadsitl" or m in SHARED_LAYER):
            found.append(f"{m} sees {sorted(seen)}")
    _none(found)


# protocol's row names its wire libraries; numpy comes with the shared types it converts to and
# from (quadsitl.samples holds numpy arrays, the units layer scales them), so it is allowed there
# as the shared layer's own dependency (a reading of the table, noted in docs/protocol.md)
@pytest.mark.parametrize("pkg, allowed", [("sitl", ("numpy", "scipy")),
                                          ("estimators", ("numpy", "scipy")),
                                          ("protocol", ("pymavlink", "pyserial", "numpy"))],
                         ids=["sitl", "estimators", "protocol"])
def test_third_party_imports_are_the_ones_the_table_lists(pkg, allowed):
    names = {PYPI_MODULE.get(a, a) for a in allowed}
    _none(_offences(pkg, lambda imp: _third_party(imp) and _top(imp) not in names))


# "Physics and filters do no I/O and read no clock: time and randomness are passed in"
CLOCK = ("time", "datetime", "calendar", "sched")
IO_OR_ENTROPY = CLOCK + ("os", "io", "pathlib", "shutil", "tempfile", "socket", "select", "selectors",
                         "asyncio", "subprocess", "threading", "multiprocessing", "logging", "random",
                         "secrets", "uuid")


def test_filters_do_no_io_read_no_clock_and_draw_no_randomness():
    found = _offences("estimators", lambda imp: _top(imp) in IO_OR_ENTROPY)
    for m in in_package("estimators"):
        for node in ast.walk(ast.parse(modules()[m].read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("open", "print",
                                                                                                    "input"):
                found.append(f"{m}:{node.lineno} calls {node.func.id}()")
            if isinstance(node, ast.Attribute) and node.attr == "random":  # np.random.*: draw their own
                found.append(f"{m}:{node.lineno} uses {ast.unparse(node)}")
    _none(found)


def test_the_simulator_reads_no_wall_clock():
    # sitl holds "the deterministic clock": time is a frame count, never the machine's clock
    # (scenario files are sitl's one I/O, so only the clock is checked here)
    _none(_offences("sitl", lambda imp: _top(imp) in CLOCK))


def test_the_command_line_is_whole_whatever_was_imported_first():
    # a program (or a test module) that imports a command module before quadsitl.cli imports
    # the cli from inside it, while that command is not defined yet: the group used to miss
    # `fly` and `estimate` for the rest of the process ("No such command 'fly'")
    import subprocess
    import sys

    code = ("import quadsitl.commands.fly\n"
            "from click.testing import CliRunner\n"
            "from quadsitl.cli import main\n"
            "r = CliRunner().invoke(main, ['--help'])\n"
            "print(sorted(main.list_commands(None)))\n"
            "print(CliRunner().invoke(main, ['fly', '--duration', 'nan']).output)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    names = eval(res.stdout.splitlines()[0])  # noqa: S307 - our own printed list
    assert {"fly", "estimate", "sim", "replay", "report", "compass-cal"} <= set(names)
    assert "is not a finite number" in res.stdout
