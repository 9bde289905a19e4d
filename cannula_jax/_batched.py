r"""A throughput path for many actuations of one robot: [`solve_batch`][].

`jax.vmap(solve)` is correct but slow on CPUs, for reasons that are about how the work is
laid out rather than how much there is (measured in `benchmarks/README.md`):

1. **Lockstep Newton.** Under `vmap` a while loop runs until its slowest element is done.
   Here a chunk keeps a fixed number of *lanes* busy (the search of `_search`, the same one
   that [`solve`][] runs on a single lane): each lane holds one configuration and goes
   through its starts, and when it is done takes the next configuration of the chunk.
2. **Array layout.** Every per-tube quantity of the field is an `(n,)` array
   (`_vector_field`), so under `vmap` over the lanes each is one `(lanes, n)` array that XLA
   vectorises across configurations.
3. **Sections of zero length** (tubes ending together, e.g. all three of the paper's
   robot) are skipped by a `lax.cond` on a flag of the whole chunk.

**Same discrete problem.** The field, the sections, the step rule, the starts, the branch
choice and the tolerances are those of [`solve`][], so a converged element has the same
equilibrium to within the Newton tolerance. What differs is the first and the last step.
Here the first start is polished by Newton on a coarse discretisation before the search
(`_guess.coarse_polish`: fewer, cheaper steps over many lanes; it could in principle lead
Newton to another root than the unpolished start, which on 10 000 random actuations of
each benchmark robot it never did). `solve` polishes the root with optimistix (for its
derivatives) and saves the backbone; here the tip pose and energy are read from one pass
at the search's root, and (without loads, as in `solve`) the stability margin from the
search's last Newton step.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit
from ._custom_types import Array, ArrayLike, Bool, Float, Int
from ._guess import STRONG_COUPLING, coupling_bound, start_tables
from ._integrator import AbstractIntegrator, FixedSteps, static_substeps
from ._loads import Loads, make_loads
from ._robot import Robot
from ._search import lanes as run_lanes, screen_further_starts
from ._shooting import MOST_REDUCED_TUBES
from ._solution import RESULTS
from ._solve import (
    LOAD_STEPS,
    PRIMARY_STARTS,
    check_branch,
    closing_pass,
    default_tolerance,
    outcome,
    prepare,
)
from ._vector_field import Field, rotation_z


class BatchSolution(eqx.Module):
    r"""What [`solve_batch`][] returns: the tip pose and base quantities of every
    configuration (not the whole backbone, so that $10^5$ solutions stay small).

    **Attributes** (leading axis: the batch; `n` tubes):

    - `tip_position`: `(batch, 3)`, m. `tip_rotation`: `(batch, 3, 3)`, body axes as
      columns, in world coordinates.
    - `base_torque`: `(batch, n)`, N m. `base_twist_rate`: `(batch, n)`, 1/m (a row is a
      warm start for [`solve`][], which gives the whole backbone).
    - `base_force`, `base_moment`: `(batch, 3)`, world frame, as in [`Solution`][].
    - `energy`, `work`: `(batch,)`, J. `residual`: `(batch, n)` (`(batch, n + 2)` with
      loads), the tip conditions, 1/m.
    - `converged`, `result`, `num_steps`, `stable`, `stability_margin`, `multistable`: as
      in [`Solution`][] (`num_steps` counts the fine Newton steps of every start tried, not
      the first start's coarse polish nor the coarse screen of the further starts).
    - `start`: `(batch,)` int, which start of the branch choice gave the equilibrium
      (see `_search`).

    Failed elements have NaN geometry, as in [`Solution`][].
    """

    tip_position: Float[Array, "batch 3"]
    tip_rotation: Float[Array, "batch 3 3"]
    base_torque: Float[Array, "batch tubes"]
    base_twist_rate: Float[Array, "batch tubes"]
    base_force: Float[Array, "batch 3"]
    base_moment: Float[Array, "batch 3"]
    energy: Float[Array, " batch"]
    work: Float[Array, " batch"]
    residual: Float[Array, "batch conditions"]
    converged: Bool[Array, " batch"]
    result: RESULTS
    num_steps: Int[Array, " batch"]
    stable: Bool[Array, " batch"]
    stability_margin: Float[Array, " batch"]
    multistable: Bool[Array, " batch"]
    start: Int[Array, " batch"]

    @property
    def potential_energy(self) -> Float[Array, " batch"]:
        return self.energy - self.work


def _evaluate(field, rotation, x, secs, integrator, substeps, found, ok, rtol, atol, active):
    """Tip pose, energy, residual and the stability margin at the root `x` (one pass)."""
    end, _, margin, _ = closing_pass(
        field,
        rotation,
        x,
        secs,
        integrator,
        substeps,
        found,
        save=False,
        differentiable=False,
        active=active,
    )
    out = outcome(field, x, end, found["converged"], *ok, rtol, atol)
    converged = out["converged"]
    nan_unless = lambda v: jnp.where(converged, v, jnp.nan)  # noqa: E731
    zeta = x[: field.n]
    return BatchSolution(
        tip_position=nan_unless(end.position),
        tip_rotation=nan_unless(end.frame @ rotation_z(end.twist[0])),
        base_torque=nan_unless(field.GJ * zeta),
        base_twist_rate=nan_unless(zeta),
        base_force=nan_unless(out["base_force"]),
        base_moment=nan_unless(out["base_moment"]),
        energy=nan_unless(out["energy"]),
        work=nan_unless(out["work"]),
        residual=jnp.where(ok[0] & ok[1], out["residual"], jnp.nan),
        converged=converged,
        result=out["result"],
        num_steps=found["count"],
        stable=converged & (margin > 0),
        stability_margin=nan_unless(margin),
        multistable=converged & found["multistable"],
        start=found["start"],
    )


def _chunk(robot, rotations, translations, loads, guesses, real, integrator, options):
    rtol, atol, max_steps, lanes, branch, substeps, screen = options
    # Every pass below runs over many lanes at once, where storing the Runge--Kutta stages
    # beats XLA:CPU's recomputing them in each consumer (the same values either way).
    integrator = dataclasses.replace(integrator, stored_stages=True)

    def setup(rotation, translation, load):
        actuation_ok, parameters_ok, rotation, field, secs = prepare(
            robot, rotation, translation, load
        )
        return actuation_ok, parameters_ok, rotation, field.translation, secs

    actuation_ok, parameters_ok, rot, trans, secs = jax.vmap(setup)(rotations, translations, loads)
    ok = actuation_ok & parameters_ok & real
    # Sections of zero length in every element are skipped by a branch of the whole chunk.
    active = jnp.any(secs.upper > secs.lower, axis=0)
    if substeps is None:
        substeps = integrator.substeps(robot)

    def field_of(e):
        load = None if loads is None else jax.tree.map(lambda v: v[e], loads)
        return Field(robot, trans[e], load)

    def problem(e, scale=1.0):
        return field_of(e).scaled(scale), rot[e], jax.tree.map(lambda v: v[e], secs)

    N = rotations.shape[0]
    warm = guesses is not None
    source = None  # the screen's reordering of the primary starts
    if warm and branch == "nearest":
        # Newton from the warm starts only (e.g. every start of a multistart).
        table, primary, slots = guesses[:, None, :], jnp.zeros(N, int), 0
    else:
        # In blocks of `lanes` configurations, not all N at once: the start table's
        # Newton polish (`_guess.coarse_polish`) on (N,)-long arrays runs out of cache
        # (measured on the helical robot, 1e4 actuations: 159 -> ~60 us per actuation).
        # A block's lumped search runs Newton from its real starts only
        # (`_guess.start_tables`); the last block is padded with the last configuration.
        blocks = -(-N // lanes)
        configs = jnp.minimum(jnp.arange(blocks * lanes), N - 1).reshape(blocks, lanes)

        def starts(block):
            return start_tables(
                problem, block, integrator, substeps, PRIMARY_STARTS, active, polish=True
            )

        table, primary = jax.lax.map(starts, configs)
        table, primary = table.reshape((-1,) + table.shape[2:])[:N], primary.reshape(-1)[:N]
        slots = PRIMARY_STARTS
        if screen and loads is None and branch == "stable" and not warm:
            table, primary, source = screen_further_starts(
                problem,
                table,
                primary,
                ok,
                primary_slots=slots,
                integrator=integrator,
                max_steps=max_steps,
                width=lanes,
                active=active,
            )
        if warm:
            table = jnp.concatenate([guesses[:, None, :], table], axis=1)
    found = run_lanes(
        problem,
        table,
        primary,
        ok,
        warm=warm,
        branch=branch,
        primary_slots=slots,
        continuation=LOAD_STEPS if loads is not None and slots else 0,
        integrator=integrator,
        substeps=substeps,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
        lanes=lanes,
        active=active,
    )
    if source is not None:
        # `start` numbers the starts as the table did before the screen moved them.
        found["start"] = jnp.take_along_axis(source, found["start"][:, None], axis=1)[:, 0]

    def evaluate(e, x, found_e):
        field, rotation, sec = problem(e)
        return _evaluate(
            field,
            rotation,
            x,
            sec,
            integrator,
            substeps,
            found_e,
            (actuation_ok[e], parameters_ok[e]),
            rtol,
            atol,
            active,
        )

    # In blocks of `lanes` too, for the same reason as the start table: vmapped over the
    # whole chunk, each kernel of the pass streams (N,)-long arrays through the cache.
    # Measured in one process against the vmap, in turn (1e4 actuations, two devices):
    # 26.1k -> 27.9k /s (paper), 18.1k -> 20.2k (staggered), 13.9k -> 15.6k (helical); under
    # the benchmark's tip force (4 000): 11.0k -> 12.2k, 4.7k -> 5.0k, 1.65k -> 2.13k /s;
    # the same tips to 1.2e-16 m.
    return jax.lax.map(
        lambda args: evaluate(*args), (jnp.arange(N), found["x"], found), batch_size=lanes
    )


@jit(throughput=True)
def _solve_chunk(robot, rotations, translations, loads, guesses, real, integrator, options, mesh):
    run = lambda a, b, l, g, r: _chunk(robot, a, b, l, g, r, integrator, options)  # noqa: E731
    if mesh is None:
        return run(rotations, translations, loads, guesses, real)
    # One independent set of lanes per device, each on its slice of the chunk.
    spec = jax.sharding.PartitionSpec("batch")
    specs = (
        spec,
        spec,
        jax.tree.map(lambda _: spec, loads),
        None if guesses is None else spec,
        spec,
    )
    return jax.shard_map(run, mesh=mesh, in_specs=specs, out_specs=spec, check_vma=False)(
        rotations, translations, loads, guesses, real
    )


def _default_lanes(platform: str, per_device: int, n: int, loaded: bool) -> int:
    """Lanes per device: on a GPU the whole slice; on a CPU what was measured fastest on 2
    cores (benchmarks/README.md, profile 18).

    - Unloaded, the lanes' tail (the last configurations of a slice, finished in a loop an
      eighth as wide, `_search`) is short: 8 configurations per lane run faster than 32
      (2 000 actuations: 1.13x / 1.20x / 1.13x, paper / staggered / helical robot).
    - Unloaded robots of up to three tubes integrate at most two tangents per Newton step
      (`_shooting.torque_free_directions`) and run best at 256 lanes (1e4 actuations: 1.06x
      and 1.09x against 128); four tubes' wider state runs best at 128 (0.87x at 256).
    - Under loads a few configurations need the load continuation (tens of Newton steps
      each), so a slice keeps 32 configurations per lane (62 against 128 lanes at 4 000
      actuations under the benchmarks' tip force: 1.14x / 1.08x / 1.18x), at most 128."""
    if platform != "cpu":
        return per_device
    if loaded:
        return min(128, max(16, per_device // 32))
    return min(256 if n <= MOST_REDUCED_TUBES else 128, max(16, per_device // 8))


def _place(tree, sharding):
    if sharding is None:
        return tree
    return jax.tree.map(lambda x: jax.device_put(x, sharding) if eqx.is_array(x) else x, tree)


def _rows(caller, name, value, batch, width, dtype):
    """A `(batch, width)` array from `None`, one `(width,)` row, or `(batch, width)`."""
    if value is None:
        return None
    value = np.asarray(value, dtype=dtype)
    if value.shape == (width,):
        value = np.broadcast_to(value, (batch, width))
    if value.shape != (batch, width):
        raise ValueError(
            f"{caller}: `{name}` must have shape ({width},) (the same for every element) or "
            f"({batch}, {width}) (one row per element); got shape {value.shape}."
        )
    return value


def solve_batch(
    robot: Robot,
    rotations: ArrayLike,
    translations: ArrayLike | None = None,
    *,
    tip_force: ArrayLike | None = None,
    tip_moment: ArrayLike | None = None,
    gravity: ArrayLike | None = None,
    initial_guesses: ArrayLike | None = None,
    integrator: AbstractIntegrator = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 40,
    branch: str = "stable",
    chunk_size: int = 16384,
    lanes: int | None = None,
    devices=None,
    progress: bool = False,
    progress_label: str = "solve_batch",
) -> BatchSolution:
    r"""Solve many actuations of one robot; the fast path for workspaces and benchmarks.

    Gives the equilibria of `jax.vmap(cj.solve)` (same discretisation, tolerances, starts
    and branch choice; on strongly coupled robots the further starts are screened on a
    coarse discretisation first, see `_search`), many times faster: each compiled chunk
    keeps a fixed number of *lanes* busy, each lane running Newton on one configuration,
    its starts in order, and taking the next configuration when it is done, all in a
    structure-of-arrays layout.
    See the module docstring and `benchmarks/README.md`.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `rotations`: `(batch, n)` base rotations, rad. `translations`: `(batch, n)`, m, or
      `None` for all zero (or one `(n,)` row for every element).
    - `tip_force`, `tip_moment`, `gravity`: as in [`solve`][]: one `(3,)` vector for the
      whole batch or one row per configuration, `(batch, 3)`.
    - `initial_guesses`: `(batch, n)` (or `(batch, n + 2)` with loads) warm starts, e.g.
      `base_twist_rate` of an earlier batch; as `initial_guess` in [`solve`][].
    - `integrator`: a [`FixedSteps`][] (default: the rule of [`solve`][]).
    - `rtol`, `atol`, `max_steps`, `branch`: as in [`solve`][] (`max_steps` Newton steps
      per start).
    - `chunk_size`: configurations per compiled call (memory stays bounded by it; the
      last chunk is padded, so one compilation serves every batch size).
    - `lanes`: configurations in flight at once per device (default on a CPU: an eighth
      of the slice, between 16 and 256 for up to three tubes and 128 for more; under loads
      a 32nd, at most 128; the whole slice on an accelerator).
    - `devices`: devices to split each chunk over (`jax.shard_map` on a 1-D mesh: each
      device runs its own lanes on its slice); default all local devices of the default
      backend. `chunk_size` is rounded up to a multiple of their number.
    - `progress`: show a progress bar (tqdm, in solves, updated once per chunk);
      `progress_label` is its description.

    **Returns:** a [`BatchSolution`][] (read `converged` and `result` per element, nothing
    is raised).

    This is a host-side loop over compiled chunks: call it outside `jit`, and use
    [`solve`][] (under `vmap`) for derivatives.
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"solve_batch: `robot` must be a cj.Robot; got {type(robot).__name__}.")
    if not isinstance(integrator, FixedSteps):
        raise ValueError(
            "solve_batch: `integrator` must be a cj.FixedSteps (fixed steps are what make "
            f"the batch fast); got {type(integrator).__name__}. Use jax.vmap(cj.solve) "
            "for other integrators."
        )
    check_branch("solve_batch", branch)
    if int(max_steps) < 1 or int(chunk_size) < 1 or (lanes is not None and int(lanes) < 1):
        raise ValueError("solve_batch: `max_steps`, `chunk_size` and `lanes` must be >= 1.")
    n = robot.num_tubes
    dtype = jnp.result_type(float)
    rotations = np.asarray(rotations, dtype=dtype)
    if rotations.ndim != 2 or rotations.shape[1] != n:
        raise ValueError(
            f"solve_batch: `rotations` must have shape (batch, {n}), one column per tube "
            f"(innermost first); got shape {rotations.shape}."
        )
    batch = rotations.shape[0]
    if translations is None:
        translations = np.zeros((batch, n), dtype)
    translations = _rows("solve_batch", "translations", translations, batch, n, dtype)
    load_rows = {
        name: _rows("solve_batch", name, value, batch, 3, dtype)
        for name, value in (
            ("tip_force", tip_force),
            ("tip_moment", tip_moment),
            ("gravity", gravity),
        )
    }
    # Validated (densities for gravity, shapes) as a single load would be.
    probe = {k: None if v is None else v[0] if batch else np.zeros(3) for k, v in load_rows.items()}
    loaded = make_loads("solve_batch", robot, **probe, dtype=dtype) is not None
    loads = None
    if loaded:
        loads = Loads(
            **{k: None if v is None else np.ascontiguousarray(v) for k, v in load_rows.items()}
        )
    width = n + (2 if loaded else 0)
    guesses = None
    if initial_guesses is not None:
        guesses = np.asarray(initial_guesses, dtype=dtype)
        if loaded and guesses.shape == (batch, n):
            guesses = np.concatenate([guesses, np.zeros((batch, 2), dtype)], axis=1)
        if guesses.shape != (batch, width):
            raise ValueError(
                f"solve_batch: `initial_guesses` must have shape ({batch}, {width}); got "
                f"shape {guesses.shape}."
            )
    rtol = default_tolerance(dtype) if rtol is None else float(rtol)
    atol = default_tolerance(dtype) if atol is None else float(atol)

    devices = list(jax.local_devices() if devices is None else devices)
    mesh = sharding = None
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(
            np.asarray(devices), ("batch",), axis_types=(jax.sharding.AxisType.Auto,)
        )
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        robot = _place(robot, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    chunk = int(min(chunk_size, max(batch, 1)))
    chunk = -(-chunk // len(devices)) * len(devices)
    per_device = chunk // len(devices)
    if lanes is None:
        lanes = _default_lanes(devices[0].platform, per_device, n, loaded)
    lanes = int(min(per_device, lanes))
    # The further starts' coarse screen is compiled only where a configuration may be
    # strongly coupled (`_guess.coupling_bound`): it lengthens the compile by about a third.
    screen = coupling_bound(robot) > STRONG_COUPLING
    options = (
        rtol,
        atol,
        int(max_steps),
        lanes,
        branch,
        static_substeps(integrator, robot),
        screen,
    )
    from tqdm.auto import tqdm

    def rows(array, index):
        return None if array is None else _place(jnp.asarray(array[index]), sharding)

    pieces = []
    with tqdm(total=batch, unit="solve", disable=not progress, desc=progress_label) as bar:
        for start in range(0, max(batch, 1), chunk):
            count = min(start + chunk, batch) - start
            index = np.minimum(np.arange(start, start + chunk), max(batch - 1, 0))
            a = rows(rotations, index)
            b = rows(translations, index)
            chunk_loads = None if loads is None else jax.tree.map(lambda v: rows(v, index), loads)
            g = rows(guesses, index)
            real = _place(jnp.asarray(np.arange(chunk) < count), sharding)
            out = _solve_chunk(robot, a, b, chunk_loads, g, real, integrator, options, mesh)
            pieces.append(jax.tree.map(lambda x, m=count: x[:m], out))
            bar.update(max(count, 0))
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:batch], *pieces)
