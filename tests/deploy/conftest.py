"""The deployment checks (tests/deploy) read the repository's files; their paths and tools are in
tests/harness (paths.py, deploy.py)."""
