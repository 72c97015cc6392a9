"""Errors raised by ovow. Every message says what is wrong and what to do about it.

Only ``ovow.cli`` turns these into exit codes: :class:`OvowError` subclasses that
signal bad input exit with 2, anything else with 1.
"""

from __future__ import annotations


class OvowError(Exception):
    """Base class of every error ovow raises on purpose."""

    #: exit code of the ``ovow`` command for this error (2: the input is at fault)
    exit_code = 2


class SceneValidationError(OvowError, ValueError):
    """A Scene (or one of its parts) was built from invalid data.

    ``problems`` lists every problem found, each naming the instance and field.
    """

    def __init__(self, problems: list[str], what: str = "scene"):
        self.problems = list(problems)
        lines = "\n  - ".join(self.problems)
        super().__init__(f"invalid {what} ({len(self.problems)} problem(s)):\n  - {lines}")


class BundleError(OvowError):
    """A scene bundle on disk is missing, corrupt, hostile or from a newer ovow."""


class InputError(OvowError):
    """An input sequence (RGB-D folder, TUM, video, images) cannot be read as given."""


class MissingDependencyError(OvowError, ImportError):
    """An optional dependency needed for this feature is not installed."""

    exit_code = 1

    def __init__(self, package: str, feature: str, pip_name: str | None = None):
        self.package = package
        super().__init__(
            f"{feature} needs the Python package '{package}', which is not importable; "
            f"install it with: pip install {pip_name or package}"
        )


class ReconstructionError(OvowError):
    """The reconstruction could not produce a scene from this input."""


class ExportError(OvowError):
    """A scene could not be written in the requested format."""


class AssemblyError(OvowError):
    """Physics-grounded assembly (stage 4) could not place the scene on a ground plane."""


class SimulationError(OvowError):
    """MuJoCo could not build or step the scene."""

    exit_code = 1


def require(module: str, feature: str, pip_name: str | None = None):
    """Import ``module`` or raise :class:`MissingDependencyError` naming the pip package."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - exercised only without the package
        raise MissingDependencyError(module.split(".")[0], feature, pip_name) from exc
