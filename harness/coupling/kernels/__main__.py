import sys

from harness.coupling.kernels.build import main

raise SystemExit(main(sys.argv[1:]))
