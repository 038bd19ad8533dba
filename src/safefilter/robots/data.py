"""Where the PyPI package ``example-robot-data`` (data only, no Python module) keeps its URDFs."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path


def example_robot_urdf(relative: str = "ur_description/urdf/ur10_robot.urdf") -> Path:
    """The path of a URDF shipped by ``example-robot-data`` (installed with the ``robots`` extra).

    Args:
        relative: Path below the package's ``robots/`` folder.

    Returns:
        The absolute path of the file.

    Raises:
        ImportError: example-robot-data is not installed (``pip install safefilter[robots]``).
        FileNotFoundError: The package has no such file.
    """
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        raise ImportError("the URDFs come from example-robot-data: pip install 'safefilter[robots]'") from None
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith("robots/" + relative):
            return Path(dist.locate_file(f)).resolve()
    raise FileNotFoundError(f"example-robot-data has no robots/{relative}")
