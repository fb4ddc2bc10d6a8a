import sys

from lightfall.cli import main

sys.exit(main())
