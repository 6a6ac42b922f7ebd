"""`python -m agdo_world --scene DIR/scene.json --connect ENDPOINT`: run the simulated cell."""

import sys

from .server import main

sys.exit(main())
