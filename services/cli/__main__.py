"""`python -m p3dx_rt.services.cli`."""

from p3dx_rt.services.cli import entry

entry()
