r"""Workspace sampling: many actuations, solved in chunks, sharded over devices.

The actuations come from [`sample_actuations`][] (quasi-random, uniform over the valid
set). They are solved `chunk_size` at a time by [`solve_batch`][] (the structure-of-arrays
Newton pass with `solve` as the fallback, same equilibria as `vmap(solve)`), whose outputs
are tip quantities only, so memory stays bounded by one chunk whatever `n_samples` is.
With an integrator other than [`FixedSteps`][] or solve options that `solve_batch` does
not take, each chunk is one compiled `vmap(solve)` instead.

**Devices.** In one process, [`solve_batch`][] splits each chunk over `devices` with
`jax.shard_map` (each device runs its own Newton lanes on its slice; nothing is
communicated). Across processes, after `jax.distributed.initialize()` on every process,
`devices=jax.devices()` is the global device list; every process draws the same
(deterministic) samples, solves its own block of them (blocks in proportion to its
devices) with [`solve_batch`][] on its devices, `chunk_size` at a time, and receives every
block (`multihost_utils.process_allgather`): the result is the single-process one, element
for element (`tests/test_distributed.py`: two processes on one host). The `vmap(solve)`
path instead lays each chunk out with `jax.sharding.NamedSharding(mesh,
PartitionSpec("batch"))` on an `AxisType.Auto` mesh (explicit axes are not supported
inside lineax's linear solves), partitioned by XLA: every process contributes the rows of
its own devices (`jax.make_array_from_callback`) and receives the whole result.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from ._compile import jit
from ._custom_types import Array, ArrayLike, Bool, Float, Int
from ._integrator import AbstractIntegrator, FixedSteps
from ._robot import Robot
from ._sampling import sample_actuations
from ._solve import solve


class Workspace(eqx.Module):
    """Sampled actuations and the tip poses they give.

    **Attributes** (`N` samples, `n` tubes):

    - `rotation`, `translation`: `(N, n)` the actuations, rad and m.
    - `tip_position`: `(N, 3)` m, `tip_rotation`: `(N, 3, 3)`; NaN where not converged.
    - `converged`: `(N,)` bool; `result`: `(N,)` int, the [`RESULTS`][] code of each solve.
    - `stable`: `(N,)` bool ([`Solution`][]`.stable`); `stability_margin`: `(N,)`.
    - `base_torque`: `(N, n)` N m; `energy`: `(N,)` J; `num_steps`: `(N,)` Newton steps.

    `valid` (converged and stable) selects the points a real robot reaches; `save(path)`
    writes every field to a NumPy `.npz` file.
    """

    rotation: Float[Array, "samples tubes"]
    translation: Float[Array, "samples tubes"]
    tip_position: Float[Array, "samples 3"]
    tip_rotation: Float[Array, "samples 3 3"]
    converged: Bool[Array, " samples"]
    stable: Bool[Array, " samples"]
    stability_margin: Float[Array, " samples"]
    result: Int[Array, " samples"]
    base_torque: Float[Array, "samples tubes"]
    energy: Float[Array, " samples"]
    num_steps: Int[Array, " samples"]

    @property
    def num_samples(self) -> int:
        return int(self.rotation.shape[0])

    @property
    def valid(self) -> Bool[Array, " samples"]:
        """Converged and stable."""
        return self.converged & self.stable

    def save(self, path) -> None:
        """Write every field to an uncompressed `.npz` file."""
        np.savez(path, **{k: np.asarray(v) for k, v in _fields(self).items()})


def _fields(workspace: Workspace) -> dict:
    names = [f for f in Workspace.__dataclass_fields__]
    return {name: getattr(workspace, name) for name in names}


def _tip_quantities(sol) -> dict:
    return dict(
        tip_position=sol.tip_position,
        tip_rotation=sol.tip_rotation,
        converged=sol.converged,
        stable=sol.stable,
        stability_margin=sol.stability_margin,
        result=sol.result._value,
        base_torque=sol.base_torque,
        energy=sol.energy,
        num_steps=sol.num_steps,
    )


@jit(throughput=True)  # a vmap over a chunk: long vectorised loops, as in solve_batch
def _solve_chunk(robot, rotation, translation, options: dict) -> dict:
    # Only the tip quantities leave the compiled function, so the saved backbones of a
    # chunk are never materialised as outputs.
    one = lambda a, b: _tip_quantities(solve(robot, a, b, throw=False, **options))  # noqa: E731
    return jax.vmap(one)(rotation, translation)


def _mesh(devices) -> Mesh:
    return Mesh(np.asarray(devices), ("batch",), axis_types=(AxisType.Auto,))


def _put(array: np.ndarray, sharding: NamedSharding):
    # Every process holds the whole chunk (it is deterministic); each supplies the rows of
    # its own devices, which is also how a single process fills all of its devices.
    return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def _in_step() -> None:
    # The CPU collectives (gloo) connect the processes at their first collective and give
    # up on a peer more than 30 s late; one that compiles while the others load the same
    # program from the cache is easily that late. So connect here, while the processes are
    # in step (they entered the same call); once connected, they wait for each other.
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("cannula_jax.solve_many")


def _fetch(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


def solve_many(
    robot: Robot,
    rotation: ArrayLike,
    translation: ArrayLike,
    *,
    chunk_size: int = 16384,
    progress: bool = True,
    devices=None,
    integrator: AbstractIntegrator = FixedSteps(),
    max_steps: int = 40,
    **solve_options,
) -> dict:
    """Solve `(N, n)` actuations in chunks, sharded over `devices`; tip quantities as NumPy.

    The workhorse of [`workspace`][], for actuations of your own. Returns a dict with the
    fields of [`Workspace`][] other than the actuations.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    if rotation.ndim != 2 or rotation.shape != translation.shape:
        raise ValueError(
            "solve_many: `rotation` and `translation` must both have shape (N, n); got "
            f"{rotation.shape} and {translation.shape}."
        )
    if rotation.shape[1] != robot.num_tubes:
        raise ValueError(
            f"solve_many: the robot has {robot.num_tubes} tubes but the actuations have "
            f"{rotation.shape[1]} columns."
        )
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("solve_many: `devices` is empty.")
    if jax.process_count() > 1:
        _in_step()
    if isinstance(integrator, FixedSteps) and set(solve_options) <= _BATCH_OPTIONS:
        solve_rows = _solve_many_batched if jax.process_count() == 1 else _solve_many_processes
        return solve_rows(
            robot,
            rotation,
            translation,
            chunk_size,
            progress,
            devices,
            integrator,
            max_steps,
            solve_options,
        )
    per_device = max(1, -(-int(chunk_size) // len(devices)))
    chunk = per_device * len(devices)
    sharding = NamedSharding(_mesh(devices), PartitionSpec("batch"))
    options = dict(integrator=integrator, max_steps=int(max_steps), **solve_options)
    dtype = jnp.result_type(float)
    total = rotation.shape[0]
    pieces = []
    from tqdm.auto import tqdm

    with tqdm(total=total, unit="solve", disable=not progress, desc="workspace") as bar:
        for start in range(0, total, chunk):
            a = rotation[start : start + chunk]
            b = translation[start : start + chunk]
            size = a.shape[0]
            if size < chunk:
                # Pad the last chunk with copies of its first row: one compiled shape.
                a = np.concatenate([a, np.repeat(a[:1], chunk - size, axis=0)])
                b = np.concatenate([b, np.repeat(b[:1], chunk - size, axis=0)])
            out = _solve_chunk(
                robot, _put(a.astype(dtype), sharding), _put(b.astype(dtype), sharding), options
            )
            out = _fetch(out)
            pieces.append({k: v[:size] for k, v in out.items()})
            bar.update(size)
    return {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}


# The options of `solve` that `solve_batch` takes with the same meaning.
_BATCH_OPTIONS = frozenset({"rtol", "atol", "branch", "tip_force", "tip_moment", "gravity"})


def _solve_many_batched(
    robot, rotation, translation, chunk_size, progress, devices, integrator, max_steps, options
) -> dict:
    from ._batched import solve_batch

    out = solve_batch(
        robot,
        rotation,
        translation,
        integrator=integrator,
        max_steps=int(max_steps),
        chunk_size=int(chunk_size),
        devices=devices,
        progress=progress,
        progress_label="workspace",
        **options,
    )
    # A BatchSolution has the tip fields of a Solution under the same names.
    return {k: np.asarray(v) for k, v in _tip_quantities(out).items()}


def _solve_many_processes(
    robot, rotation, translation, chunk_size, progress, devices, integrator, max_steps, options
) -> dict:
    # Several processes: each solves its block of the rows with solve_batch on its own
    # devices among `devices` (blocks in proportion to their number), exactly as one
    # process would solve them, and every process receives every block. So the result is
    # the single-process one, element for element (tested in tests/test_distributed.py).
    from jax.experimental import multihost_utils

    me, processes = jax.process_index(), jax.process_count()
    owned = np.bincount([d.process_index for d in devices], minlength=processes)
    if not owned.all():
        raise ValueError(
            "solve_many: with several processes every process must own some of `devices` "
            f"(devices per process: {owned.tolist()}); the default jax.devices() does."
        )
    local = [d for d in devices if d.process_index == me]
    total = rotation.shape[0]
    if total == 0:
        return _solve_many_batched(
            robot, rotation, translation, chunk_size, False, local, integrator, max_steps, options
        )
    bounds = np.concatenate([[0], np.cumsum(owned)]) * total // owned.sum()
    lo, hi = int(bounds[me]), int(bounds[me + 1])
    size = max(1, int(np.max(np.diff(bounds))))
    # Every block padded to one size (repeating its first row, or row 0 for an empty
    # block), as the gather wants the same shapes from every process.
    rows = np.arange(lo, lo + size)
    rows = np.where(rows < hi, rows, lo if hi > lo else 0)
    out = _solve_many_batched(
        robot,
        rotation[rows],
        translation[rows],
        chunk_size,
        progress and me == 0,
        local,
        integrator,
        max_steps,
        options,
    )
    gathered = multihost_utils.process_allgather(out, tiled=False)  # (processes, size, ...)
    counts = np.diff(bounds)
    return {
        k: np.concatenate([np.asarray(v)[p, : counts[p]] for p in range(processes)])
        for k, v in gathered.items()
    }


def workspace(
    robot: Robot,
    n_samples: int,
    *,
    seed: int = 0,
    method: str = "sobol",
    rotation_limits: ArrayLike | None = None,
    translation_limits: ArrayLike | None = None,
    chunk_size: int = 16384,
    progress: bool = True,
    devices=None,
    integrator: AbstractIntegrator = FixedSteps(),
    max_steps: int = 40,
    **solve_options,
) -> Workspace:
    r"""Sample the workspace of `robot`: tip poses over the whole actuation space.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `n_samples`: number of actuations.
    - `seed`, `method` (`"sobol"`, `"halton"`, `"uniform"`), `rotation_limits`,
      `translation_limits`: how the actuations are drawn, see [`sample_actuations`][]
      (uniform over the valid actuations, quasi-random by default).
    - `chunk_size`: actuations solved per compiled call (rounded up to a multiple of the
      number of devices), in each process; memory grows with it, not with `n_samples`.
    - `progress`: show a tqdm progress bar (across processes: process 0's, for its block).
    - `devices`: the devices to shard each chunk over; default `jax.devices()` (all of
      them; across hosts after `jax.distributed.initialize()`, see the README; every
      process must own some of them).
    - `integrator`, `max_steps`, `**solve_options`: passed to [`solve`][] (e.g.
      `branch="nearest"` to skip the search for a stable branch).

    **Returns:** a [`Workspace`][]. Elements whose solve failed are flagged
    (`converged == False`, NaN tips), never dropped.
    """
    rotation, translation = sample_actuations(
        robot,
        n_samples,
        seed=seed,
        method=method,
        rotation_limits=rotation_limits,
        translation_limits=translation_limits,
    )
    out = solve_many(
        robot,
        rotation,
        translation,
        chunk_size=chunk_size,
        progress=progress,
        devices=devices,
        integrator=integrator,
        max_steps=max_steps,
        **solve_options,
    )
    return Workspace(
        rotation=jnp.asarray(rotation),
        translation=jnp.asarray(translation),
        **{k: jnp.asarray(v) for k, v in out.items()},
    )
