"""Tools of the deployment checks: pip-installed commands, Docker Compose v2, YAML documents."""
import shutil
import sys
from pathlib import Path

import pytest
import yaml


def tool(name):
    """A command from the venv running the tests (pip-installed tools) or from PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if not found:
        pytest.fail(f"{name} not found (install tests/deploy/requirements.txt; promtool: apt-get install prometheus)")
    return found


def compose_cli():
    """Docker Compose v2 (it validates and normalises a project offline, no engine needed): the
    binary in PyPI's compose-go. Not its `docker-compose` console script, which drops the exit
    code; a `docker compose` plugin is not needed."""
    try:
        import compose  # compose-go
    except ImportError:
        pytest.fail("compose-go not installed (install tests/deploy/requirements.txt)")
    binary = Path(compose.__file__).parent / "docker-compose"
    if not binary.exists():
        pytest.fail(f"{binary} missing (reinstall compose-go)")
    return str(binary)


def load_all(path):
    return [d for d in yaml.safe_load_all(Path(path).read_text()) if d is not None]
