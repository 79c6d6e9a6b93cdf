"""launch/byenc.launch.xml, checked statically (the ROS `launch` package cannot be installed here): it uses only tags
and attributes Jazzy's XML frontend parses, and every executable, file, parameter and argument it names exists."""

from __future__ import annotations

import importlib
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml
from test_colcon_build import console_scripts

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "byenc.launch.xml"
PARAMS_FILE = REPO / "config" / "byenc.yaml"
PACKAGE = "byenc_ros"
# The tags and attributes this file may use, each read by that tag's parse() in Jazzy (launch 3.4, launch_ros 0.26):
# DeclareLaunchArgument `arg` (name, default, description), GroupAction `group` (scoped by default: the namespace
# push ends with it), PushROSNamespace `push_ros_namespace` (namespace; alias of `push-ros-namespace` since
# launch_ros 0.15), Node `node` (pkg, exec, name, namespace, output) and its nested `param` (name + value, or from =
# a parameters file).
ATTRIBUTES = {"launch": set(), "arg": {"name", "default", "description"}, "group": set(),
              "push_ros_namespace": {"namespace"}, "node": {"pkg", "exec", "name", "namespace", "output"},
              "param": {"name", "value", "from"}}
SUBSTITUTION = re.compile(r"\$\((?P<kind>[\w-]+)\s+(?P<argument>[^)]*)\)")


@pytest.fixture(scope="module")
def root() -> ET.Element:
    return ET.parse(LAUNCH_FILE).getroot()


def declared_args(root: ET.Element) -> dict[str, ET.Element]:
    return {arg.get("name"): arg for arg in root.iter("arg")}


def nodes(root: ET.Element) -> list[ET.Element]:
    return list(root.iter("node"))


def resolve(text: str, args: dict[str, ET.Element], share: Path) -> str:
    """text with `$(var X)` replaced by X's default and `$(find-pkg-share byenc_ros)` by share (the install tree's
    share/byenc_ros); any other substitution fails."""
    def substitute(match: re.Match[str]) -> str:
        kind, argument = match["kind"], match["argument"].strip()
        if kind == "var":
            default = args[argument].get("default")
            assert default is not None, f"$(var {argument}) has no default to resolve"
            return resolve(default, args, share)
        assert (kind, argument) == ("find-pkg-share", PACKAGE), match[0]
        return str(share)
    return SUBSTITUTION.sub(substitute, text)


def test_only_tags_and_attributes_jazzy_parses(root: ET.Element):
    assert root.tag == "launch"
    for element in root.iter():
        assert element.tag in ATTRIBUTES, element.tag
        assert set(element.attrib) <= ATTRIBUTES[element.tag], (element.tag, element.attrib)
    for param in root.iter("param"):
        assert ("from" in param.attrib) != ("name" in param.attrib), param.attrib  # mutually exclusive, one needed
        assert ("value" in param.attrib) == ("name" in param.attrib), param.attrib


def test_starts_mapper_encoder_and_association_named_as_the_params_file_sections(root: ET.Element):
    assert [(node.get("pkg"), node.get("exec")) for node in nodes(root)] == \
        [(PACKAGE, "mapper"), (PACKAGE, "encoder"), (PACKAGE, "association")]
    sections = set(yaml.safe_load(PARAMS_FILE.read_text()))
    assert {f"/**/{node.get('name')}" for node in nodes(root)} == sections == \
        {"/**/mapper", "/**/encoder", "/**/association"}


def test_every_node_executable_is_installed(root: ET.Element, colcon_install: Path):
    for node in nodes(root):
        executable = colcon_install / PACKAGE / "lib" / PACKAGE / node.get("exec")
        assert executable.is_file() and os.access(executable, os.X_OK), executable


def test_the_launch_file_and_the_params_file_it_names_are_installed(root: ET.Element, colcon_install: Path):
    share = colcon_install / PACKAGE / "share" / PACKAGE
    assert (share / "launch" / LAUNCH_FILE.name).read_text() == LAUNCH_FILE.read_text()
    args = declared_args(root)
    for node in nodes(root):
        files = [Path(resolve(param.get("from"), args, share)) for param in node.iter("param") if param.get("from")]
        assert files == [share / "config" / PARAMS_FILE.name], node.attrib
        assert f"/**/{node.get('name')}" in yaml.safe_load(files[0].read_text())


def test_every_param_a_node_sets_is_declared_by_that_node(root: ET.Element):
    """The params file comes first, so the parameters set after it (model_dir) override it."""
    scripts = console_scripts()
    set_by_node = {}
    for node in nodes(root):
        params = list(node.iter("param"))
        assert params[0].get("from") == "$(var params_file)", node.attrib
        module = importlib.import_module(scripts[node.get("exec")].split(":")[0])
        named = {param.get("name"): param.get("value") for param in params[1:]}
        assert set(named) <= set(module.PARAMETERS), (node.get("exec"), set(named) - set(module.PARAMETERS))
        set_by_node[node.get("exec")] = named
    assert set_by_node == {"mapper": {"model_dir": "$(var model_dir)"}, "encoder": {"model_dir": "$(var model_dir)"},
                           "association": {"model_dir": "$(var model_dir)"}}


def test_every_var_used_is_a_declared_arg_and_every_arg_is_used(root: ET.Element):
    used = {match["argument"].strip() for element in root.iter() for value in element.attrib.values()
            for match in SUBSTITUTION.finditer(value) if match["kind"] == "var"}
    assert used == set(declared_args(root))


def test_model_dir_is_required_and_namespace_defaults_to_the_root_namespace(root: ET.Element):
    args = declared_args(root)
    assert set(args) == {"model_dir", "params_file", "namespace"}
    assert "default" not in args["model_dir"].attrib  # ros2 launch fails without model_dir:=...
    assert args["namespace"].get("default") == ""
    assert args["params_file"].get("default") == f"$(find-pkg-share {PACKAGE})/config/{PARAMS_FILE.name}"
    assert all(arg.get("description") for arg in args.values())


def test_the_namespace_argument_moves_all_three_nodes(root: ET.Element):
    """One group pushes $(var namespace) before its nodes; no node overrides it with a namespace of its own."""
    groups = root.findall("group")
    assert len(groups) == 1
    children = list(groups[0])
    assert children[0].tag == "push_ros_namespace" and children[0].get("namespace") == "$(var namespace)"
    assert children[1:] == nodes(root)
    assert not any("namespace" in node.attrib for node in nodes(root))
