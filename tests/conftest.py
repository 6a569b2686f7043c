"""What every test shares."""

# tests/vendor holds other projects' tests, run through the modules that adapt them (README there)
collect_ignore = ["vendor"]
