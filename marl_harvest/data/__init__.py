"""The files the package ships: the default scenarios, the trained policies, the Foxglove layout.

In the repository they live in the top-level ``scenarios/``, ``policies/`` and ``docs/``; the
build maps those folders into this package (``pyproject.toml``, ``package-dir``), so an
installed wheel has them too. Defaults are resolved here; paths a user gives stay relative to
the current directory.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from marl_harvest.errors import HarvestError

#: Each shipped folder, and where it lives in the repository.
REPOSITORY_FOLDERS = {"scenarios": "scenarios", "policies": "policies", "layouts": "docs"}


def _folder(name: str) -> Path:
    """The installed package's folder; in an editable install (which maps only the top-level
    package) the repository's own folder, which holds the same files."""
    installed = Path(str(resources.files("marl_harvest.data").joinpath(name)))
    if installed.is_dir():
        return installed
    return Path(__file__).resolve().parents[2] / REPOSITORY_FOLDERS[name]


def _inside(folder: str, name: str, suffix: str) -> Path:
    """``folder/name[suffix]``, where ``name`` must name a file directly in the folder: a name
    holding a separator, ``..`` or a leading dot, or one that resolves outside, is refused."""
    base = _folder(folder)
    file = name if name.endswith(suffix) else f"{name}{suffix}"
    path = base / file
    if (
        file.startswith(".")
        or Path(file).name != file
        or "/" in file
        or "\\" in file
        or path.resolve().parent != base.resolve()
    ):
        kind = {"scenarios": "scenario", "policies": "policy"}.get(folder, folder)
        raise HarvestError(f"{name!r}: not the name of a shipped {kind} (it leaves {base})")
    return path


def scenario_path(name: str) -> Path:
    """A shipped scenario by name (``tree_2arm``) or file name (``tree_2arm.toml``)."""
    path = _inside("scenarios", name, ".toml")
    if not path.is_file():
        known = ", ".join(p.stem for p in shipped_scenarios())
        raise HarvestError(f"no shipped scenario {name!r}; shipped: {known}")
    return path


#: The suffix of a scenario calibrated against PyBullet (``marl-harvest calibrate``).
CALIBRATED = "_calibrated"


def calibrated_beside(path: str | Path) -> Path | None:
    """The calibrated twin of a scenario file (``tree_2arm.toml`` ->
    ``tree_2arm_calibrated.toml`` in the same folder) when it exists, else None; a calibrated
    scenario is its own twin."""
    p = Path(path)
    if p.stem.endswith(CALIBRATED):
        return p
    twin = p.with_name(f"{p.stem}{CALIBRATED}{p.suffix}")
    return twin if twin.is_file() else None


def shipped_scenarios() -> list[Path]:
    return sorted(_folder("scenarios").glob("*.toml"))


def policy_path(name: str) -> Path | None:
    """A shipped policy file by name (``tree_2arm_multi``), or None when there is none."""
    path = _inside("policies", name, ".pt")
    return path if path.is_file() else None


def layout_path() -> Path:
    """The shipped Foxglove layout (two arms)."""
    return _folder("layouts") / "foxglove_layout.json"
