"""`python -m vision_server` is `vision-server`."""

import sys

from vision_server.cli import main

sys.exit(main())
