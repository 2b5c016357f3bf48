"""`python -m services.shore_station --n-usv N ...` runs the station alone."""

import sys

from services.shore_station.cli import main

sys.exit(main())
