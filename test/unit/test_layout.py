"""The layout of str_fault_monitor says its architecture, and the imports keep to it.

Read with ast from the source tree (top-level and lazy imports alike):

* a command-line module (``str_fault_monitor.cli.<command>``) is imported by nothing: its
  only way in is its ``main`` (setup.py console_scripts; tests call ``main``).  The CLIs'
  shared argument plumbing, ``cli.common``, is imported only by programs: the other cli
  modules and scripts/ (bench/ and every library module or node use library modules);
* tests use a command-line module through its ``main`` only (in-process runs of the
  program), so no test holds a CLI to being a library either;
* imports go downwards only: core/ imports nothing of offline/, cli/ or nodes/; offline/
  nothing of cli/ or nodes/; cli/ and nodes/ not each other;
* no module reads another object's underscore attribute: ``x._name`` is read only when x
  is ``self`` / ``cls``, when ``_name`` is a dunder, or when ``_name`` is private to the
  same module (a module-level name of it, or an attribute its own classes set), so what
  a leading underscore hides stays inside the module that owns it.

The checker is tested on small bad examples first, so it is known to catch each breach.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
PKG = 'str_fault_monitor'
PKG_DIR = ROOT / 'src' / PKG / PKG
LAYERS = {'core': 0, 'offline': 1, 'cli': 2, 'nodes': 2}
CLI_PLUMBING = f'{PKG}.cli.common'
# Underscore names that are public API (namedtuple's methods, os._exit).
PUBLIC_UNDERSCORE = {'_replace', '_asdict', '_fields', '_make', '_field_defaults', '_exit'}
ROLES = tuple(LAYERS)
# Modules that still read another object's private state; each entry is a breach to
# remove, and test_known_offenders_still_offend fails once it is gone, so the list shrinks.
KNOWN_PRIVATE_READERS: set = set()


def module_name(path: pathlib.Path) -> str:
    """Dotted name of a file under src/<pkg>/ ('str_fault_monitor.cli.isolate'), or the
    path relative to the repository for files outside a package (bench/, scripts/)."""
    rel = path.resolve().relative_to(ROOT)
    parts = rel.parts
    if parts[0] == 'src' and len(parts) >= 3 and parts[1] == parts[2]:
        mod = list(parts[2:])
        mod[-1] = mod[-1][:-3]
        if mod[-1] == '__init__':
            mod.pop()
        return '.'.join(mod)
    return rel.as_posix()


def imports(tree: ast.AST, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every import; ``from a import b`` gives a.b too, so
    importing a sub-module by ``from`` is seen."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split('.')
                base = base if is_package else base[:-1]
                base = base[:len(base) - (node.level - 1)]
                mod = '.'.join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ''
            out.append((node.lineno, mod))
            out += [(node.lineno, f'{mod}.{a.name}') for a in node.names if a.name != '*']
    return out


def role(module: str) -> str | None:
    parts = module.split('.')
    return parts[1] if len(parts) > 1 and parts[0] == PKG and parts[1] in LAYERS else None


def import_violations(module: str, tree: ast.AST, is_package: bool = False) -> list[str]:
    """Breaches of the cli rule and of the downward direction by one module."""
    bad = []
    mine = role(module)
    for line, name in imports(tree, module, is_package):
        if name == module or not name.startswith(f'{PKG}.'):
            continue
        other = role(name)
        if other == 'cli' and name != f'{PKG}.cli':
            plumbing = name == CLI_PLUMBING or name.startswith(CLI_PLUMBING + '.')
            program = mine == 'cli' or module.startswith('scripts/')
            if not (plumbing and program):
                bad.append(f'{module}:{line} imports {name} (a command-line module)')
                continue
        if mine is None or other is None:
            continue
        if LAYERS[other] > LAYERS[mine] or (LAYERS[other] == LAYERS[mine] and other != mine):
            bad.append(f'{module}:{line} ({mine}/) imports {name} ({other}/)')
    return bad


def _module_private(tree: ast.AST) -> set[str]:
    """Underscore names the module owns: its top-level names and the attributes its own
    code assigns on self / cls (or declares as class fields)."""
    own = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            own.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            own.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store) \
                and isinstance(node.value, ast.Name) and node.value.id in ('self', 'cls'):
            own.add(node.attr)
        elif isinstance(node, ast.alias):
            own.add(node.asname or node.name.split('.')[0])
    return {n for n in own if n.startswith('_')}


def _by_name(node: ast.AST):
    """(object, attribute name) of a read by a constant name: ``getattr(x, '_a')``,
    ``hasattr(x, '_a')``, ``x.__dict__['_a']``, ``x.__dict__.get('_a')`` / ``.pop``."""
    def const(n):
        return n.value if isinstance(n, ast.Constant) and isinstance(n.value, str) else None
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
            and node.func.id in ('getattr', 'hasattr') and len(node.args) >= 2:
        return node.args[0], const(node.args[1])
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
            and node.func.attr in ('get', 'pop') and node.args \
            and isinstance(node.func.value, ast.Attribute) \
            and node.func.value.attr == '__dict__':
        return node.func.value.value, const(node.args[0])
    if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Attribute) \
            and node.value.attr == '__dict__':
        return node.value.value, const(node.slice)
    if isinstance(node, ast.Attribute):
        return node.value, node.attr
    return None, None


def private_reads(module: str, tree: ast.AST) -> list[str]:
    """Reads of another object's underscore attribute, ``x._name`` or by its name."""
    own = _module_private(tree)
    bad = []
    for node in ast.walk(tree):
        obj, a = _by_name(node)
        if not a or not a.startswith('_'):
            continue
        if (a.startswith('__') and a.endswith('__')) or a in PUBLIC_UNDERSCORE or a in own:
            continue
        if isinstance(obj, ast.Name) and obj.id in ('self', 'cls'):
            continue
        bad.append(f'{module}:{node.lineno} reads .{a} of {ast.unparse(obj)}')
    return bad


def sources():
    """(module name, tree, is package) of every Python file of src/, bench/ and scripts/."""
    files = sorted((ROOT / 'src').rglob('*.py')) + sorted((ROOT / 'bench').glob('*.py')) \
        + sorted((ROOT / 'scripts').glob('*.py'))
    for f in files:
        if any(p in ('build', 'install', 'test') for p in f.relative_to(ROOT).parts[1:-1]):
            continue
        yield module_name(f), ast.parse(f.read_text(), filename=str(f)), f.name == '__init__.py'


# ------------------------------------------------------------------ the checker itself
def _check(module: str, text: str) -> list[str]:
    tree = ast.parse(text)
    return import_violations(module, tree) + private_reads(module, tree)


@pytest.mark.parametrize('module, text, expect', [
    # a node using a CLI as a library, relative and absolute
    (f'{PKG}.nodes.isolator_node', 'from ..cli.isolate import whitener', 'command-line'),
    (f'{PKG}.nodes.isolator_node', f'from {PKG}.cli import isolate', 'command-line'),
    # one CLI importing another, even lazily inside a function
    (f'{PKG}.cli.evaluate', 'def f():\n    from .isolate import bank_report', 'command-line'),
    # bench using a CLI's helpers, or even the CLI plumbing
    ('bench/bench_isolate.py', f'from {PKG}.cli.isolate import isolate_run', 'command-line'),
    ('bench/bench_x.py', f'from {PKG}.cli.common import exit_status', 'command-line'),
    # a library module using the CLI plumbing
    (f'{PKG}.offline.runs', 'from ..cli.common import CliParser', 'command-line'),
    # upward imports
    (f'{PKG}.core.detector', 'from ..offline.runs import BagRun', '(core/) imports'),
    (f'{PKG}.core.detector', f'import {PKG}.nodes.monitor_node', '(core/) imports'),
    (f'{PKG}.offline.runs', 'from ..nodes import bringup', '(offline/) imports'),
    (f'{PKG}.cli.report', 'from ..nodes.console import Console', '(cli/) imports'),
    # reading another object's private state
    (f'{PKG}.core.fastdetect', 'def f(det):\n    return det._pipes', 'reads ._pipes of det'),
    (f'{PKG}.offline.x', 'import m\nm._helper()', 'reads ._helper of m'),
    (f'{PKG}.offline.x', 'def f(w):\n    w.__dict__.pop("_cache", None)', 'reads ._cache of w'),
    (f'{PKG}.offline.x', 'def f(w):\n    return getattr(w, "_cache")', 'reads ._cache of w'),
    (f'{PKG}.nodes.x', 'def f(w):\n    return w.__dict__["_cache"]', 'reads ._cache of w'),
])
def test_checker_catches(module, text, expect):
    found = _check(module, text)
    assert any(expect in v for v in found), found


@pytest.mark.parametrize('module, text', [
    (f'{PKG}.cli.evaluate', 'from .common import CliParser\nfrom ..offline import parallel'),
    ('scripts/fd_bounds.py', f'from {PKG}.cli.common import CliParser'),
    (f'{PKG}.nodes.isolator_node', 'from ..core.isolation import healthy_whitening'),
    (f'{PKG}.offline.evaluation', 'from ..core.detector import DETECTED\nfrom .runs import BagRun'),
    (f'{PKG}.core.x', 'class A:\n    def f(self, o):\n        self._n = 1\n        return o._n'),
    (f'{PKG}.core.x', '_CTX = {}\ndef f(m):\n    return m._CTX, m.__dict__, p._replace(a=1)'),
])
def test_checker_allows(module, text):
    assert _check(module, text) == []


# ------------------------------------------------------------------ the tree
def test_imports_follow_the_layout():
    bad = [v for mod, tree, pkg in sources() for v in import_violations(mod, tree, pkg)]
    assert not bad, '\n'.join(bad)


def test_cli_modules_are_entry_points():
    """Every cli module but the plumbing has a main, and setup.py points at it."""
    setup = (ROOT / 'src' / PKG / 'setup.py').read_text()
    for f in sorted((PKG_DIR / 'cli').glob('*.py')):
        if f.stem in ('__init__', 'common'):
            continue
        tree = ast.parse(f.read_text())
        assert any(isinstance(n, ast.FunctionDef) and n.name == 'main' for n in tree.body), f
        assert f'{PKG}.cli.{f.stem}:main' in setup, f'{f.stem}: no console_scripts entry'


def cli_uses_in_tests(module: str, tree: ast.AST) -> list[str]:
    """Uses of a command-line module by a test other than its ``main``."""
    bad, aliases = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == f'{PKG}.cli':
            aliases |= {a.asname or a.name for a in node.names if a.name != 'common'}
        elif isinstance(node, ast.ImportFrom) and (node.module or '').startswith(f'{PKG}.cli.') \
                and node.module != CLI_PLUMBING:
            bad += [f'{module}:{node.lineno} imports {a.name} from {node.module}'
                    for a in node.names if a.name != 'main']
        elif isinstance(node, ast.Import):
            bad += [f'{module}:{node.lineno} imports {a.name} (use it as `from {PKG}.cli '
                    f'import <command>` and call main)' for a in node.names
                    if a.name.startswith(f'{PKG}.cli.') and a.name != CLI_PLUMBING]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and node.value.id in aliases and node.attr != 'main':
            bad.append(f'{module}:{node.lineno} uses {node.value.id}.{node.attr}')
    return bad


@pytest.mark.parametrize('text', [
    f'from {PKG}.cli import isolate\nisolate.leave_one_out(1)',
    f'from {PKG}.cli.isolate import bank_residuals',
    f'import {PKG}.cli.isolate',
])
def test_test_checker_catches(text):
    assert cli_uses_in_tests('test/unit/test_x.py', ast.parse(text))


def test_tests_use_a_cli_through_main_only():
    files = sorted((ROOT / 'test').rglob('*.py'))
    assert cli_uses_in_tests('x', ast.parse(f'from {PKG}.cli import report as r\nr.main([])')) == []
    bad = [v for f in files for v in cli_uses_in_tests(str(f.relative_to(ROOT)),
                                                          ast.parse(f.read_text()))]
    assert not bad, '\n'.join(bad)


@pytest.mark.parametrize('sub', ROLES)
def test_no_reads_of_private_attributes(sub):
    bad = [v for mod, tree, _ in sources() if mod.startswith(f'{PKG}.{sub}.')
           and mod not in KNOWN_PRIVATE_READERS for v in private_reads(mod, tree)]
    assert not bad, '\n'.join(bad)


def test_known_offenders_still_offend():
    """An entry of KNOWN_PRIVATE_READERS that is clean (or gone) is removed from it."""
    trees = {mod: tree for mod, tree, _ in sources()}
    stale = [m for m in KNOWN_PRIVATE_READERS if m not in trees or not private_reads(m, trees[m])]
    assert not stale, f'clean now, drop from KNOWN_PRIVATE_READERS: {stale}'
