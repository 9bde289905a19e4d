r"""The branch choice: Newton from a sequence of starts, on a fixed set of *lanes*.

This is the one search behind [`solve`][] (one configuration, one lane) and
[`solve_batch`][] (a chunk of configurations, many lanes), so both give the same
equilibrium. The starts of a configuration (see `_guess.start_table`) are, in order: the
caller's warm start if there is one, then the rigid guesses at the lumped torsion model's
minima (the *primary* starts, lowest lumped energy first), then the fallback shifts. The
policy, `branch`:

- `"stable"` (default): with a warm start, Newton from it; if that equilibrium is stable it
  is kept (continuation along a path). Otherwise, and from scratch, every primary start is
  run and the stable equilibrium of **lowest potential energy** among them is kept; if none
  is stable, the fallbacks are tried in order until one is. `multistable` says that another
  stable equilibrium, distinct from the one kept, was seen.
- `"nearest"`: Newton from the first start only (the warm start, or the lumped model's
  lowest minimum).

**Lanes.** A lane holds one configuration and runs its starts one Newton step per
iteration; a start ends when its step is small (converged), not finite, or after
`max_steps` steps, and when the configuration is done its lane takes the next one of the
chunk. Every iteration does useful work in (nearly) every lane: nobody waits for the
slowest element as in `vmap` of a while loop, and there is no host round trip. Each
Newton step also yields the stability margin and the energy at its iterate (`newton_step`),
so a lane decides on its next start without another pass.
"""

import jax
import jax.numpy as jnp

from ._shooting import newton_step


def _take(tree, index):
    return jax.tree.map(lambda x: x[index], tree)


def lanes(
    problem,
    table,
    primary,
    valid,
    *,
    warm: bool,
    branch: str,
    primary_slots: int,
    integrator,
    substeps,
    rtol,
    atol,
    max_steps: int,
    lanes: int,
    active=None,
    distinct: float = 1e-6,
):
    """Run the branch choice for `N` configurations on `lanes` lanes.

    - `problem(e)`: `(field, rotation, secs)` of configuration `e` (a traced index).
    - `table`: `(N, starts, unknowns)` guesses; `primary`: `(N,)` how many of the
      `primary_slots` lumped-model rows are real (they follow the warm row if `warm`).
    - `valid`: `(N,)` which configurations to solve at all.

    Returns per configuration: the unknowns chosen, whether any start converged, whether
    the one chosen is stable, `multistable`, the start index and the Newton steps taken.
    """
    N, K, k = table.shape
    dtype = table.dtype
    W = 1 if warm else 0
    order = jnp.nonzero(valid, size=N, fill_value=N)[0]
    todo = jnp.sum(valid)

    def fetch(slot):
        return jnp.where(slot < todo, order[jnp.minimum(slot, N - 1)], N)

    def guess(e, j):
        return table[jnp.minimum(e, N - 1), jnp.minimum(j, K - 1)]

    def step_one(e, x):
        field, rotation, secs = problem(e)
        return newton_step(field, rotation, x, secs, integrator, substeps, rtol, atol, active)

    step = jax.vmap(step_one)
    slots = jnp.arange(lanes)
    e0 = fetch(slots)
    zero_i = jnp.zeros(lanes, int)
    false = jnp.zeros(lanes, bool)
    lane = dict(
        e=e0,
        j=zero_i,
        it=zero_i,
        x=jax.vmap(guess)(e0, zero_i),
        best=jnp.zeros((lanes, k), dtype),
        energy=jnp.full((lanes,), jnp.inf, dtype),
        kind=zero_i,  # 0 nothing converged yet, 1 converged but unstable, 2 stable
        start=zero_i,
        count=zero_i,
        multi=false,
    )
    record = dict(
        best=jnp.zeros((N, k), dtype),
        kind=jnp.zeros(N, int),
        start=jnp.zeros(N, int),
        count=jnp.zeros(N, int),
        multi=jnp.zeros(N, bool),
    )

    def cond(carry):
        return jnp.any(carry[0]["e"] < N)

    def body(carry):
        lane, record, next_slot = carry
        e = lane["e"]
        busy = e < N
        ec = jnp.minimum(e, N - 1)
        new, small, finite, margin, energy = step(ec, lane["x"])
        it = lane["it"] + 1
        count = lane["count"] + busy
        converged = small & finite
        job_end = busy & (converged | ~finite | (it >= max_steps))
        got = job_end & converged
        stable = got & (margin > 0)
        scale = 1.0 + jnp.maximum(
            jnp.max(jnp.abs(new), axis=1), jnp.max(jnp.abs(lane["best"]), axis=1)
        )
        apart = jnp.max(jnp.abs(new - lane["best"]), axis=1) > distinct * scale
        multi = lane["multi"] | (stable & (lane["kind"] == 2) & apart)
        lower = stable & ((lane["kind"] < 2) | (energy < lane["energy"]))
        first = got & ~stable & (lane["kind"] == 0)
        keep = lower | first
        best = jnp.where(keep[:, None], new, lane["best"])
        best_energy = jnp.where(keep, energy, lane["energy"])
        kind = jnp.where(lower, 2, jnp.where(first, 1, lane["kind"]))
        start = jnp.where(keep, lane["j"], lane["start"])
        j = lane["j"]
        c = primary[ec]
        last_primary = W + c - 1
        if branch == "nearest":
            done = job_end
        else:
            in_primaries = j <= last_primary
            done_warm = (W == 1) & (j == 0) & stable
            done_primaries = (j == last_primary) & (kind == 2)
            done_fallback = ~in_primaries & (stable | (j >= K - 1))
            done = job_end & (done_warm | done_primaries | done_fallback)
        index = jnp.where(done, e, N)
        record = dict(
            best=record["best"].at[index].set(best, mode="drop"),
            kind=record["kind"].at[index].set(kind, mode="drop"),
            start=record["start"].at[index].set(start, mode="drop"),
            count=record["count"].at[index].set(count, mode="drop"),
            multi=record["multi"].at[index].set(multi, mode="drop"),
        )
        # Free lanes take the next configurations; the others go on or take their next start
        # (past the last real primary start, the next one is the first fallback).
        free = done | ~busy
        slot = next_slot + jnp.cumsum(free) - 1
        e = jnp.where(free, fetch(slot), e)
        following = jnp.where(j == last_primary, W + primary_slots, j + 1)
        j = jnp.where(free, 0, jnp.where(job_end, following, j))
        restart = free | job_end
        x = jnp.where(restart[:, None], jax.vmap(guess)(e, j), new)
        reset = lambda value, fresh: jnp.where(free, fresh, value)  # noqa: E731
        lane = dict(
            e=e,
            j=j,
            it=jnp.where(restart, 0, it),
            x=x,
            best=best,
            energy=reset(best_energy, jnp.inf),
            kind=reset(kind, 0),
            start=reset(start, 0),
            count=reset(count, 0),
            multi=reset(multi, False),
        )
        return lane, record, next_slot + jnp.sum(free)

    carry0 = (lane, record, jnp.minimum(lanes, todo))
    _, record, _ = jax.lax.while_loop(cond, body, carry0)
    return dict(
        x=record["best"],
        converged=record["kind"] > 0,
        stable=record["kind"] == 2,
        multistable=record["multi"],
        start=record["start"],
        count=record["count"],
    )
