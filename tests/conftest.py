"""Hypothesis profiles. The suite (and CI) runs the property tests on a fixed, derandomised set
of examples, so a commit that passed keeps passing; ``HYPOTHESIS_PROFILE=explore`` draws new
random examples each run, to hunt for failures (a failure found there becomes a named case)."""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
