"""The parts InterSAD ships (bodies, defects, policies, encoders, detectors, user simulators) and the
registry that names them for configs; they build on the framework in ``intersad/``."""

import intersad  # noqa: F401  (first: it keeps dm_control from probing for a display)
