"""Helpers of the two-host test (tests/test_two_host.py): network namespaces, an observer, an intruder."""
