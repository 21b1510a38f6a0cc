"""Test-wide settings: the tables CLI runs its cells in-process unless a test asks for
workers (its default is one worker per CPU, which would start a process pool in every
CLI test)."""

import os

os.environ.setdefault("ROACOMPARE_JOBS", "1")
