"""CI helpers: the vcan test runner (natively or in a virtme-ng VM)."""
