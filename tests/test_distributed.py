"""`workspace` across processes: two processes on this host, a loopback coordinator.

Each process runs `jax.distributed.initialize` (CPU collectives: gloo, JAX's default),
then the same `cj.workspace` call; the result must be the single-process one, element for
element.
"""

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

import cannula_jax as cj

TIMEOUT_S = 600
ARGS = dict(n_samples=64, seed=0, progress=False, chunk_size=32)

WORKER = r"""
import json, sys
import numpy as np
import jax

jax.config.update("jax_enable_x64", True)
port, process_id, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
jax.distributed.initialize(
    coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=process_id
)
import cannula_jax as cj

cj.enable_compilation_cache()
assert jax.process_count() == 2 and len(jax.devices()) == 2 * len(jax.local_devices())
w = cj.workspace(cj.examples.three_tube_test_robot(), **json.loads(sys.argv[4]))
np.savez(out, **{k: np.asarray(getattr(w, k)) for k in w.__dataclass_fields__})
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def single_process(test_robot):
    return cj.workspace(test_robot, **ARGS)


def test_workspace_on_two_processes_equals_one_process(single_process, tmp_path):
    env = dict(os.environ)
    # One CPU device per process, like this one (unless the user asked for more here).
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags)
    port = _free_port()
    outs = [tmp_path / f"process{i}.npz" for i in range(2)]
    processes = [
        subprocess.Popen(
            [sys.executable, "-c", WORKER, str(port), str(i), str(outs[i]), json.dumps(ARGS)],
            cwd=pathlib.Path(__file__).parent.parent,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    logs = []
    try:
        for process in processes:
            logs.append(process.communicate(timeout=TIMEOUT_S)[0])
    finally:
        for process in processes:  # on a timeout or an error, do not leave one waiting
            if process.poll() is None:
                process.kill()
                process.communicate()
    for i, process in enumerate(processes):
        # jaxlib's coordinator can abort while its gRPC server is destroyed at exit, after
        # the work is done (a shutdown race, seen once in three full runs on a loaded VM):
        # not this test's subject, so it passes where the result was saved before that.
        shutdown_race = outs[i].exists() and "DistributedRuntimeService::Shutdown" in logs[i]
        assert process.returncode == 0 or shutdown_race, f"process {i} failed:\n{logs[i]}"
    ours = {k: np.asarray(getattr(single_process, k)) for k in single_process.__dataclass_fields__}
    for out in outs:
        theirs = np.load(out)
        assert set(theirs.files) == set(ours)
        for name, value in ours.items():
            if value.dtype.kind == "f":
                np.testing.assert_allclose(
                    theirs[name], value, rtol=0, atol=1e-12, err_msg=f"{out.name}: {name}"
                )
            else:  # flags, result codes, Newton steps: identical
                np.testing.assert_array_equal(theirs[name], value, err_msg=f"{out.name}: {name}")
    assert np.asarray(single_process.converged).sum() >= 60
