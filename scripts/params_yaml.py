"""Write config/byenc.yaml from the nodes' parameter tables (defaults, descriptions, ranges), keeping its header.

Usage: .venv/bin/python scripts/params_yaml.py   (test/test_live.py checks the file matches the tables)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from byenc_ros.nodes import association_node, encoder_node, mapper_node  # noqa: E402

NODES = {"mapper": mapper_node.PARAMETERS, "encoder": encoder_node.PARAMETERS,
         "association": association_node.PARAMETERS}


def main() -> int:
    path = REPO / "config" / "byenc.yaml"
    header = path.read_text().split("/**/mapper:")[0].rstrip("\n") + "\n"
    lines = [header]
    for node, table in NODES.items():
        lines.append(f"\n/**/{node}:\n  ros__parameters:\n")
        for name, spec in table.items():
            allowed = (f" (range [{spec.range[0]}, {spec.range[1]}])" if spec.range
                       else f" (one of: {', '.join(spec.choices)})" if spec.choices else "")
            lines.append(f"    # {spec.description}{allowed}\n    {name}: {json.dumps(spec.default)}\n")
    path.write_text("".join(lines))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
