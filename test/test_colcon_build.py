"""`colcon build` installs every console script where `ros2 run byenc_ros NAME` looks, plus the ament marker."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def console_scripts() -> dict[str, str]:
    tree = ast.parse((REPO / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "CONSOLE_SCRIPTS":
            return ast.literal_eval(node.value)
    raise AssertionError("setup.py has no CONSOLE_SCRIPTS")


@pytest.fixture(scope="module")
def install_base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("colcon")
    colcon = Path(sys.executable).with_name("colcon")
    subprocess.run(
        [str(colcon), "--log-base", str(work / "log"), "build", "--base-paths", str(REPO),
         "--build-base", str(work / "build"), "--install-base", str(work / "install")],
        cwd=work, check=True, capture_output=True, text=True, timeout=300,
    )
    return work / "install"


def test_every_console_script_is_installed_for_ros2_run(install_base: Path):
    scripts = console_scripts()
    assert {"simulate", "build_map"} <= set(scripts)
    for name in scripts:
        executable = install_base / "byenc_ros" / "lib" / "byenc_ros" / name
        assert executable.is_file() and os.access(executable, os.X_OK), executable
    marker = install_base / "byenc_ros" / "share" / "ament_index" / "resource_index" / "packages" / "byenc_ros"
    assert marker.is_file()
    assert (install_base / "byenc_ros" / "share" / "byenc_ros" / "package.xml").is_file()
    share = install_base / "byenc_ros" / "share" / "byenc_ros"
    assert (share / "hook" / "ament_prefix_path.dsv").is_file() and (share / "package.bash").is_file()
    assert (install_base / "setup.bash").is_file()


def test_an_installed_executable_runs_after_sourcing_setup_bash(install_base: Path):
    """What `ros2 run byenc_ros build_map --help` does: source the workspace, run lib/byenc_ros/build_map."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH")}
    command = f"source {install_base}/setup.bash && {install_base}/byenc_ros/lib/byenc_ros/build_map --help"
    result = subprocess.run(["bash", "-c", command], env=env, capture_output=True, text=True, timeout=120,
                            cwd=install_base)
    assert result.returncode == 0, result.stderr
    assert "--bag" in result.stdout and "trial contract" in result.stdout
