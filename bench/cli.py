"""`ffcomp bench {learners,service,soak,failover,shards} [--quick] [--json FILE]`."""
from __future__ import annotations

import importlib
import sys

BENCHES = {
    "learners": "ffcomp.bench.learners:main",
    "service": "ffcomp.bench.service:main",
    "soak": "ffcomp.bench.soak:main",
    "failover": "ffcomp.bench.failover:main",
    "shards": "ffcomp.bench.shards:main",
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in BENCHES:
        print(f"usage: ffcomp bench {{{','.join(BENCHES)}}} [--quick] [--json FILE]", file=sys.stderr)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    module_name, func = BENCHES[argv[0]].split(":")
    return int(getattr(importlib.import_module(module_name), func)(argv[1:]) or 0)
