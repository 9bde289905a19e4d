"""The compilation cache: where `enable_compilation_cache` puts it, the exported programs and
their stored executables.

The CLI's use of it (a second `cannula solve` gives the same JSON) is in `test_cli.py`.
"""

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cannula_jax import _cache
from cannula_jax._cache import call_exported

ENV_SCRIPT = r"""
import json, os, pathlib, sys
import jax, jax.numpy as jnp
import cannula_jax as cj

tmp = pathlib.Path(sys.argv[1])
def state(root):
    return {
        "root": None if root is None else str(root),
        "dir": jax.config.jax_compilation_cache_dir,
        "min_time": jax.config.jax_persistent_cache_min_compile_time_secs,
        "min_size": jax.config.jax_persistent_cache_min_entry_size_bytes,
    }
out = {"before": state(None)}
for name in ("CANNULA_JAX_CACHE_DIR", "CANNULA_JAX_CACHE", "XDG_CACHE_HOME"):
    os.environ.pop(name, None)
os.environ["HOME"] = str(tmp / "home")
out["home"] = state(cj.enable_compilation_cache())
os.environ["XDG_CACHE_HOME"] = str(tmp / "xdg")
out["xdg"] = state(cj.enable_compilation_cache())
os.environ["CANNULA_JAX_CACHE_DIR"] = str(tmp / "moved")
out["moved"] = state(cj.enable_compilation_cache())
out["explicit"] = state(cj.enable_compilation_cache(tmp / "explicit"))
os.environ["CANNULA_JAX_CACHE"] = "0"
out["off"] = state(cj.enable_compilation_cache())
del os.environ["CANNULA_JAX_CACHE"]
out["moved_again"] = state(cj.enable_compilation_cache())
jax.block_until_ready(jax.jit(lambda x: 2 * x + 1)(jnp.arange(3.0)))
out["files"] = sorted(os.listdir(tmp / "moved" / "jax"))
print(json.dumps(out))
"""


def test_enable_compilation_cache_follows_the_environment(tmp_path):
    # In a fresh process: the test process has its own cache turned on (conftest).
    env = {k: v for k, v in os.environ.items() if not k.startswith("CANNULA_JAX_CACHE")}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    run = subprocess.run(
        [sys.executable, "-c", ENV_SCRIPT, str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["before"]["dir"] is None  # importing cannula_jax changes nothing
    expected = {
        "home": tmp_path / "home" / ".cache" / "cannula_jax",
        "xdg": tmp_path / "xdg" / "cannula_jax",
        "moved": tmp_path / "moved",
        "explicit": tmp_path / "explicit",  # an explicit path beats the environment
        "moved_again": tmp_path / "moved",
    }
    for case, root in expected.items():
        assert out[case] == {
            "root": str(root),
            "dir": str(root / "jax"),
            "min_time": 0.0,
            "min_size": -1,
        }, case
    # CANNULA_JAX_CACHE=0: nothing turned on, nothing changed.
    assert out["off"] == dict(out["explicit"], root=None)
    assert any(name.endswith("-cache") for name in out["files"]), out["files"]


def _programs(root: pathlib.Path, layer: str = "exported") -> list:
    return sorted((root / layer).glob("*.jaxexport" if layer == "exported" else "*.xla"))


def test_exported_program_is_stored_reused_and_replaced_when_unreadable(tmp_path, monkeypatch):
    pytest.importorskip("flatbuffers")  # jax.export serialises with it
    exports, compiles = [], []
    export = jax.export.export
    store = _cache._store_compiled

    def counting_export(*args, **kwargs):
        exports.append(1)  # (in one process JAX's own caches would hide a second trace)
        return export(*args, **kwargs)

    def counting_store(*args):
        compiles.append(1)  # an executable compiled (or fetched from JAX's cache) anew
        return store(*args)

    monkeypatch.setattr(jax.export, "export", counting_export)
    monkeypatch.setattr(_cache, "_store_compiled", counting_store)

    def fn(x, yz):
        return {"sum": x + yz[0] * yz[1], "more": (x * yz[1], jnp.sin(x))}

    args = (jnp.arange(3.0), (jnp.ones(3), np.float64(2.0)))
    expected = jax.tree.map(np.asarray, fn(*args))

    def call(static="v1", root=tmp_path):
        out = call_exported(fn, args, name="test", static=static, root=root)
        if out is not None:
            jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, out), expected)
        return out

    assert call() is not None
    assert (len(exports), len(compiles)) == (1, 1)
    assert len(_programs(tmp_path)) == 1 and len(_programs(tmp_path, "compiled")) == 1
    assert call() is not None
    # The stored executable ran: no new export, nothing compiled again.
    assert (len(exports), len(compiles)) == (1, 1)
    # An unreadable executable is replaced, silently, from the stored program (no export).
    (executable,) = _programs(tmp_path, "compiled")
    executable.write_bytes(b"not an executable")
    assert call() is not None
    assert (len(exports), len(compiles)) == (1, 2)
    assert executable.read_bytes() != b"not an executable"
    # Without it, an unreadable program is replaced by a fresh export.
    executable.unlink()
    (program,) = _programs(tmp_path)
    program.write_bytes(b"not a program")
    assert call() is not None
    assert (len(exports), len(compiles)) == (2, 3)
    jax.export.deserialize(bytearray(program.read_bytes()))
    # What the function closes over, and the package's source, are part of the key.
    call(static="v2")
    monkeypatch.setattr(_cache, "_SOURCE_HASH", "edited")
    call()
    assert len(exports) == 4 and len(_programs(tmp_path)) == 3
    assert len(_programs(tmp_path, "compiled")) == 3
    # So are the machine and XLA's flags (an executable is compiled for its host).
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " ")
    call()
    assert (len(exports), len(_programs(tmp_path, "compiled"))) == (4, 4)

    # An executable that cannot be serialised leaves a mark: later calls take JAX's cache.
    def unserialisable(*args):
        compiles.append(1)
        raise ValueError("cannot serialise")

    monkeypatch.setattr(_cache, "_store_compiled", unserialisable)
    before = len(compiles)
    call(static="v3")
    assert len(compiles) == before + 1 and len(list((tmp_path / "compiled").glob("*.none"))) == 1
    assert call(static="v3") is not None
    assert len(compiles) == before + 1  # no second attempt
    # One that loads but does not run is dropped for JAX's cache, with the same result.
    monkeypatch.setattr(_cache, "_store_compiled", counting_store)
    call(static="v4")
    marks = set((tmp_path / "compiled").glob("*.none"))

    def broken(*args):
        raise RuntimeError("does not run")

    load = _cache._load_compiled
    monkeypatch.setattr(_cache, "_load_compiled", lambda path: broken if path.exists() else None)
    assert call(static="v4") is not None
    assert len(set((tmp_path / "compiled").glob("*.none")) - marks) == 1
    monkeypatch.setattr(_cache, "_load_compiled", load)
    # Turned off: the caller computes the ordinary way.
    assert call(root=None) is None
    monkeypatch.setenv("CANNULA_JAX_CACHE", "0")
    assert call() is None and len(exports) == 6


IMPORT_SCRIPT = r"""
import sys
import cannula_jax, cannula_jax._cli
print(sorted(m for m in ("diffrax", "optimistix", "lineax") if m in sys.modules))
cannula_jax.FixedSteps(), cannula_jax.Adaptive()
print(sorted(m for m in ("diffrax", "optimistix", "lineax") if m in sys.modules))
"""


def test_importing_the_package_leaves_diffrax_and_optimistix_for_later():
    # The command's second call runs a stored executable: it never needs them.
    run = subprocess.run(
        [sys.executable, "-c", IMPORT_SCRIPT], capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.split("\n")[:2] == ["[]", "[]"]


def test_a_program_that_cannot_be_exported_falls_back(tmp_path):
    def fn(x):
        jax.debug.callback(lambda v: None, x)  # host callbacks cannot be exported
        return x + 1

    assert call_exported(fn, (jnp.ones(2),), name="callback", static=None, root=tmp_path) is None
