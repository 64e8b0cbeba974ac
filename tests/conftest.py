"""Hypothesis settings for the suite.

The default profile ("ci") is derandomized: every run tries the same examples, so a red test is
reproducible and CI cannot turn red by chance. ``HYPOTHESIS_PROFILE=explore python -m pytest``
draws fresh examples, more of them, to look for new counterexamples.
"""

import os

from hypothesis import HealthCheck, settings

settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", max_examples=200, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_collection_modifyitems(items):
    # a crash test is an end-to-end run too: `-m "not slow"` leaves it out (it replaces addopts' `-m`)
    for item in items:
        if item.get_closest_marker("crash") is not None:
            item.add_marker("slow")
