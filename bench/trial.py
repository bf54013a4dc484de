"""Lock-step trial benchmark; see :mod:`encbilat.trial.bench`. Prints JSON with --json."""

import sys

from encbilat.trial.bench import main

if __name__ == "__main__":
    sys.exit(main())
