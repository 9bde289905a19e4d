r"""How the library's programs are compiled: XLA options chosen for the installed jaxlib.

A solve is a few hundred small fusions (per-tube scalars, 3-vectors and 3x3 frames), each
compiled to its own kernel. XLA's CPU backend has two code generators for them: the MLIR
fusion emitters, the default in the jaxlib that Python 3.11 installs (0.10), and the
classic elemental emitter, which `xla_cpu_use_fusion_emitters = False` selects. On such
kernels the classic one compiles much faster and runs as fast (measured on the paper robot,
2-core CPU, jax 0.10.2: `solve` traced and compiled in 4.4 s instead of 6.1 s, the warm
solve 0.61 ms instead of 0.65 ms, the same equilibrium to the last digit printed).
Later jaxlibs (0.12) have no such option; there the default is used.

On the CPU the programs are also compiled at LLVM optimisation level 1
(`xla_backend_optimization_level`; XLA's default is higher): a single solve's kernels are
too small for the further passes to matter, and those passes take a tenth of its compile. Measured
(paper robot, 2-core CPU, jax 0.10.2, in turn in fresh processes): XLA compiled `solve` in
3.32--3.51 s instead of 3.62--3.75 s, the warm solve 0.75--0.81 ms against 0.76--0.88 ms,
the same tips. [`solve_batch`][]'s lanes are long vectorised loops, where level 1 ran the
start table 3--5 % and the closing pass 10--14 % slower (one device, 4 096 actuations): it keeps
the default level (`jit(..., throughput=True)`).

**One kernel per loop, per program.** XLA:CPU runs a loop body kernel by kernel, and a
single solve's loops are over per-tube scalars: its 4 000 kernels of about 0.1 us each were
most of its time. [`one_kernel`][] compiles a computation as one kernel, with XLA:CPU's own
marks for that on a call of its own (what [`enable_loop_kernels`][] gets process-wide from a
flag, per computation and unbatched only). The library applies it to `solve`'s search, to
every undifferentiated sweep over the sections and to the tip Jacobian's pass (measured in
the README, *Loops as one kernel, per program*).

Every compiled entry point of the library goes through [`jit`][] below. A caller who wraps
library functions in a `jax.jit` of their own compiles that program with their own options:
pass `compiler_options=cj.compiler_options()` to get the same ones.
"""

import functools

import equinox as eqx

#: The options tried, in order of preference; each is kept only where the jaxlib knows it.
_PREFERRED = {"xla_cpu_use_fusion_emitters": False}
#: Added on the CPU backend for latency-bound programs (everything but the batched lanes).
_LATENCY = {"xla_backend_optimization_level": 1}


@functools.cache
def compiler_options(throughput: bool = False) -> dict:
    """The XLA compiler options the library compiles its programs with.

    **Arguments:**

    - `throughput`: the options of [`solve_batch`][]'s program (long loops over many
      lanes) instead of those of single solves, Jacobians and the loops around them.

    **Returns:** a dict for `jax.jit(..., compiler_options=...)`: the classic CPU emitter
    (`{"xla_cpu_use_fusion_emitters": False}`) where the installed jaxlib has that option,
    and on the CPU, unless `throughput`, LLVM optimisation level 1
    (`"xla_backend_optimization_level": 1`); `{}` where the jaxlib knows neither. An
    optimisation level that `XLA_FLAGS` names (`--xla_backend_optimization_level=N`) is
    left to apply: a compile option would override it. Decided once per process (XLA reads
    `XLA_FLAGS` once too), by compiling a one-element program with them (a jaxlib that
    does not know an option refuses it at compile time; then each is tried alone).
    """
    import os

    import jax

    wanted = dict(_PREFERRED)
    level_given = _flag_values(os.environ.get("XLA_FLAGS", ""), "xla_backend_optimization_level")
    if not throughput and jax.default_backend() == "cpu" and not level_given:
        wanted.update(_LATENCY)
    # One probe for all of them where the jaxlib takes them (each costs a compile, about
    # 50 ms on a 2-core machine, on every command-line call).
    if _accepts(wanted):
        return wanted
    return {name: value for name, value in wanted.items() if _accepts({name: value})}


#: The options a probe compiled with, as (name, value) pairs.
_ACCEPTED: set = set()


def _accepts(options: dict) -> bool:
    """Whether this jaxlib compiles a program with `options` (known from an earlier probe
    with all of them, or by a probe now)."""
    import jax
    import numpy as np

    items = set(options.items())
    if items <= _ACCEPTED:
        return True
    try:
        probe = jax.jit(lambda x: x + 1, compiler_options=options)
        # A NumPy argument: `jnp.zeros` would be a second program to compile.
        jax.block_until_ready(probe(np.zeros((), np.int32)))
    except Exception:  # "No such compile option": this jaxlib has no such knob
        return False
    _ACCEPTED.update(items)
    return True


#: The XLA:CPU backend option behind [`enable_loop_kernels`][].
LOOP_KERNEL_OPTION = "xla_cpu_small_while_loop_byte_threshold"


def enable_loop_kernels(byte_threshold: int = 1_000_000, *, one_core: bool = False) -> bool:
    r"""Let XLA:CPU compile every loop that moves fewer than `byte_threshold` bytes per
    iteration as one kernel: for the lowest latency of single solves, tip Jacobians and
    anything that loops over them (inverse kinematics, calibration).

    XLA:CPU otherwise runs a loop body as a sequence of small kernels ("thunks"), one
    call each per Runge--Kutta stage, and where a body holds a buffer over 512 bytes, as a
    dataflow graph whose thunks it hands between the threads of its pool. A single solve is
    mostly such loops over per-tube scalars and 3x3 frames, so that overhead is most of
    its time: measured on this project's 2-core VM (jax 0.10.2), the paper case's warm
    solve takes 0.5--0.8 ms instead of 1.0--1.2 ms and its tip Jacobian 0.7 ms instead of
    1.4 ms (see the README's *Speed* section). Batches (`solve_batch`, whose loops run over
    many lanes and move more than that per iteration) are unchanged, and so are the
    answers, to round-off.

    It is a process-wide XLA flag (`--xla_backend_extra_options=
    xla_cpu_small_while_loop_byte_threshold=N` in `XLA_FLAGS`), read once, when JAX's
    backend starts: call this first thing, before any JAX computation. It also applies to
    your own programs in the process (compiling loops as kernels lengthens their compile
    by a little). The library never calls it itself.

    **One core.** With `one_core=True` the process is also pinned to one CPU core (the last
    one it may run on; `os.sched_setaffinity`, Linux only), and so are the threads JAX
    starts after it, and XLA's thread pool gets one thread (`NPROC=1`, unless `NPROC` is
    set already). XLA:CPU still hands kernels between threads outside the loops (and inside
    the search over starts); on one core such a hand-off is cheap, where waking a thread on
    another core of a VM costs tens of microseconds. Measured on this project's 2-core VM:
    the paper case's warm solve takes 0.26--0.32 ms instead of 0.58--0.69 ms with the
    kernels alone (see the README's *Speed* section). It is how a
    latency-bound control loop is usually run, and how the C++ codes of the field are
    timed (one core); it halves what `solve_batch` can do (one core for every XLA device),
    so use it in processes that solve one configuration at a time, with one XLA host device
    (it warns where `XLA_FLAGS` asks for more: on one core they cost more than pinning
    saves). Where the platform cannot pin threads it warns and only sets the flag.

    **Returns:** True if the flag is set for this process; False, with a warning, where
    JAX's backend is already running, or where `XLA_FLAGS` already has
    `--xla_backend_extra_options` of its own (XLA reads one; yours is left as it is).
    Nothing is pinned where it returns False.
    """
    import os
    import warnings

    from jax._src import xla_bridge

    if isinstance(byte_threshold, bool) or not isinstance(byte_threshold, int):
        raise TypeError(
            f"enable_loop_kernels: `byte_threshold` must be an int; got {byte_threshold!r}."
        )
    if not isinstance(one_core, bool):
        raise TypeError(f"enable_loop_kernels: `one_core` must be a bool; got {one_core!r}.")
    if byte_threshold < 0:
        raise ValueError(
            f"enable_loop_kernels: `byte_threshold` must be >= 0 (0 turns the kernels off); "
            f"got {byte_threshold}."
        )
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = f"{LOOP_KERNEL_OPTION}={byte_threshold}"
    # The backend options already given: `--xla_backend_extra_options=k=v,k=v`.
    extra = _flag_values(flags, "xla_backend_extra_options")
    given = [option for value in extra for option in value.split(",")]
    if xla_bridge.backends_are_initialized():
        warnings.warn(
            "enable_loop_kernels: JAX's backend is already running, and XLA reads XLA_FLAGS "
            "only when it starts; nothing changed. Call it before the first JAX computation "
            "(first thing in the script).",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    if extra and wanted not in given:
        warnings.warn(
            "enable_loop_kernels: XLA_FLAGS already has --xla_backend_extra_options "
            f"({flags!r}); it is left as it is. Add {wanted} to it yourself.",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    if not extra:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_extra_options={wanted}".strip()
    if one_core:
        _pin_to_one_core()
    return True


def _flag_values(flags: str, name: str) -> list[str]:
    """The values of every `--name=value` in an `XLA_FLAGS` string, in order."""
    prefix = f"--{name}="
    return [flag[len(prefix) :] for flag in flags.split() if flag.startswith(prefix)]


def _host_devices(flags: str) -> int:
    """The host device count that `XLA_FLAGS` asks for (1 if it does not)."""
    values = _flag_values(flags, "xla_force_host_platform_device_count")
    try:
        return int(values[-1]) if values else 1
    except ValueError:
        return 1


def _pin_to_one_core() -> None:
    """Pin every thread of the process (and those started from now on: JAX's, when its
    backend starts) to the last core the calling thread may run on."""
    import os
    import warnings

    if not (hasattr(os, "sched_getaffinity") and hasattr(os, "sched_setaffinity")):
        warnings.warn(
            "enable_loop_kernels: this platform cannot pin threads to a core "
            "(os.sched_setaffinity is Linux-only); one_core=True is ignored.",
            RuntimeWarning,
            stacklevel=3,
        )
        return
    devices = _host_devices(os.environ.get("XLA_FLAGS", ""))
    if devices > 1:
        # Measured (paper case, warm solve): 0.40-0.69 ms with two host devices on the one
        # core, 0.28-0.31 ms with one.
        warnings.warn(
            f"enable_loop_kernels: XLA_FLAGS asks for {devices} host devices "
            "(--xla_force_host_platform_device_count); on one core they make a solve slower "
            "than one device does. Leave that flag out of a process with one_core=True.",
            RuntimeWarning,
            stacklevel=3,
        )
    core = {max(os.sched_getaffinity(0))}
    # Every thread there is (NumPy's BLAS pool, started at import), then this one, whose
    # affinity the threads started from now on (JAX's) inherit.
    tasks = "/proc/self/task"
    for tid in os.listdir(tasks) if os.path.isdir(tasks) else []:
        try:
            os.sched_setaffinity(int(tid), core)
        except OSError:  # a thread that has just ended
            pass
    os.sched_setaffinity(0, core)
    # XLA sizes its CPU thread pool from NPROC where set: one thread for the one core.
    # Measured (paper case, warm solve, 3 processes each): 0.26-0.28 ms with it, 0.30-0.46
    # ms without.
    os.environ.setdefault("NPROC", "1")


def jit(fun=None, *, throughput: bool = False):
    """`eqx.filter_jit(fun)`, compiled with [`compiler_options`][]`(throughput)` when called
    at the top level (JAX takes compiler options only there: under a caller's `jit`, `vmap`
    or `grad` the program is the caller's, compiled with the caller's options). The options
    are decided at the first call, so importing the library neither starts JAX's backend
    nor compiles anything.

    The same partition as `eqx.filter_jit` (arrays traced, every other leaf static and
    hashed), and like it the call returns once the program has run, with a leaner dispatch
    at the top level: one flatten of the arguments, a dict lookup on their structure and
    static leaves, and then `jax.jit`'s own C++ dispatch of the array leaves (one `jax.jit`
    per structure and static leaves, whose non-array outputs are recorded at its trace; see
    `_Program`). `eqx.filter_jit`'s Python-side partitioning and recombination took about
    0.1 ms of every call of a warm `solve` (measured on the paper robot: 536 us against 432
    us for `jax.jit` of the same program, of which the program itself took 390 us).
    """
    import jax

    if fun is None:
        return functools.partial(jit, throughput=throughput)
    plain = eqx.filter_jit(fun)
    programs: dict = {}

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        leaves, structure = jax.tree_util.tree_flatten((args, kwargs))
        static, dynamic = [], []
        for i, leaf in enumerate(leaves):
            if isinstance(leaf, jax.core.Tracer):
                # Under a caller's transformation: the caller's program, inlined.
                return plain(*args, **kwargs)
            if eqx.is_array(leaf):
                dynamic.append(leaf)
            else:
                static.append((i, leaf))
        key = (structure, tuple(static))
        try:
            program = programs.get(key)
        except TypeError:  # an unhashable static leaf: equinox's path says what is wrong
            return plain(*args, **kwargs)
        if program is None:
            program = programs[key] = _Program(fun, structure, static, throughput)
        if program.varies:
            return plain(*args, **kwargs)
        try:
            return program(dynamic)
        except ValueError as error:
            # Under a caller's trace that passed no traced arguments (a closure): nested.
            if "compiler_options" not in str(error):
                raise
            return plain(*args, **kwargs)

    return wrapper


class _Program:
    """The programs of a [`jit`][] function for one structure and one set of static leaves:
    a `jax.jit` of the array leaves, which compiles one program per shape and dtype, and
    the non-array leaves of the output, recorded at the trace. Where two traces give
    different ones (an output that depends on a shape), `varies` sends every later call
    through `eqx.filter_jit`."""

    def __init__(self, fun, structure, static, throughput):
        import jax

        self.output = None  # (structure, [(index, static leaf)], count) from the trace
        self.varies = False
        self.throughput = throughput
        count = structure.num_leaves
        given = dict(static)

        @functools.wraps(fun)
        def flat(dynamic):
            leaves, it = [None] * count, iter(dynamic)
            for i in range(count):
                leaves[i] = given[i] if i in given else next(it)
            args, kwargs = jax.tree_util.tree_unflatten(structure, leaves)
            out_leaves, out_structure = jax.tree_util.tree_flatten(fun(*args, **kwargs))
            kept = [(i, v) for i, v in enumerate(out_leaves) if not eqx.is_array(v)]
            output = (out_structure, kept, len(out_leaves))
            if self.output is not None and not _same(self.output, output):
                self.varies = True
            self.output = output
            return [v for v in out_leaves if eqx.is_array(v)]

        options = compiler_options(throughput)
        self.jitted = jax.jit(flat, compiler_options=options) if options else jax.jit(flat)

    def __call__(self, dynamic):
        import jax

        arrays = self.jitted(dynamic)
        # Waited for, as `eqx.filter_jit` does: a caller that goes on dispatching (the
        # chunks of `solve_batch`) would otherwise have several multi-device programs in
        # flight on XLA:CPU's small thread pool, whose collectives then wait for each other
        # (seen: an all-gather's 40 s rendezvous timeout aborting the process, 1e5 actuations
        # of the four-tube robot on two devices), and a progress bar would run ahead of the
        # work. On one device the outputs of an execution are ready together, so one is
        # enough (a dozen microseconds less per `solve` than all of them); the batched
        # programs (`throughput`), which run over several devices, wait for every output.
        if self.throughput:
            jax.block_until_ready(arrays)
        elif arrays:
            jax.block_until_ready(arrays[0])
        structure, kept, count = self.output
        if not kept:
            return jax.tree_util.tree_unflatten(structure, arrays)
        leaves, it, given = [None] * count, iter(arrays), dict(kept)
        for i in range(count):
            leaves[i] = given[i] if i in given else next(it)
        return jax.tree_util.tree_unflatten(structure, leaves)


def _same(a, b) -> bool:
    try:
        return bool(a == b)
    except Exception:  # static outputs without a plain equality
        return False


def _as_operands(fn, *args):
    """`fn(*args)` as a function of explicit operands, its closure included (batched values
    in it too, for `custom_vmap`): `(closed, operands, evaluate, out_leaves, out_tree)`,
    with `evaluate(*operands)` the flat outputs of `fn(*args)`."""
    import jax
    from jax.extend.core import ClosedJaxpr, jaxpr_as_fun

    closed, shapes = jax.make_jaxpr(fn, return_shape=True)(*args)
    leaves = jax.tree.leaves(args)
    out_leaves, out_tree = jax.tree.flatten(shapes)
    count = len(leaves)

    def evaluate(*ops):
        return tuple(jaxpr_as_fun(ClosedJaxpr(closed.jaxpr, list(ops[count:])))(*ops[:count]))

    return closed, [*leaves, *closed.consts], evaluate, out_leaves, out_tree


def computed_once(fn, *args):
    r"""`fn(*args)` (a pytree of arrays), computed where XLA:CPU stores each output once.

    XLA's CPU fusion puts an elementwise producer into every consumer fusion and, inside
    a fusion, recomputes it at every index that is read: a value read at its neighbours
    (a grid's local minima), by several reductions (repeated argmin), or by every later
    stage of a Runge--Kutta step over many lanes is recomputed each time, transcendental
    functions and all. `optimization_barrier` does not stop this on CPU (the barrier is
    expanded away before fusion), but a computation of its own does: `fn` runs in the
    taken branch of a `lax.cond` whose predicate XLA cannot fold (it is true for every bit
    pattern of the first operand's first element; the other branch, never taken, gives
    NaN). The branch's outputs are written once, into the conditional's own buffers. With
    `fn` the identity, a value computed outside is stored by one copy.

    **Under `vmap`** the branch is batched as a whole (`jax.custom_batching.custom_vmap`):
    one conditional for all lanes, with `fn` vmapped inside it. `vmap` of a `lax.cond`
    whose predicate is batched runs both branches and selects between them, per output:
    the loop boundary this replaces (a one-trip `while_loop`) had that predicate, and its
    selects and copies were a third of a Newton step over 256 lanes. Measured on the
    paper robot's Newton step, 256 vmapped lanes on one core: 9.0 -> 5.8 us per lane
    (the loop -> this), the same iterates to 1.1e-16.

    `fn`'s closure (batched values included) is passed to the branch as operands
    (`jax.make_jaxpr`), so `custom_vmap` sees every batched input. Not for reverse-mode
    autodiff: the library calls it in passes that are not differentiated.
    """
    import jax
    import jax.numpy as jnp

    closed, operands, evaluate, out_leaves, out_tree = _as_operands(fn, *args)

    sized = [i for i, v in enumerate(operands) if jnp.size(v) > 0]
    if not sized:
        return fn(*args)
    first = sized[0]

    def branch(ops, run, shapes):
        head = jnp.ravel(ops[first])[0]
        if jnp.issubdtype(head.dtype, jnp.floating):
            bits = jax.lax.bitcast_convert_type(head, jnp.dtype(f"int{8 * head.dtype.itemsize}"))
        else:
            bits = head.astype(jnp.int32)
        taken = (bits | 1) != 0  # always true; XLA cannot tell

        def never():
            return tuple(
                jnp.full(shape, jnp.nan if jnp.issubdtype(dtype, jnp.inexact) else 0, dtype)
                for shape, dtype in shapes
            )

        return jax.lax.cond(taken, lambda: run(*ops), never)

    plain = [(v.shape, v.dtype) for v in out_leaves]
    once = jax.custom_batching.custom_vmap(lambda *ops: branch(ops, evaluate, plain))

    @once.def_vmap
    def _rule(axis_size, in_batched, *ops):
        axes = [0 if b else None for b in in_batched]
        wide = [((axis_size,) + shape, dtype) for shape, dtype in plain]
        out = branch(ops, lambda *q: jax.vmap(evaluate, in_axes=axes)(*q), wide)
        return out, tuple(True for _ in out)

    return jax.tree.unflatten(out_tree, list(once(*operands)))


#: The jaxlib releases on which [`one_kernel`][] is known to compile (tested here): on
#: others it leaves the computation as it is.
_ONE_KERNEL_JAXLIBS = ("0.10.",)
#: The environment variable that turns [`one_kernel`][] off (`0`).
ONE_KERNEL_VARIABLE = "CANNULA_JAX_ONE_KERNEL"


@functools.cache
def _one_kernel_possible() -> bool:
    """Whether [`one_kernel`][] tags its calls: the CPU backend of a jaxlib of
    `_ONE_KERNEL_JAXLIBS`, unless `CANNULA_JAX_ONE_KERNEL=0` (decided once per process)."""
    import os

    import jax
    import jaxlib

    if os.environ.get(ONE_KERNEL_VARIABLE, "1").strip() in ("0", "false", "False", "no"):
        return False
    version = getattr(jaxlib, "__version__", "")
    return version.startswith(_ONE_KERNEL_JAXLIBS) and jax.default_backend() == "cpu"


#: Primitives that XLA:CPU's kernel emitter cannot put inside one kernel: calls into the
#: runtime or a library (callbacks, FFI, LAPACK's factorisations, matrix products, which
#: XLA hands to a library, as fusions this emitter lacks) and sorts. A computation
#: with one stays as it is (e.g. diffrax's adaptive solves, which check their steps by
#: callbacks: "Symbols not found: __xla_cpu_runtime_HandleFfiCall").
_NOT_IN_ONE_KERNEL = frozenset(
    "lu lu_pivots_to_permutation cholesky cholesky_update eig eigh eigh_jacobi qr geqrf "
    "geqp3 householder_product orgqr svd schur hessenberg tridiagonal tridiagonal_solve "
    "triangular_solve top_k dot_general conv_general_dilated fft searchsorted".split()
)
_NOT_IN_ONE_KERNEL_PARTS = ("callback", "ffi", "custom_call", "sort", "scatter")
#: How many `one_kernel` traces are open: one inside another is traced as it is (its
#: computation is part of the outer kernel already).
_OPEN = [0]


def _emittable(jaxpr) -> bool:
    """Whether no equation of `jaxpr` (or of a jaxpr in its parameters) is one of the
    primitives above."""
    from jax.extend.core import ClosedJaxpr, Jaxpr

    def inner(value):
        if isinstance(value, ClosedJaxpr):
            yield value.jaxpr
        elif isinstance(value, Jaxpr):
            yield value
        elif isinstance(value, (tuple, list)):
            for item in value:
                yield from inner(item)

    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in _NOT_IN_ONE_KERNEL or any(part in name for part in _NOT_IN_ONE_KERNEL_PARTS):
            return False
        for value in eqn.params.values():
            if not all(_emittable(sub) for sub in inner(value)):
                return False
    return True


def one_kernel(fn, *args):
    r"""`fn(*args)` (a pytree of arrays), compiled by XLA:CPU as **one kernel**.

    XLA:CPU runs a loop body kernel by kernel ("thunks"): a Runge--Kutta step of a single
    solve is about fifty kernels over per-tube scalars, each costing about 0.1 us to
    launch, more than its arithmetic. XLA's own fix, a loop emitted as one kernel (a call
    marked `xla_cpu_small_call`), is applied only to loops that move under a kilobyte per
    iteration unless a process-wide flag raises that ([`enable_loop_kernels`][]). Here the
    call is made and marked per computation: `fn` becomes a nested `jit` whose call
    carries the frontend attributes `xla_cpu_small_call="true"` and `inlineable="false"`.

    **One operand, one result.** The call takes every input (`args` and `fn`'s closure)
    packed into one vector of the default float dtype and returns its outputs packed the
    same way (integers as the bits of an integer of that width, so every value round-trips
    exactly). XLA:CPU's emitter of such calls
    (jaxlib 0.10) aborts the process (`Check failed: ... All or none of the slices should
    have an explicit index`) on a call whose operands include one buffer twice, or
    overlapping parts of one, as a nested `jit` of the loop's many inputs did; one packed
    operand cannot.

    **Where.** Only unbatched: under `vmap` (`jax.custom_batching.custom_vmap`) `fn` is
    vmapped as it is, since over many lanes the kernel-per-fusion program is faster (one
    kernel ran [`solve_batch`][]'s paper-robot batch at 30 383 /s instead of 46 165 /s) and
    batched reductions are fusions this emitter lacks. Its derivatives (forward and reverse
    mode) are those of `fn` as it is, kernel per fusion. Only on
    the CPU backend of the jaxlibs in `_ONE_KERNEL_JAXLIBS` (others have their own loop
    emitters or none), and not where the environment variable `CANNULA_JAX_ONE_KERNEL` is `0`;
    elsewhere it is `fn(*args)`.
    """
    if _OPEN[0] or not _one_kernel_possible():
        return fn(*args)
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.experimental.xla_metadata import set_xla_metadata

    _OPEN[0] += 1
    try:
        closed, operands, evaluate, out_leaves, out_tree = _as_operands(fn, *args)
    finally:
        _OPEN[0] -= 1
    if not _emittable(closed.jaxpr):
        # Traced again, so that a `one_kernel` inside `fn` makes its own kernel.
        return fn(*args)
    operands = [jnp.asarray(v) for v in operands]

    dtype = jnp.result_type(float)
    kinds = [(v.shape, v.dtype) for v in operands]
    results = [(v.shape, v.dtype) for v in out_leaves]

    # Integers travel as the bits of an integer of the float's width, so that every value
    # round-trips exactly (a float32 holds integers only up to 2^24); booleans as 0 and 1.
    same_width = jnp.dtype(f"int{8 * jnp.dtype(dtype).itemsize}")

    def pack(values):
        parts = []
        for v in values:
            v = jnp.ravel(v)
            if jnp.issubdtype(v.dtype, jnp.integer):
                v = jax.lax.bitcast_convert_type(v.astype(same_width), dtype)
            parts.append(v.astype(dtype))
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), dtype)

    def unpack(flat, kinds):
        parts, at = [], 0
        for shape, kind in kinds:
            size = int(np.prod(shape, dtype=int))
            v = flat[at : at + size].reshape(shape)
            if jnp.issubdtype(kind, jnp.integer):
                v = jax.lax.bitcast_convert_type(v, same_width)
            parts.append(v.astype(kind))
            at += size
        return parts

    @jax.jit
    def called(flat):
        return pack(evaluate(*unpack(flat, kinds)))

    def tagged(*ops):
        out = set_xla_metadata(called(pack(ops)), xla_cpu_small_call="true", inlineable="false")
        return tuple(unpack(out, results))

    once = jax.custom_batching.custom_vmap(tagged)

    @once.def_vmap
    def _rule(axis_size, in_batched, *ops):
        del axis_size
        axes = [0 if b else None for b in in_batched]
        out = jax.vmap(evaluate, in_axes=axes)(*ops)
        return out, tuple(True for _ in out)

    # Derivatives are those of `fn` as it is (`custom_vmap` has no reverse mode).
    kernel = jax.custom_jvp(once)
    kernel.defjvp(lambda primals, tangents: jax.jvp(evaluate, primals, tangents))
    return jax.tree.unflatten(out_tree, list(kernel(*operands)))
