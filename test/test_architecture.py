"""Architecture checks: module docstrings, layering (nothing imports upward), no import cycles."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ('ssarm_force_estimator', 'ssarm_sim', 'ssarm_impedance', 'ssarm_graph')
# Package-level layering: a package imports only the packages below it.
PACKAGE_DEPENDS = {
    'ssarm_force_estimator': set(),
    'ssarm_sim': {'ssarm_force_estimator'},
    'ssarm_impedance': {'ssarm_force_estimator'},
    'ssarm_graph': {'ssarm_force_estimator', 'ssarm_sim', 'ssarm_impedance'},
}
LAYERS = ('model', 'core', 'node', 'tool')
ROS_FREE = ('model', 'core')


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def layer(name: str) -> str:
    parts = name.split('.')
    if parts[0] == 'ssarm_graph' or 'tools' in parts:
        return 'tool'
    if parts[-1].startswith('node') or parts[-1].endswith('_node') or 'nodes' in parts:
        return 'node'
    if name == 'ssarm_force_estimator.resources' or 'model' in parts:
        return 'model'
    return 'core'


PACKAGE_INITS: set[str] = set()


def modules() -> dict[str, ast.Module]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob('*.py')):
            found[module_name(path)] = ast.parse(path.read_text(), filename=str(path))
            if path.name == '__init__.py':
                PACKAGE_INITS.add(module_name(path))
    return found


def imports(tree: ast.Module, name: str) -> set[str]:
    """Return the absolute names a module imports (relative imports resolved)."""
    out = set()
    package = name.split('.')
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                keep = len(package) - node.level + (1 if name in PACKAGE_INITS else 0)
                base = package[:keep]
                prefix = '.'.join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ''
            out.add(prefix)
            out.update(f'{prefix}.{alias.name}' for alias in node.names)
    return out


def internal(target: str, known: dict[str, ast.Module]) -> str | None:
    """Return the project module an import name refers to, if any."""
    while target:
        if target in known:
            return target
        target = target.rpartition('.')[0]
    return None


def test_every_module_opens_with_a_docstring() -> None:
    missing = [name for name, tree in modules().items() if not ast.get_docstring(tree)]
    assert missing == []


def test_nothing_imports_upward_and_the_core_is_ros_free() -> None:
    known = modules()
    violations = []
    for name, tree in known.items():
        mine = LAYERS.index(layer(name))
        for target in imports(tree, name):
            if layer(name) in ROS_FREE and target.split('.')[0] == 'rclpy':
                violations.append(f'{name} ({layer(name)}) imports rclpy')
            other = internal(target, known)
            if other and LAYERS.index(layer(other)) > mine:
                violations.append(f'{name} ({layer(name)}) imports {other} ({layer(other)})')
    assert sorted(set(violations)) == []


def test_packages_import_only_downward() -> None:
    known = modules()
    violations = []
    for name, tree in known.items():
        package = name.split('.')[0]
        for target in imports(tree, name):
            other = internal(target, known)
            if other is None:
                continue
            root = other.split('.')[0]
            if root != package and root not in PACKAGE_DEPENDS[package]:
                violations.append(f'{name} ({package}) imports {other} ({root})')
    assert sorted(set(violations)) == []


def test_model_does_not_depend_on_simulators() -> None:
    for name, tree in modules().items():
        if layer(name) == 'model':
            roots = {t.split('.')[0] for t in imports(tree, name)}
            assert not roots & {'pybullet', 'rclpy', 'ssarm_sim', 'ssarm_impedance'}, name


def test_no_import_cycles() -> None:
    known = modules()
    graph = {name: {internal(t, known) for t in imports(tree, name)} - {None, name}
             for name, tree in known.items()}
    # A package's __init__ re-exporting its submodules is not a cycle of concern.
    for name in graph:
        graph[name] = {t for t in graph[name] if not name.startswith(f'{t}.')}
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(' -> '.join([*stack[stack.index(nxt):], nxt]))
            elif nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert cycles == []
