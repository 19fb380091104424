import sys

from spom.cli import main

sys.exit(main())
