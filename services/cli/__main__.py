"""`python -m p3dx_rt.services.cli`."""

import sys

from p3dx_rt.services.cli import main

sys.exit(main())
