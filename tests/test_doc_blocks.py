"""The check that a guide's block needing a long-running stack is one its test runs (tests/doc_blocks.py) fails
where it should."""

from doc_blocks import exercised, exercising_sources, substituted


def test_a_changed_command_is_caught():
    """The exercised-by check fails for commands the tests do not run."""
    sources = exercising_sources("tests/test_stack.py")
    assert not exercised(
        substituted(".venv/bin/prefect deployment run 'adapt/on-demand' -p data_dir=$PWD/x -p epochs=10 --watch"),
        sources,
    )
    assert exercised(
        substituted(".venv/bin/prefect deployment run 'adapt/nightly' -p data_dir=$PWD/x --watch"), sources
    )
    assert exercised(substituted("infra/stack.sh restart"), sources)
    assert exercised(
        substituted(
            ".venv/bin/mlc adapt /data --workdir /w --task-runner dask --dask-address tcp://h:8786 --poses up-to-scale"
        ),
        sources,
    )
    assert exercised(substituted(".venv/bin/mlc adapt /data --task-runner thread"), sources)
    assert exercised("export MLC_NO_SUCH_SETTING=1", sources)
