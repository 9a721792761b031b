"""``python -m tests.bench [clarkeflow bench options]``: the benchmark suite, from a checkout."""

import sys

from services.tools.bench.report import main

sys.exit(main(sys.argv[1:], prog="python -m tests.bench"))
