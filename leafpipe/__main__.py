import sys

from leafpipe.cli import main

sys.exit(main())
