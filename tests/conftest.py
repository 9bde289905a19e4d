import os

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


@pytest.fixture(scope="session")
def paper_robot():
    import cannula_jax as cj

    return cj.examples.paper_robot()


@pytest.fixture(scope="session")
def test_robot():
    import cannula_jax as cj

    return cj.examples.three_tube_test_robot()
