"""Integration tests: real services in separate processes over a real zenoh router on loopback."""

import pytest

from services.run.cli import parser


@pytest.fixture
def run_args(tmp_path):
    """Build `cushion run` arguments with the run directory under tmp_path."""

    def make(*argv: str, name: str = "run"):
        return parser().parse_args([*argv, "--out", str(tmp_path / name)])

    return make
