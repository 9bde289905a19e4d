import jax
import pytest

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
