import sys

from moenerf.cli import main

sys.exit(main())
