"""Where the repository's shipped files live: the scenario and field configurations
(``configs/``) and the robot and tool models (``models/``), beside the package."""

from __future__ import annotations

from pathlib import Path

__all__ = ["CONFIGS_DIR", "MODELS_DIR", "REPOSITORY", "config_path"]

#: The repository's root folder (the package is installed from it in editable mode).
REPOSITORY = Path(__file__).resolve().parents[1]
CONFIGS_DIR = REPOSITORY / "configs"
MODELS_DIR = REPOSITORY / "models"


def config_path(name: str) -> Path:
    """A file of the repository's ``configs/`` folder."""
    return CONFIGS_DIR / name
