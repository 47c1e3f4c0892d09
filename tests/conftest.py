"""Hypothesis for the whole suite: `.ci/run` sets HYPOTHESIS_PROFILE=ci, which draws the same examples
on every run (a clean clone's verdict must not depend on the draw: a fresh run once found a new
example of test_pose_cell_pitch's that no earlier run had); a developer's run keeps exploring."""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
