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
  is stable, the fallbacks are tried in order until one is. The primary starts after the
  first get at most `SECONDARY_MAX_STEPS` Newton steps each (the others `max_steps`), and
  are given up earlier where their steps have not contracted (`SECONDARY_ABANDON`).
  `multistable` says that another stable equilibrium, distinct from the one kept, was seen.
- `"nearest"`: Newton from the first start only (the warm start, or the lumped model's
  lowest minimum).

**The screen** ([`solve_batch`][] only, without loads or a warm start). On strongly coupled
robots the further primary starts are first run by Newton on the coarse discretisation of
`_guess.coarse_polish` ([`screen_further_starts`][], with the same budget and abandon rule,
on lanes of their own), and only those that end on a stable root there are run on the fine
one, from that root. On the paper robot that takes about 0.8 of the 3.2 fine Newton steps
per configuration out of the lanes and finds the same equilibria and the same `multistable`
flags (see that function).

**Lanes.** A lane holds one configuration and runs its starts one Newton step per
iteration; a start ends when its step is small (converged), not finite, or after
`max_steps` steps, and when the configuration is done its lane takes the next one of the
chunk. Every iteration does useful work in (nearly) every lane: nobody waits for the
slowest element as in `vmap` of a while loop, and there is no host round trip. Each
Newton step also yields the stability margin and the energy at its iterate (`newton_step`),
so a lane decides on its next start without another pass, and the root it keeps
comes with the margin (and Jacobian) of its last step: without loads the closing pass of
`solve` and `solve_batch` then needs no tangents. At the end of a chunk of at least
32 lanes, once no configuration is left to take and at most an eighth of the lanes are busy,
those lanes go on in a loop an eighth as wide: a configuration that needs a load continuation
or the fallbacks (a hundred steps or more) then costs an eighth as much as it did while the
other lanes idled (measured: the helical robot under a tip force, 4 000 actuations, 1.65x the
throughput, the same answers to the last bit).
"""

import jax
import jax.numpy as jnp

from ._compile import one_kernel
from ._guess import STRONG_COUPLING, coarse_integrator, coupling_angle
from ._shooting import newton_step

#: A chunk of at least `TAIL_MIN_LANES` lanes finishes its last configurations on a
#: `TAIL_FACTOR` times narrower loop.
TAIL_MIN_LANES = 32
TAIL_FACTOR = 8

#: A Newton step below which convergence may be predicted: in units of the tolerance, and
#: relative to $1 + |x|$ (whichever is smaller). Both are what the quadratic regime needs:
#: with float64's default tolerance (1e-10) they coincide; float32's (1e-4) would make the
#: first alone accept a step of 1 1/m.
_PREDICT_BELOW = 1e4
_PREDICT_BELOW_RELATIVE = 1e-6

#: Newton steps allowed to a primary start after the first (the other lumped minima) before
#: it is given up. Such a start probes for another branch: where its minimum lies in the
#: basin of a root, Newton converges within a few steps; where it does not (the lumped model
#: has more minima than the rod), Newton wanders for tens of steps and, if it converges at
#: all, mostly ends on a root already found. Measured on 2 000 random actuations each:
#: every distinct root reached from a second start took <= 10 steps (paper robot) and
#: <= 7 (staggered test robot), while the second starts of the paper robot took 18.4 steps
#: on average under the full budget.
SECONDARY_MAX_STEPS = 12

#: A further primary start is also given up once its Newton step, from the
#: `SECONDARY_PATIENCE + 1`-th on, is still larger than `SECONDARY_ABANDON` relative to
#: $1 + |x|$: Newton in a root's basin has contracted by then. Measured on 4 096 random
#: actuations of the paper robot (two seeds, unloaded and under the benchmarks' tip force):
#: every other stable root that a second start reached within the budget took steps of at
#: most 0.13 from the fifth on, while the starts that wandered (to no root, or after 10--30
#: steps to the first start's root) took steps of about 1 and more; given up there, the
#: second starts took a third fewer Newton steps (0.66x). On the staggered and helical
#: robots second starts mostly converge within 4--6 steps; of the few that wander and then
#: converge within the budget, some land on another stable root (2 of 14 000 second starts
#: here, both of higher energy than the first start's root, after steps of 1.4--5.2 and
#: 0.96--20), which is then not seen: only `multistable` differs.
SECONDARY_PATIENCE = 4
SECONDARY_ABANDON = 1.0

#: The tolerance of the screen's coarse Newton runs ([`screen_further_starts`][]).
SCREEN_TOLERANCE = 1e-4

#: The relative step below which an intermediate load step of the continuation hands over
#: to the next.
LOAD_STEP_TOLERANCE = 1e-3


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
    continuation: int = 0,
    integrator,
    substeps,
    rtol,
    atol,
    max_steps: int,
    lanes: int,
    active=None,
    distinct: float = 1e-6,
    keep_jacobian: bool = False,
    further: bool = False,
    energy: bool = True,
):
    """Run the branch choice for `N` configurations on `lanes` lanes.

    - `problem(e, scale)`: `(field, rotation, secs)` of configuration `e` (a traced
      index) with its loads scaled by `scale`.
    - `table`: `(N, starts, unknowns)` guesses; `primary`: `(N,)` how many of the
      `primary_slots` lumped-model rows are real (they follow the warm row if `warm`).
    - `continuation`: with loads, the number of load steps of the continuation block: the
      primary rows again, each solved at loads scaled by `1/continuation, 2/continuation,
      ..., 1` in turn, tried when no direct start is stable (Newton from scratch diverges
      under large loads). Each load step starts from the secant through the ends of the two
      before it (the second from the end of the first). 0: no such block.
    - `valid`: `(N,)` which configurations to solve at all.
    - `further`: every start is run as a further primary start (the smaller budget and the
      abandon rule), as [`screen_further_starts`][] needs.
    - `energy`: without it, the Newton steps compute no energy (every root compares equal)
      and their margin is the focal determinant's alone (no boundary form).

    Returns per configuration: the unknowns chosen, whether any start converged, whether
    the one chosen is stable, `multistable`, the start index, the Newton steps taken, and
    the stability margin of the chosen root's last Newton step (at the iterate one step
    before it, which the acceptance rule puts within $10^4$ tolerances of the root; NaN
    where nothing converged) and, with `keep_jacobian`, that step's `(k, k)` Jacobian of
    the tip conditions, as `newton_step` gives it (the identity where nothing converged).
    """
    N, K, k = table.shape
    dtype = table.dtype
    W = 1 if warm else 0
    order = jnp.nonzero(valid, size=N, fill_value=N)[0]
    todo = jnp.sum(valid)

    def fetch(slot):
        return jnp.where(slot < todo, order[jnp.minimum(slot, N - 1)], N)

    # Starts j: [warm] + direct primaries + (continued primaries) + fallbacks. A continued
    # start is table row j - primary_slots solved in `continuation` load steps; the table
    # has no rows of its own for them.
    P = primary_slots
    C = P if continuation else 0
    first_continued = W + P
    first_fallback = W + P + C

    def is_continued(j):
        return (j >= first_continued) & (j < first_fallback)

    def row(j):
        return jnp.where(is_continued(j), j - P, jnp.where(j >= first_fallback, j - C, j))

    def guess(e, j):
        return table[jnp.minimum(e, N - 1), jnp.minimum(row(j), K - 1)]

    def load_scale(j, t):
        return jnp.where(is_continued(j), (t + 1) / max(continuation, 1), 1.0).astype(dtype)

    def step_one(e, x, scale):
        field, rotation, secs = problem(e, scale)
        problem_at_x = (field, rotation, x, secs, integrator, substeps, rtol, atol, active)
        out = newton_step(*problem_at_x, energy=energy, stack_last=lanes > 1)
        # Without the energy (the screen's one start per job compares none) it is 0.
        return out if energy else out[:4] + (jnp.zeros((), x.dtype),) + out[5:]

    if lanes == 1:
        # One lane (`solve`): the step traced as it is, not through `vmap`'s batching,
        # which about doubled its tracing (0.6 s of the paper robot's compile).
        def step(e, x, scale):
            return jax.tree.map(lambda v: v[None], step_one(e[0], x[0], scale[0]))
    else:
        step = jax.vmap(step_one)
    slots = jnp.arange(lanes)
    e0 = fetch(slots)
    zero_i = jnp.zeros(lanes, int)
    false = jnp.zeros(lanes, bool)
    lane = dict(
        e=e0,
        j=zero_i,
        t=zero_i,  # load step of a continued row
        prev=jnp.full((lanes,), jnp.inf, dtype),  # the last step, in tolerances
        it=zero_i,
        x=jax.vmap(guess)(e0, zero_i),
        anchor=jnp.zeros((lanes, k), dtype),  # the iterate that ended the last load step
        best=jnp.zeros((lanes, k), dtype),
        energy=jnp.full((lanes,), jnp.inf, dtype),
        margin=jnp.full((lanes,), jnp.nan, dtype),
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
        margin=jnp.full((N,), jnp.nan, dtype),
    )
    eye = jnp.eye(k, dtype=dtype)
    if keep_jacobian:
        lane["jacobian"] = jnp.broadcast_to(eye, (lanes, k, k))
        record["jacobian"] = jnp.broadcast_to(eye, (N, k, k))

    def cond(carry):
        return jnp.any(carry[0]["e"] < N)

    def body(carry):
        lane, record, next_slot = carry
        e = lane["e"]
        busy = e < N
        ec = jnp.minimum(e, N - 1)
        j, t = lane["j"], lane["t"]
        new, small, finite, margin, energy, delta, jac = step(ec, lane["x"], load_scale(j, t))
        it = lane["it"] + 1
        count = lane["count"] + busy
        # The step in units of the tolerance. Newton's error after a step is about the
        # next step; while it contracts at least as fast as it did, the next one is at most
        # e_k (e_k / e_{k-1}), so the new iterate is accepted once e_k^2 < e_{k-1}: one
        # pass fewer per start where convergence is quadratic (steps of 1e-2, 6e-7, ...
        # accept after the second), with the root as accurate as the tolerance asks.
        size = jnp.max(jnp.abs(delta) / (atol + rtol * jnp.abs(new)), axis=1)
        relative = jnp.max(jnp.abs(delta) / (1.0 + jnp.abs(new)), axis=1)
        predicted = (
            (size < _PREDICT_BELOW)
            & (relative < _PREDICT_BELOW_RELATIVE)
            & (size * size < lane["prev"])
        )
        converged = (small | predicted) & finite
        continued = is_continued(j)
        # A load step before the last only has to bring the next one within Newton's reach:
        # it goes on to the next from where it is once its step is small, not converged.
        close = jnp.all(jnp.abs(delta) < LOAD_STEP_TOLERANCE * (1.0 + jnp.abs(new)), axis=1)
        next_load = busy & (converged | close & finite) & continued & (t < continuation - 1)
        # A further primary start (not the first, not a continued or fallback one) has a
        # smaller budget: see SECONDARY_MAX_STEPS.
        secondary = further | (j > W) & (j < first_continued)
        budget = jnp.where(secondary, min(max_steps, SECONDARY_MAX_STEPS), max_steps)
        hopeless = secondary & (it > SECONDARY_PATIENCE) & (relative > SECONDARY_ABANDON)
        job_end = busy & ~next_load & (converged | ~finite | (it >= budget) | hopeless)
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
        best_margin = jnp.where(keep, margin, lane["margin"])
        if keep_jacobian:
            best_jacobian = jnp.where(keep[:, None, None], jac, lane["jacobian"])
        kind = jnp.where(lower, 2, jnp.where(first, 1, lane["kind"]))
        start = jnp.where(keep, j, lane["start"])
        c = primary[ec]
        last_primary = W + c - 1
        last_continued = first_continued + c - 1
        if branch == "nearest":
            done = job_end
        else:
            done_warm = (W == 1) & (j == 0) & stable
            done_block = ((j == last_primary) | (C > 0) & (j == last_continued)) & (kind == 2)
            done_fallback = (j >= first_fallback) & (stable | (j >= K + C - 1))
            done = job_end & (done_warm | done_block | done_fallback)
        index = jnp.where(done, e, N)
        kept = dict(
            best=best,
            kind=kind,
            start=start,
            count=count,
            multi=multi,
            margin=best_margin,
        )
        if keep_jacobian:
            kept["jacobian"] = best_jacobian
        if N == 1 and lanes == 1:
            # One configuration on one lane (`solve`): a select, not a scatter, which the
            # one kernel of this loop could not hold (see below).
            hit = index == 0
            record = {
                name: jnp.where(hit.reshape((1,) * value.ndim), value, record[name])
                for name, value in kept.items()
            }
        else:
            record = {
                name: record[name].at[index].set(value, mode="drop") for name, value in kept.items()
            }
        # Free lanes take the next configurations; the others go on or take their next start
        # (past the last real primary start, the next one is the first fallback).
        free = done | ~busy
        slot = next_slot + jnp.cumsum(free) - 1
        e_next = jnp.where(free, fetch(slot), e)
        following = jnp.where(j == last_primary, first_continued, j + 1)
        following = jnp.where((C > 0) & (j == last_continued), first_fallback, following)
        j = jnp.where(free, 0, jnp.where(job_end, following, j))
        t = jnp.where(free | job_end, 0, jnp.where(next_load, t + 1, t))
        restart = free | job_end
        # The next load step starts from the secant through the last two load steps' ends
        # (equal load increments): x(t + 1) ~ 2 x(t) - x(t - 1). Measured under the
        # benchmarks' tip force, 3 000 random actuations: the continued configurations took
        # 46.5 Newton steps (helical robot) and 47.7 (staggered test robot), against 54.7
        # and 57.9 from the last end, with the same equilibria.
        secant = next_load & (lane["t"] >= 1)
        ahead = new + jnp.where(secant[:, None], new - lane["anchor"], 0.0)
        x = jnp.where(restart[:, None], jax.vmap(guess)(e_next, j), ahead)
        anchor = jnp.where(next_load[:, None], new, lane["anchor"])
        reset = lambda value, fresh: jnp.where(free, fresh, value)  # noqa: E731
        lane = dict(
            e=e_next,
            j=j,
            t=t,
            prev=jnp.where(restart | next_load, jnp.inf, size),
            it=jnp.where(restart | next_load, 0, it),
            x=x,
            anchor=anchor,
            best=best,
            energy=reset(best_energy, jnp.inf),
            margin=reset(best_margin, jnp.nan),
            kind=reset(kind, 0),
            start=reset(start, 0),
            count=reset(count, 0),
            multi=reset(multi, False),
        )
        if keep_jacobian:
            lane["jacobian"] = jnp.where(free[:, None, None], eye, best_jacobian)
        return lane, record, next_slot + jnp.sum(free)

    carry = (lane, record, jnp.minimum(lanes, todo))
    narrow = lanes // TAIL_FACTOR if lanes >= TAIL_MIN_LANES else 0
    if narrow:
        # The tail of a chunk: once no configuration is left to take and few lanes are
        # busy (a slow one, e.g. a load continuation, can hold its lane for a hundred
        # steps), the busy lanes move to a narrower loop, whose iterations cost that much
        # less than ones over mostly idle lanes.
        def wide(carry):
            lane, _, next_slot = carry
            busy = lane["e"] < N
            return jnp.any(busy) & ((next_slot < todo) | (jnp.sum(busy) > narrow))

        lane, record, next_slot = jax.lax.while_loop(wide, body, carry)
        keep = jnp.argsort(lane["e"] >= N, stable=True)[:narrow]  # busy lanes first
        carry = (jax.tree.map(lambda v: v[keep], lane), record, next_slot)
    if N == 1 and lanes == 1:
        # `solve`'s search: the whole loop of Newton steps as one kernel (see
        # `_compile.one_kernel`), where the steps' bookkeeping was about 80 kernels each.
        _, record, _ = one_kernel(lambda c: jax.lax.while_loop(cond, body, c), carry)
    else:
        _, record, _ = jax.lax.while_loop(cond, body, carry)
    extra = dict(jacobian=record["jacobian"]) if keep_jacobian else {}
    return dict(
        **extra,
        x=record["best"],
        converged=record["kind"] > 0,
        stable=record["kind"] == 2,
        multistable=record["multi"],
        start=record["start"],
        count=record["count"],
        margin=record["margin"],
    )


def screen_further_starts(
    problem,
    table,
    primary,
    valid,
    *,
    primary_slots: int,
    integrator,
    max_steps: int,
    width: int,
    active=None,
):
    r"""The further primary starts of strongly coupled configurations, screened by Newton
    on the coarse discretisation ([`solve_batch`][] only): `(table, primary, rows)`, where
    each configuration keeps, after its first start, only the further ones whose coarse
    Newton run (with their budget and abandon rule, on [`lanes`][]) ends on a stable root,
    moved to that root, in their order.

    On the paper robot a further start that wanders costs the lanes five to twelve fine
    Newton steps before it is given up, and one that converges up to ten; a coarse Newton
    step (`COARSE_STEPS` Tsit5 steps per section against six) costs about a third of a fine
    one there. Measured on the second starts of 2 000 random actuations (324 have one): the
    89 whose fine Newton run ended on another stable root all ended on a stable root on the
    coarse discretisation too (as did 8 more); the 227 that the screen drops took 6.6 fine
    steps each. The coarse runs stop at `SCREEN_TOLERANCE`: their root lies about 2e-3 from
    the fine one anyway (the fine steps after it were the same at 1e-10, 1e-6 and 1e-4), and
    they compute no energy or boundary form (a start the focal determinant alone calls
    stable is kept). Where the coarse discretisation is nearly the fine one (weakly coupled
    robots) the screen would cost about as much as it saves, so only a chunk with a
    configuration above `STRONG_COUPLING` is screened (a branch of the whole chunk), and
    `solve_batch` compiles it only for robots whose `_guess.coupling_bound` exceeds that.

    `table`: `(N, starts, unknowns)`, the primary starts first; `primary`: `(N,)` how many
    of the `primary_slots` are real; `problem(e, scale)` as for [`lanes`][]. Also returns
    `(N, starts)`: the row of the table given that each row of the new one came from (so
    that a start index reads the same with and without the screen).
    """
    N, K, k = table.shape
    F = primary_slots - 1
    identity = jnp.broadcast_to(jnp.arange(K), (N, K))
    if F < 1:
        return table, primary, identity
    owner = jnp.repeat(jnp.arange(N), F)
    rows = table[:, 1 : 1 + F]
    real = (jnp.arange(1, 1 + F)[None, :] < primary[:, None]) & valid[:, None]

    def screen(table, primary, index):
        found = lanes(
            lambda j, scale: problem(owner[j], scale),
            rows.reshape(N * F, 1, k),
            jnp.zeros(N * F, int),
            real.reshape(-1),
            warm=True,
            branch="nearest",
            primary_slots=0,
            integrator=coarse_integrator(integrator),
            substeps=1,
            rtol=SCREEN_TOLERANCE,
            atol=SCREEN_TOLERANCE,
            max_steps=max_steps,
            lanes=width,
            active=active,
            further=True,
            energy=False,
        )
        keep = found["stable"].reshape(N, F) & real
        moved = jnp.where(keep[..., None], found["x"].reshape(N, F, k), rows)
        # The kept starts first, in their order; the others after them (not run).
        order = jnp.argsort(~keep, axis=1, stable=True)
        moved = jnp.take_along_axis(moved, order[..., None], axis=1)
        first = jnp.minimum(primary, 1)
        return (
            table.at[:, 1 : 1 + F].set(moved),
            first + jnp.sum(keep, axis=1),
            index.at[:, 1 : 1 + F].set(1 + order),
        )

    coupling = jax.vmap(lambda e: coupling_angle(problem(e, 1.0)[2]))(jnp.arange(N))
    strong = jnp.any(valid & (coupling > STRONG_COUPLING))
    return jax.lax.cond(strong, screen, lambda *a: a, table, primary, identity)
