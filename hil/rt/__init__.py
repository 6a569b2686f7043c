"""The real-time runtime: process set-up, loop clocks, timing statistics."""
