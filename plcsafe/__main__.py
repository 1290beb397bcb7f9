import sys

from plcsafe.cli import main

sys.exit(main())
