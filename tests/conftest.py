import os
import pathlib

# Compiled programs are kept between runs under the repository's .pytest_cache (gitignored),
# and the subprocesses that tests start (the CLI, notebook kernels) inherit the folder
# through the environment. CANNULA_JAX_CACHE_DIR set by the user wins; CANNULA_JAX_CACHE=0
# turns the cache off.
os.environ.setdefault(
    "CANNULA_JAX_CACHE_DIR",
    str(pathlib.Path(__file__).parent.parent / ".pytest_cache" / "cannula_jax"),
)

# Tests time nothing, and most of their time is XLA compiling a few dozen programs: the
# lowest backend optimisation level halves the compiles for ~30 % slower runs. Set before
# JAX starts its backend; subprocesses (CLI tests, notebook kernels) inherit it.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

# Tests run in float64 with strict rank promotion; the library itself never changes
# global configuration.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import cannula_jax as cj  # noqa: E402

cj.enable_compilation_cache()


@pytest.fixture(scope="session")
def paper_robot():
    return cj.examples.paper_robot()


@pytest.fixture(scope="session")
def test_robot():
    return cj.examples.three_tube_test_robot()


# XLA:CPU has twice killed a long serial run with a segmentation fault inside its compiler
# (`backend_compile_and_load`, at different tests each time, never reproduced alone). Under
# pytest-xdist a crashed worker is replaced and its file's unfinished tests, the crashed one
# included, are run again by the new worker; the crash itself is reported as a skip the
# first time a test crashes, and as the failure it is from the second time on.
_crashes: dict[str, int] = {}


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    _crashes[crashitem] = _crashes.get(crashitem, 0) + 1
    if _crashes[crashitem] == 1:
        report.outcome = "skipped"
        report.longrepr = (
            crashitem.split("::")[0],
            0,
            f"Skipped: the worker crashed while running {crashitem}; it runs again once",
        )
