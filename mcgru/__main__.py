import sys

from mcgru.cli import main

sys.exit(main())
