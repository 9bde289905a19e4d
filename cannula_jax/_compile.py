r"""How the library's programs are compiled: XLA options chosen for the installed jaxlib.

A solve is a few hundred small fusions (per-tube scalars, 3-vectors and 3x3 frames), each
compiled to its own kernel. XLA's CPU backend has two code generators for them: the MLIR
fusion emitters, the default in the jaxlib that Python 3.11 installs (0.10), and the
classic elemental emitter, which `xla_cpu_use_fusion_emitters = False` selects. On such
kernels the classic one compiles much faster and runs as fast (measured on the paper robot,
2-core CPU, jax 0.10.2: `solve` traced and compiled in 4.4 s instead of 6.1 s, the warm
solve 0.61 ms instead of 0.65 ms, the same equilibrium to the last digit printed).
Later jaxlibs (0.12) have no such option; there the default is used.

Every compiled entry point of the library goes through [`jit`][] below. A caller who wraps
library functions in a `jax.jit` of their own compiles that program with their own options:
pass `compiler_options=cj.compiler_options()` to get the same ones.
"""

import functools

import equinox as eqx

#: The options tried, in order of preference; each is kept only where the jaxlib knows it.
_PREFERRED = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def compiler_options() -> dict:
    """The XLA compiler options the library compiles its programs with.

    **Returns:** a dict for `jax.jit(..., compiler_options=...)`: the classic CPU emitter
    (`{"xla_cpu_use_fusion_emitters": False}`) where the installed jaxlib has that option,
    else `{}`. Decided once per process, by compiling a one-element program with it (a
    jaxlib that does not know an option refuses it at compile time).
    """
    import jax
    import jax.numpy as jnp

    options = {}
    for name, value in _PREFERRED.items():
        try:
            probe = jax.jit(lambda x: x + 1, compiler_options={name: value})
            jax.block_until_ready(probe(jnp.zeros((), jnp.int32)))
        except Exception:  # "No such compile option": this jaxlib has no such knob
            continue
        options[name] = value
    return options


def jit(fun):
    """`eqx.filter_jit(fun)`, compiled with [`compiler_options`][] when called at the top
    level (JAX takes compiler options only there: under a caller's `jit`, `vmap` or `grad`
    the program is the caller's, compiled with the caller's options). The options are
    decided at the first call, so importing the library neither starts JAX's backend nor
    compiles anything."""
    import jax

    plain = eqx.filter_jit(fun)
    tuned = None

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        nonlocal tuned
        if any(isinstance(v, jax.core.Tracer) for v in jax.tree.leaves((args, kwargs))):
            return plain(*args, **kwargs)
        if tuned is None:
            options = compiler_options()
            tuned = eqx.filter_jit(fun, compiler_options=options) if options else plain
        try:
            return tuned(*args, **kwargs)
        except ValueError as error:
            # Under a caller's trace that passed no traced arguments (a closure): nested.
            if "compiler_options" not in str(error):
                raise
            return plain(*args, **kwargs)

    return wrapper


def computed_once(x):
    """`x`, stored once where it is computed.

    XLA's CPU fusion puts an elementwise producer into every consumer fusion and, inside
    a fusion, recomputes it at every index that is read: a value read at its neighbours
    (a grid's local minima) or by several reductions (repeated argmin) is recomputed each
    time, transcendental functions and all. `optimization_barrier` does not stop this on
    CPU (the barrier is expanded away before fusion), but a loop boundary does: `x` leaves
    through a one-trip `while_loop`, whose trip count XLA cannot fold (it starts from a
    runtime value: one trip, or none where `x` starts with NaN, which then gives NaN).
    Under `vmap` it is one loop for the whole batch. Measured on the start table of
    `_guess` (its two uses in `lumped_minima`, with the picks by argmin; 2 000 actuations
    vmapped, one core): 71 -> 42 us per actuation (paper robot), 255 -> 93 us (four tubes).
    """
    import jax
    import jax.numpy as jnp

    start = jnp.isnan(jnp.ravel(x)[0]).astype(jnp.int32)

    def body(carry):
        trips, _ = carry
        return trips + 1, x

    return jax.lax.while_loop(lambda c: c[0] < 1, body, (start, jnp.full_like(x, jnp.nan)))[1]
