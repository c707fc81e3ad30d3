"""Helpers of the two-host test (tests/deploy/test_two_host.py): network namespaces, an observer, an intruder."""
