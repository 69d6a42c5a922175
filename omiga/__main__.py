import sys

from omiga.cli.main import main

sys.exit(main())
