"""The module's typing: the stubs (manydepth_rs.pyi) against the examples under `mypy --strict`,
and the exception classes on the standard bases that callers catch."""

import os
import subprocess
import sys

import pytest

import manydepth_rs

CRATE = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def test_errors_are_value_errors_and_os_errors_where_they_are_about_values_and_files():
    for name in ["InputShapeError", "InvalidValueError", "IntrinsicsError"]:
        assert issubclass(getattr(manydepth_rs, name), ValueError), name
    for name in ["FileError", "CheckpointError", "ImageError"]:
        assert issubclass(getattr(manydepth_rs, name), OSError), name
    for name in ["InputShapeError", "FileError", "CheckpointError", "DeviceError"]:
        assert issubclass(getattr(manydepth_rs, name), manydepth_rs.ManyDepthError), name
    with pytest.raises(OSError) as caught:
        manydepth_rs.Model.load(os.path.join(CRATE, "no such folder"))
    assert caught.value.path is not None and caught.value.problem


def test_the_examples_type_check_against_the_stubs():
    try:
        import mypy  # noqa: F401
    except ImportError:
        if os.environ.get("CI") == "true":
            pytest.fail("mypy is missing (CI installs it)")
        pytest.skip("mypy is not installed")
    examples = [os.path.join(CRATE, "examples", f) for f in ["predict.py", "video.py"]]
    env = dict(os.environ, MYPYPATH=CRATE)
    run = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--no-incremental", *examples],
        capture_output=True, text=True, env=env, cwd=os.path.join(CRATE, "examples"),
    )
    assert run.returncode == 0, run.stdout + run.stderr
