"""Locate the package's data files (config/, msg_schemas/) in the source tree or an installed prefix."""

from __future__ import annotations

import sys
from pathlib import Path

PACKAGE = "byenc_ros"


def resource_roots() -> list[Path]:
    """Folders that may hold config/ and msg_schemas/, most specific first."""
    here = Path(__file__).absolute().parent
    roots = [here.parent]
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            roots.append(Path(get_package_share_directory(PACKAGE)))
        except (PackageNotFoundError, OSError):  # not installed, or AMENT_PREFIX_PATH unset
            pass
    except ImportError:
        pass
    # <prefix>/lib/pythonX.Y/site-packages/byenc_ros -> <prefix>/share/byenc_ros
    for package_dir in (here, here.resolve()):
        if len(package_dir.parents) > 3:
            roots.append(package_dir.parents[3] / "share" / PACKAGE)
    roots.append(Path(sys.prefix) / "share" / PACKAGE)
    return list(dict.fromkeys(roots))


def resource_path(*parts: str) -> Path:
    """The first existing <root>/<parts...>; FileNotFoundError lists where it looked."""
    searched = [root.joinpath(*parts) for root in resource_roots()]
    for path in searched:
        if path.exists():
            return path
    raise FileNotFoundError(f"{'/'.join(parts)} not found in any of {[str(p) for p in searched]}")
