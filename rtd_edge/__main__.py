import sys

from rtd_edge.cli import main

sys.exit(main())
