"""Real-time node benchmark: ``python bench/realtime.py --json [--duration S]``.

See :mod:`encbilat.node.bench`.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from encbilat.node.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
