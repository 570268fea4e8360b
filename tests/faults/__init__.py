"""The fault catalogue (see docs/reliability.md); a package so its conftest does not shadow tests/conftest.py."""
