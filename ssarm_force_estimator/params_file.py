"""ROS 2 parameter files: the flat-or-nested `ros__parameters` of one node (or `/**`) as a dict."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml


def read_node_params(path: str | Path, node_name: str) -> dict[str, Any]:
    """Return the `ros__parameters` for `node_name` of a params file (`/**` first, then the node).

    The same files load with `--ros-args --params-file FILE`; a file without a section for the
    node, or one that is not a ROS 2 params file, raises ValueError with the reason.
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding='utf-8')) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f'cannot read params file {path}: {exc}') from exc
    if not isinstance(data, dict):
        raise ValueError(f'{path}: not a ROS 2 params file (top level is not a mapping)')
    merged: dict[str, Any] = {}
    found = False
    for key in ('/**', '**', node_name, '/' + node_name):
        section = data.get(key)
        if section is None:
            continue
        if not isinstance(section, dict) or not isinstance(section.get('ros__parameters'), dict):
            raise ValueError(f'{path}: {key!r} has no ros__parameters mapping')
        merged.update(section['ros__parameters'])
        found = True
    if not found:
        raise ValueError(f'{path}: no "{node_name}:" or "/**:" section with ros__parameters')
    return merged


def params_files(argv: list[str]) -> list[str]:
    """Return the `--params-file FILE` paths of the `--ros-args` sections of argv, in order."""
    files, ros = [], False
    for k, arg in enumerate(argv):
        if arg == '--ros-args':
            ros = True
        elif arg == '--':
            ros = False
        elif ros and arg == '--params-file' and k + 1 < len(argv):
            files.append(argv[k + 1])
    return files
