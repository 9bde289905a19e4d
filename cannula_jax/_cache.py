r"""Compile once per machine: JAX's persistent compilation cache, and exported programs.

Two layers, both under one folder (default `$XDG_CACHE_HOME/cannula_jax`, else
`~/.cache/cannula_jax`; `CANNULA_JAX_CACHE_DIR` moves it, `CANNULA_JAX_CACHE=0` turns both
off):

- `jax/`: JAX's persistent compilation cache ([`enable_compilation_cache`][]). It removes
  XLA's compilation from a second process, not the Python tracing and lowering of the
  equinox/diffrax program, which is most of what is left of a second `cannula solve`.
- `exported/`: whole programs traced and lowered once with `jax.export` and serialised
  (`call_exported`, used by the `cannula` command). A second process deserialises the
  StableHLO instead of tracing.
  A program's file name is a hash of everything it was traced from: the name the caller
  gives it, what it closes over, the structure, shapes and dtypes of its arguments, the
  JAX configuration that shapes tracing, the versions of the JAX stack, and the contents
  of every source file of this package, so an edited or upgraded package never runs a
  stale program. Any failure (no `flatbuffers` to serialise with, an unreadable file, a
  program that cannot be exported) falls back to the ordinary path without a word.
- `compiled/`: the executable each exported program compiled to
  (`jax.experimental.serialize_executable`), named by the program's hash and
  [`machine_key`][] (the backend, XLA's flags, the host CPU). A second process loads and
  runs it: it neither lowers the exported program again nor looks it up in `jax/`, which
  took 0.24 s of a 3.07 s second `cannula solve` (medians, in turn against the code
  before; the load itself, 0.7--0.9 s on the paper robot, is XLA's parsing of the
  program). An unreadable or unloadable executable is compiled again from `exported/`;
  where one cannot be serialised, or loads but does not run, a `.none` file beside it
  sends later calls to JAX's cache instead.

Both caches are trusted code, as JAX's documentation warns for its own: do not point them
at a folder that others can write to.
"""

import contextlib
import hashlib
import importlib.util
import os
import pathlib
import sys
import tempfile

#: Environment variable: `0` (or `false`, `no`, `off`) turns the caches off.
ENV_SWITCH = "CANNULA_JAX_CACHE"
#: Environment variable: the cache folder (`jax/` and `exported/` go inside it).
ENV_DIR = "CANNULA_JAX_CACHE_DIR"
_OFF = ("0", "false", "no", "off")


def default_cache_dir() -> pathlib.Path:
    """`$CANNULA_JAX_CACHE_DIR`, else `$XDG_CACHE_HOME/cannula_jax`, else `~/.cache/cannula_jax`."""
    if os.environ.get(ENV_DIR):
        return pathlib.Path(os.environ[ENV_DIR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base).expanduser() / "cannula_jax"


def cache_disabled() -> bool:
    """Whether `CANNULA_JAX_CACHE` says the caches are off."""
    return os.environ.get(ENV_SWITCH, "").strip().lower() in _OFF


def enable_compilation_cache(path=None) -> pathlib.Path | None:
    r"""Turn on JAX's persistent compilation cache, so that a program compiles once per machine.

    This changes JAX's global configuration, which the library never does by itself: the
    `cannula` command, the notebooks and the tests call it; call it yourself at the top of
    a script, before the first compilation (a later call applies to later compilations).

    **Arguments:**

    - `path`: the cache folder (it wins over the environment). Default
      `$CANNULA_JAX_CACHE_DIR`, else `$XDG_CACHE_HOME/cannula_jax`, else
      `~/.cache/cannula_jax`. JAX's compiled programs go to its `jax/` subfolder (the
      `cannula` command also keeps the programs it exported in `exported/`).

    It sets `jax_compilation_cache_dir` to `path/jax`, and
    `jax_persistent_cache_min_compile_time_secs = 0` and
    `jax_persistent_cache_min_entry_size_bytes = -1` so that every program is kept, however
    quick to compile (the many small ones add up). With `CANNULA_JAX_CACHE=0` in the
    environment it does nothing and returns None. Delete the folder to empty the cache.

    **Returns:** the cache folder, or None when the cache is turned off.
    """
    if cache_disabled():
        return None
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    root = pathlib.Path(path).expanduser() if path is not None else default_cache_dir()
    directory = str(root / "jax")
    if jax.config.jax_compilation_cache_dir != directory:
        jax.config.update("jax_compilation_cache_dir", directory)
        # JAX opens its cache at the first compilation; forget one opened elsewhere.
        compilation_cache.reset_cache()
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return root


# --------------------------------------------------------------------------------------
# Exported programs

_SOURCE_HASH: str | None = None
# What shapes tracing besides the arguments (jax.config names).
_TRACE_CONFIG = (
    "jax_enable_x64",
    "jax_numpy_rank_promotion",
    "jax_numpy_dtype_promotion",
    "jax_default_matmul_precision",
)
_STACK = ("jax", "jaxlib", "equinox", "diffrax", "optimistix", "lineax", "numpy")


def source_hash() -> str:
    """SHA-256 of every `.py` file of this package (names and contents)."""
    global _SOURCE_HASH
    if _SOURCE_HASH is None:
        package = pathlib.Path(__file__).parent
        digest = hashlib.sha256()
        for file in sorted(package.rglob("*.py")):
            digest.update(str(file.relative_to(package)).encode())
            digest.update(file.read_bytes())
        _SOURCE_HASH = digest.hexdigest()
    return _SOURCE_HASH


def _versions() -> list:
    out = []
    for name in _STACK:
        module = sys.modules.get(name)
        if module is not None and hasattr(module, "__version__"):
            out.append((name, module.__version__))
            continue
        # Not imported (diffrax and optimistix are imported only where a program is
        # traced): the installed version, without importing it.
        version = None
        with contextlib.suppress(Exception):
            import importlib.metadata

            version = importlib.metadata.version(name)
        out.append((name, version))
    return out


def _dtype(x):
    import numpy as np

    return x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype


def program_key(name: str, static, args) -> str:
    """The hash that names an exported program (see the module docstring)."""
    import jax
    import numpy as np

    leaves, treedef = jax.tree.flatten(args)
    parts = [
        name,
        repr(static),
        str(treedef),
        [(tuple(np.shape(x)), str(_dtype(x))) for x in leaves],
        [(option, str(getattr(jax.config, option, None))) for option in _TRACE_CONFIG],
        jax.default_backend(),
        _versions(),
        source_hash(),
    ]
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:40]


def _write_atomically(path: pathlib.Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        os.replace(temporary, path)  # readers see the old file or the whole new one
    except BaseException:
        pathlib.Path(temporary).unlink(missing_ok=True)
        raise


def call_exported(fn, args, *, name: str, static, root):
    """`fn(*args)` through a program exported once per machine; None if that is not possible.

    **Arguments:**

    - `fn`: a function of arrays (`args`, a tuple of pytrees of arrays) returning a pytree of
      dicts, lists and tuples of arrays. It is traced only when no program is stored yet.
    - `name`: names the function (part of the key).
    - `static`: whatever `fn` closes over that shapes its program; its `repr` is part of
      the key, so it must show every value (equinox Modules and plain data do).
    - `root`: the cache folder (what [`enable_compilation_cache`][] returned); None: off.

    **Returns:** `fn(*args)` as computed by the stored executable of the stored program
    (each exported or compiled and stored first if there was none), or None if the cache
    is off or anything failed; the caller then computes `fn(*args)` the ordinary way.
    """
    if root is None or cache_disabled() or importlib.util.find_spec("flatbuffers") is None:
        return None  # (jax.export serialises with flatbuffers)
    try:
        import jax

        key = program_key(name, static, args)
        compiled_path = pathlib.Path(root) / "compiled" / f"{name}-{key}-{machine_key()}.xla"
        unserialisable = compiled_path.with_suffix(".none")
        compiled = _load_compiled(compiled_path)
        if compiled is not None:
            try:
                return compiled(*args)
            except Exception:
                # It loads but does not run: take JAX's cache from now on (a stored
                # executable that fails so would most likely fail again).
                compiled_path.unlink(missing_ok=True)
                with contextlib.suppress(Exception):
                    _write_atomically(unserialisable, b"")
        path = pathlib.Path(root) / "exported" / f"{name}-{key}.jaxexport"
        exported = None
        if path.exists():
            try:
                exported = jax.export.deserialize(bytearray(path.read_bytes()))
            except Exception:
                path.unlink(missing_ok=True)  # unreadable: export it again below
        if exported is None:
            exported = jax.export.export(jax.jit(fn))(*args)
            with contextlib.suppress(Exception):  # (a read-only cache still computes)
                _write_atomically(path, bytes(exported.serialize()))
        from ._compile import compiler_options

        program = jax.jit(exported.call, compiler_options=compiler_options()).lower(*args)
        if unserialisable.exists():
            return program.compile()(*args)  # from JAX's cache, as before `compiled/`
        # Compiled afresh, not fetched from JAX's cache: an executable that JAX's cache
        # loaded serialises without its kernels (jax 0.10.2: "Function ... not found" when
        # the stored one runs).
        with _without_jax_cache():
            compiled = program.compile()
        try:
            _store_compiled(compiled_path, compiled)
        except Exception:
            # Not every executable can be serialised: later calls take JAX's cache (the
            # next one compiles once more, through it).
            with contextlib.suppress(Exception):
                _write_atomically(unserialisable, b"")
        return compiled(*args)
    except Exception:
        return None


@contextlib.contextmanager
def _without_jax_cache():
    """JAX's persistent cache turned off (and back on) around what it wraps."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    directory = jax.config.jax_compilation_cache_dir
    if directory is None:
        yield
        return
    jax.config.update("jax_compilation_cache_dir", None)
    compilation_cache.reset_cache()  # (JAX decides once whether it uses its cache)
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", directory)
        compilation_cache.reset_cache()


def machine_key() -> str:
    """What a compiled executable depends on beyond its program: the backend and its
    version, the devices, XLA's flags (`XLA_FLAGS`, e.g. [`enable_loop_kernels`][]) and
    the host CPU's model and instruction set (XLA:CPU compiles for the host it runs on)."""
    import platform

    import jax

    cpu = platform.processor()
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as info:
            # The first core's model and flags (Linux; elsewhere the processor's name).
            first = {}
            for line in info:
                name = line.split(":", 1)[0].strip()
                if name in ("model name", "flags"):
                    first.setdefault(name, line.strip())
            if first:
                cpu = repr(sorted(first.items()))
    devices = jax.devices()
    parts = [
        jax.default_backend(),
        devices[0].client.platform_version,
        [d.device_kind for d in devices],
        os.environ.get("XLA_FLAGS", ""),
        cpu,
    ]
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:16]


def _store_compiled(path: pathlib.Path, compiled) -> None:
    import pickle

    from jax.experimental import serialize_executable

    _write_atomically(path, pickle.dumps(serialize_executable.serialize(compiled)))


def _load_compiled(path: pathlib.Path):
    """The executable stored at `path`, or None (none stored, or unreadable: then removed)."""
    if not path.exists():
        return None
    try:
        import pickle

        import jax
        from jax.experimental import serialize_executable

        # On the default device, as `jax.jit` compiled it (not on every local device).
        return serialize_executable.deserialize_and_load(
            *pickle.loads(path.read_bytes()), execution_devices=jax.devices()[:1]
        )
    except Exception:
        path.unlink(missing_ok=True)
        return None
