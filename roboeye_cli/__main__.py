import sys

from roboeye_cli.main import main

sys.exit(main())
