"""Running a guide's block the way tests of a long-running stack do (tests/doc_blocks.py): the commands a reader
pastes, in one shell, stopping at the first that fails, with the guide's placeholders replaced only where they are."""

import os

import pytest
from doc_blocks import exercised_script, run_exercised

STACK_TEST = "tests/test_stack.py"


def test_the_environment_a_block_leaves_goes_to_the_next(tmp_path):
    left = run_exercised(STACK_TEST, "stack-on-postgres", dict(os.environ), tmp_path).env
    assert (left["MLC_STACK_DB"], left["MLC_STACK_ARTIFACTS"]) == ("postgres", "s3")
    stopped = run_exercised(STACK_TEST, "stack-stop", left | {"MLC_STACK_DIR": str(tmp_path / "stack")}, tmp_path)
    assert stopped.env["MLC_STACK_DB"] == "postgres"  # nothing was running: stop stops nothing, and succeeds


def test_a_block_stops_at_its_first_failing_command(tmp_path):
    """``infra/stack.sh start && infra/stack.sh deploy`` fails on a store that start refuses: the block fails there
    (a shell's ``set -e`` would go on after a failed ``&&`` list), and nothing after it runs."""
    env = dict(os.environ) | {"MLC_STACK_DB": "mysql", "MLC_STACK_DIR": str(tmp_path / "stack")}
    with pytest.raises(AssertionError, match="MLC_STACK_DB must be sqlite or postgres, not mysql"):
        run_exercised(STACK_TEST, "stack-start", env, tmp_path)
    assert not any((tmp_path / "stack" / "pids").iterdir())  # nothing was launched


def test_a_placeholder_the_block_no_longer_has_fails():
    assert "tcp://127.0.0.1:1" in exercised_script(STACK_TEST, "dask", {"tcp://HOST:8786": "tcp://127.0.0.1:1"})
    with pytest.raises(AssertionError, match="no 'tcp://HOST:9999'"):
        exercised_script(STACK_TEST, "dask", {"tcp://HOST:9999": "tcp://127.0.0.1:1"})
