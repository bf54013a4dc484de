"""Benchmark of the encrypted controller step; thin wrapper of :mod:`encbilat.node.period_bench`.

Usage: ``python bench/crypto.py --json [--groups safe-128,ffdhe2048,ffdhe3072]``
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from encbilat.node.period_bench import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
