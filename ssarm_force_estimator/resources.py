"""Where the package's data files live: the config folder in a checkout or in a colcon install."""

from __future__ import annotations

from pathlib import Path

PACKAGE = 'ssarm_force_estimator'


def config_dir() -> Path:
    """Return the folder holding ssarm3.urdf and the YAML files (source tree or install share)."""
    source = Path(__file__).resolve().parent.parent / 'config'
    if (source / 'ssarm3.urdf').is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:  # pragma: no cover - only without a checkout and without ament
        return source
    return Path(get_package_share_directory(PACKAGE)) / 'config'


def default_urdf_path() -> Path:
    """Return the path of the SS-arm III URDF, config/ssarm3.urdf."""
    return config_dir() / 'ssarm3.urdf'
