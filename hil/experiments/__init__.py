"""Experiments: the reference run, `hil run` (the supervisor), the paper matrix, study, bench."""
