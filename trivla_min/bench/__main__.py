"""``python -m trivla_min.bench NAME [ARGS]``: run one benchmark (see trivla_min.bench)."""

import sys

from trivla_min.bench import main

sys.exit(main())
