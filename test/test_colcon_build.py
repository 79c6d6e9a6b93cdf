"""`colcon build` installs every console script where `ros2 run byenc_ros NAME` looks, plus the ament marker;
`colcon test` runs the suite with pytest."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).with_name("colcon")
# what `colcon test` runs here: one small, fast file (never this one, which would recurse)
COLCON_TEST_SELECTION = "test/test_sync.py"


def console_scripts() -> dict[str, str]:
    tree = ast.parse((REPO / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "CONSOLE_SCRIPTS":
            return ast.literal_eval(node.value)
    raise AssertionError("setup.py has no CONSOLE_SCRIPTS")


def workspace_environment() -> dict[str, str]:
    """os.environ without the paths that would make this checkout importable or installed behind colcon's back."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH")}


def test_every_console_script_is_installed_for_ros2_run(colcon_install: Path):
    scripts = console_scripts()
    assert {"simulate", "build_map"} <= set(scripts)
    for name in scripts:
        executable = colcon_install / "byenc_ros" / "lib" / "byenc_ros" / name
        assert executable.is_file() and os.access(executable, os.X_OK), executable
    marker = colcon_install / "byenc_ros" / "share" / "ament_index" / "resource_index" / "packages" / "byenc_ros"
    assert marker.is_file()
    assert (colcon_install / "byenc_ros" / "share" / "byenc_ros" / "package.xml").is_file()
    share = colcon_install / "byenc_ros" / "share" / "byenc_ros"
    assert (share / "hook" / "ament_prefix_path.dsv").is_file() and (share / "package.bash").is_file()
    assert (colcon_install / "setup.bash").is_file()


def test_an_installed_executable_runs_after_sourcing_setup_bash(colcon_install: Path):
    """What `ros2 run byenc_ros build_map --help` does: source the workspace, run lib/byenc_ros/build_map."""
    command = f"source {colcon_install}/setup.bash && {colcon_install}/byenc_ros/lib/byenc_ros/build_map --help"
    result = subprocess.run(["bash", "-c", command], env=workspace_environment(), capture_output=True, text=True,
                            timeout=120, cwd=colcon_install)
    assert result.returncode == 0, result.stderr
    assert "--bag" in result.stdout and "trial contract" in result.stdout


def test_colcon_test_runs_the_selected_tests_with_pytest(colcon_install: Path, tmp_path: Path):
    """`colcon test` after `colcon build` picks pytest (setup.py's "test" extra), not unittest ("Ran 0 tests"):
    `colcon test-result` counts the selected tests, all passed, under the package's junit prefix. The command is
    the ROS user's `colcon test --packages-select byenc_ros` on the build's workspace (it sources
    install/byenc_ros/.../package.sh)."""
    results = tmp_path / "test_results"
    tested = subprocess.run(
        [str(COLCON), "--log-base", str(tmp_path / "log"), "test", "--base-paths", str(REPO),
         "--packages-select", "byenc_ros", "--build-base", str(colcon_install.parent / "build"),
         "--install-base", str(colcon_install),
         "--test-result-base", str(results), "--return-code-on-test-failure",
         "--pytest-args", COLCON_TEST_SELECTION],
        cwd=tmp_path, env=workspace_environment(), capture_output=True, text=True, timeout=300)
    assert tested.returncode == 0, tested.stdout + tested.stderr
    junit = results / "byenc_ros" / "pytest.xml"  # colcon's pytest step writes its --junit-xml here; unittest none
    assert junit.is_file(), tested.stdout + tested.stderr

    summary = subprocess.run([str(COLCON), "--log-base", os.devnull, "test-result", "--test-result-base",
                              str(results), "--all", "--verbose"],
                             cwd=tmp_path, env=workspace_environment(), capture_output=True, text=True, timeout=60)
    assert summary.returncode == 0, summary.stdout + summary.stderr
    counts = re.search(r"^Summary: (\d+) tests?, (\d+) errors?, (\d+) failures?, (\d+) skipped$", summary.stdout,
                       re.MULTILINE)
    assert counts, summary.stdout
    tests, errors, failures, _ = map(int, counts.groups())
    assert tests > 0 and errors == 0 and failures == 0, summary.stdout

    cases = ET.parse(junit).getroot().findall(".//testcase")
    assert len(cases) == tests
    assert all(case.get("classname").startswith("byenc_ros.test.test_sync") for case in cases)  # only the selection
