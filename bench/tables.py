"""Print the README section of benchmark results: each run's machine, command and table,
straight from its JSON, so no number in bench/README.md is typed by hand.

    python tables.py results/throughput_h200.json results/exchange_h200.json ...
"""

import json
import sys
from pathlib import Path


def section(path: Path) -> str:
    doc = json.loads(path.read_text())
    m = doc["machine"]
    lines = [f"### {doc['benchmark']}", "",
             f"{m['device_name']} (`{m['device']}`), warp {m['warp_version']}, {m['date']}",
             f"command: `{m['command']}` -> [`{path.name}`](results/{path.name})", "", "```", doc["table"].rstrip(), "```"]
    charts = sorted(path.parent.glob(path.stem + "*.png"))
    lines += [""] + [f"![{c.name}](results/{c.name})" for c in charts]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print("\n".join(section(Path(p)) for p in sys.argv[1:]))
