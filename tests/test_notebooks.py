"""Every notebook in notebooks/ executes without error (so none can rot).

The kernel is this interpreter (`sys.executable`), through a kernel spec written to a
temporary directory: nothing is registered with Jupyter, and a user-level `python3` kernel
pointing at another environment cannot be picked up by mistake.
"""

import json
import pathlib
import sys

import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
#: Notebooks whose kernels compile for a minute or more each, executed with `-m slow` only:
#: what they show is tested by test_design, test_ik/test_workspace, test_stability,
#: test_loads, test_force and test_calibrate. The others run by default.
HEAVY = {
    "calibration",
    "design_optimisation",
    "workspace_and_ik",
    "stability_and_snapping",
    "loads",
    "force_sensing",
}
NOTEBOOK_PARAMS = [
    pytest.param(p, id=p.stem, marks=[pytest.mark.slow] if p.stem in HEAVY else [])
    for p in NOTEBOOKS
]
CELL_TIMEOUT_S = 600


@pytest.fixture(scope="module")
def kernel_spec_manager(tmp_path_factory):
    from jupyter_client.kernelspec import KernelSpecManager

    kernels = tmp_path_factory.mktemp("kernels")
    (kernels / "cannula-test").mkdir()
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "cannula_jax tests",
        "language": "python",
    }
    (kernels / "cannula-test" / "kernel.json").write_text(json.dumps(spec))
    return KernelSpecManager(kernel_dirs=[str(kernels)])


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/*.ipynb is empty"


@pytest.mark.parametrize("path", NOTEBOOK_PARAMS)
def test_notebook_executes(path, kernel_spec_manager):
    import nbformat
    from jupyter_client.manager import AsyncKernelManager
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    assert all(not cell.get("outputs") for cell in nb.cells if cell.cell_type == "code"), (
        f"{path.name} is stored with outputs; clear them before committing"
    )
    km = AsyncKernelManager(kernel_name="cannula-test", kernel_spec_manager=kernel_spec_manager)
    client = NotebookClient(
        nb,
        km=km,
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(path.parent)}},
    )
    # Raises CellExecutionError, with the cell and its traceback, on failure. cleanup_kc:
    # the client does not own `km`, so it must be told to shut the kernel and its sockets
    # down (else zmq warns about unclosed sockets).
    client.execute(cleanup_kc=True)
