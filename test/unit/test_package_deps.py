"""Every import of a package's Python code is declared in its package.xml (rosdep keys).

`rosdep install --from-paths src` installs only what package.xml names, so an import that
is not declared works here (pip wheels) and fails on an apt Jazzy robot. The imports are
read with ast (top-level and lazy imports alike); the standard library and the package
itself are skipped; a third-party module maps to its rosdep key through IMPORT_TO_ROSDEP,
anything else must be a ROS package of the same name (rclpy, std_msgs, launch_ros, ...).
"""

from __future__ import annotations

import ast
import pathlib
import sys
import xml.etree.ElementTree as ET

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
SRC = ROOT / 'src'
PYTHON_PACKAGES = ['str_driver', 'str_dl_estimator', 'str_fault_monitor']

# import name -> rosdep key. Checked against ros/rosdistro rosdep/python.yaml (commit
# 8468e88, 2026-08-22): python3-numpy, python3-yaml, python3-serial, python3-matplotlib and
# python3-pytest* are apt keys; python3-rosbags-pip, python3-pyfirmata2-pip and
# mcap-ros2-support are pip keys. There is no key for `mcap` itself: the mcap-ros2-support
# key installs the mcap-ros2-support wheel, which requires mcap; mcap requires zstandard
# and lz4 (its chunk decompressors, which bagio's chunk check uses too).
IMPORT_TO_ROSDEP = {
    'numpy': 'python3-numpy',
    'yaml': 'python3-yaml',
    'serial': 'python3-serial',
    'matplotlib': 'python3-matplotlib',
    'rosbags': 'python3-rosbags-pip',
    'pyfirmata2': 'python3-pyfirmata2-pip',
    'mcap': 'mcap-ros2-support',
    'mcap_ros2': 'mcap-ros2-support',
    'zstandard': 'mcap-ros2-support',
    'lz4': 'mcap-ros2-support',
    'pytest': 'python3-pytest',
}
# Imported, but with no rosdep key at all: installed with pip (docs/install.md says how), and
# only by an optional executable. foxglove = foxglove-sdk (live_view); on apt robots
# ros-jazzy-foxglove-bridge serves the same topics to the same layout instead.
PIP_ONLY = {'foxglove': 'foxglove-sdk'}
RUN_TAGS = ('depend', 'exec_depend', 'build_export_depend')


def declared(pkg: str, tags=RUN_TAGS) -> set[str]:
    root = ET.parse(SRC / pkg / 'package.xml').getroot()
    return {e.text.strip() for t in tags for e in root.iter(t) if e.text}


def imported_modules(paths, root=ROOT) -> dict[str, list[str]]:
    """{top-level module: ['file:line', ...]} of the absolute imports in these files."""
    out: dict[str, list[str]] = {}
    for f in paths:
        tree = ast.parse(f.read_text(), filename=str(f))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                out.setdefault(n.split('.')[0], []).append(
                    f'{f.relative_to(root)}:{node.lineno}')
    return out


def code_files(pkg: str):
    base = SRC / pkg
    files = sorted((base / pkg).rglob('*.py')) + sorted((base / 'launch').glob('*.py'))
    assert files, f'no Python files under {base}'
    return files


def required_keys(pkg: str, files=None, root=ROOT) -> dict[str, list[str]]:
    """{rosdep key: where it is imported} for the package's own code (not setup.py)."""
    keys: dict[str, list[str]] = {}
    for mod, where in imported_modules(files or code_files(pkg), root).items():
        if mod in sys.stdlib_module_names or mod == '__future__' or mod == pkg \
                or mod in PIP_ONLY:
            continue
        keys.setdefault(IMPORT_TO_ROSDEP.get(mod, mod), []).extend(where)
    return keys


@pytest.mark.parametrize('pkg', PYTHON_PACKAGES)
def test_every_import_is_declared_in_package_xml(pkg):
    have = declared(pkg)
    missing = {k: w for k, w in required_keys(pkg).items() if k not in have}
    assert not missing, '; '.join(
        f'src/{pkg}/package.xml: add <exec_depend>{k}</exec_depend> (imported at {w[0]}; '
        'a third-party module needs its rosdep key in IMPORT_TO_ROSDEP of this test)'
        for k, w in sorted(missing.items()))


def test_known_third_party_imports_are_mapped():
    """The scan sees the imports the issue names (bagio's mcap, rosbags, pyfirmata2)."""
    keys = required_keys('str_driver')
    for key in ('mcap-ros2-support', 'python3-rosbags-pip', 'python3-pyfirmata2-pip',
                'python3-numpy', 'rclpy', 'str_msgs'):
        assert key in keys, sorted(keys)
    assert 'mcap' not in keys and 'rosbags' not in keys   # mapped, not taken as ROS names


def test_workspace_dependencies_exist_and_licenses_are_apache():
    packages = {p.parent.name for p in SRC.glob('*/package.xml')}
    for pkg in packages:
        root = ET.parse(SRC / pkg / 'package.xml').getroot()
        assert root.findtext('name') == pkg
        assert [e.text for e in root.iter('license')] == ['Apache-2.0'], pkg
        for dep in declared(pkg):
            if dep.startswith('str_'):
                assert dep in packages, f'src/{pkg}/package.xml: {dep} is not in src/'
    assert 'Apache License' in (ROOT / 'LICENSE').read_text()[:200]
    assert 'Version 2.0, January 2004' in (ROOT / 'LICENSE').read_text()[:200]


def test_scan_catches_an_undeclared_import(tmp_path):
    """The check can fail: lazy and aliased imports are found and mapped to rosdep keys."""
    f = tmp_path / 'x.py'
    f.write_text('import os\nimport numpy as np\nfrom std_srvs.srv import Trigger\n\n\n'
                 'def g():\n    from mcap.reader import make_reader\n')
    keys = required_keys('str_x', files=[f], root=tmp_path)
    assert keys == {'python3-numpy': ['x.py:2'], 'std_srvs': ['x.py:3'],
                    'mcap-ros2-support': ['x.py:7']}
    assert not {'python3-numpy', 'std_srvs', 'mcap-ros2-support'} <= declared('str_driver')


def test_pip_only_modules_are_documented():
    """A module without a rosdep key must be named, with its pip package, in docs/install.md."""
    text = (ROOT / 'docs' / 'install.md').read_text()
    for mod, pip_name in PIP_ONLY.items():
        assert pip_name in text, f'docs/install.md must say how to install {pip_name} ({mod})'
