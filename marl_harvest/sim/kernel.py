"""The rules of docs/rules.md §3–5, once: per-row loops over plain arrays.

Every function here works on numpy arrays of a batch of ``B`` instances and loops over the
rows; row ``b``'s result depends on row ``b`` alone. :class:`marl_harvest.sim.HarvestSim`
owns the arrays (numpy arrays, or torch tensors viewed through ``.numpy()`` without a copy)
and calls these functions for one instance (the environments, the exact solver, replays)
and for batches of thousands (training) alike.

The kernels are compiled by numba when it is installed (``cache=True``: compiled once per
machine, then loaded from numba's on-disk cache) and run as plain Python otherwise, which
gives the same results far more slowly. The arithmetic is written in the order of the
array code it replaced (``sqrt((x*x + y*y) + z*z)``, then :func:`marl_harvest.problem.action_end`
itself), so float64 results are the same to the bit. Floating constants come in as arguments
of the arrays' dtype, so a float32 simulator computes in float32 throughout.

Actions are not checked for legality here (:meth:`HarvestSim.check` does that); indices are
checked for range before anything is written (``step`` returns the first bad row), because
a compiled loop does not check bounds.
"""

from __future__ import annotations

import numpy as np

from marl_harvest.problem import action_end, travel_time, yield_time

try:  # the kernels below are plain Python too; numba only makes them fast
    from numba import njit
    from numba.extending import register_jitable
except ImportError:  # pragma: no cover - exercised only where numba is missing

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        return (lambda f: f) if not args or not callable(args[0]) else args[0]

    def register_jitable(f):  # type: ignore[no-redef]
        return f


# The duration model stays in marl_harvest.problem (docs/rules.md §3), callable from the
# kernels as it is. numba's cache is keyed on this file: after changing the model there,
# touch this file (tests/test_simulator.py replays plans against the validator, which catches
# a stale cache).
register_jitable(travel_time)
register_jitable(action_end)
register_jitable(yield_time)

#: ``miss`` codes (docs/rules.md §8): the arm's current attempt will fail (its apple is held
#: until the attempt ends), or has failed (the apple is free again; the arm stands at it).
FAILING = 1
MISSED = 2


@njit(cache=True)
def _zone(arms, now, pending, open_ended, b, a):  # pragma: no cover - compiled
    """(busy, lo, hi) of arm a in row b: a busy arm occupies its action's interval of heights,
    an idle one the point where it stands (docs/rules.md §4). Open-ended moves stay busy until
    the backend ends them."""
    busy = arms[b, a, 5] > now[b] or (open_ended and pending[b, a])
    if busy:
        return True, arms[b, a, 3], arms[b, a, 4]
    return False, arms[b, a, 2], arms[b, a, 2]


@njit(cache=True)
def _make_room(
    arms, waiting, claimed, tz, step, rail_lo, rail_hi, b, yield_z
):  # pragma: no cover - compiled
    """A stall in row b (docs/rules.md §5): make room for the lowest-index unpicked target j.

    Its *taker* is the arm c that needs the least rail travel of the others to reach it: the
    arms below c must stand ``step`` apart under ``z_j``, those above ``step`` apart over it,
    within the rail (ties: the lowest c). Of the arms not yet where they must be, the lowest
    below c (else the highest above c) yields now, to its height; that move is always clear,
    since its outer neighbour already stands where it must. ``yield_z[b, a]`` gets it (NaN
    elsewhere)."""
    m = arms.shape[1]
    n = claimed.shape[1]
    j = -1
    for i in range(n):
        if not claimed[b, i]:
            j = i
            break
    if j < 0:
        return
    z = tz[b, j]
    best = np.inf
    c = -1
    for k in range(m):
        if z - k * step < rail_lo[b] or z + (m - 1 - k) * step > rail_hi[b]:
            continue
        cost = 0.0
        for d in range(m):
            if d < k:
                cost += max(0.0, arms[b, d, 2] - (z - (k - d) * step))
            elif d > k:
                cost += max(0.0, (z + (d - k) * step) - arms[b, d, 2])
        if cost < best:
            best = cost
            c = k
    if c < 0:
        return
    # Each bound is compared as stored, in the arrays' dtype (float32 in training), so an arm
    # that yielded to its bound stands exactly at it, and every yield moves.
    for d in range(c):
        yield_z[b, d] = z - (c - d) * step
        if arms[b, d, 2] > yield_z[b, d]:
            if waiting[b, d]:
                yield_z[b, d] = np.nan
            return
        yield_z[b, d] = np.nan
    for d in range(m - 1, c, -1):
        yield_z[b, d] = z + (d - c) * step
        if arms[b, d, 2] < yield_z[b, d]:
            if waiting[b, d]:
                yield_z[b, d] = np.nan
            return
        yield_z[b, d] = np.nan


@njit(cache=True)
def decision(
    arms, now, waiting, done, claimed, blocked, pending, tz, margin, open_ended,
    step, rail_lo, rail_hi, retry_at_once, miss, current, busy, lo, hi, legal, wait_ok, yield_z,
):  # fmt: skip  # pragma: no cover - compiled
    """Fill the zones ``busy, lo, hi`` (B, m) and the masks ``legal`` (B, m, n) and ``wait_ok``
    (B, m) of the current decision (see :meth:`HarvestSim.masks`).

    ``legal[b, a, j]``: arm a is idle and undecided, target j is unclaimed, and j's height is
    more than margin above the zone of arm a-1 and more than margin below that of arm a+1
    (zones are disjoint and ordered by arm, so only the neighbours can block), compared in the
    validator's form ``z - hi > margin``. With ``open_ended``, targets the backend refused to an
    arm (``blocked``) stay shut unless nothing else could move. ``wait_ok[b, a]``: arm a is idle
    and undecided, and has no legal target or some other arm is busy or has one.
    """
    B, m, n = legal.shape
    inf = np.inf
    for b in range(B):
        for a in range(m):
            busy[b, a], lo[b, a], hi[b, a] = _zone(arms, now, pending, open_ended, b, a)
        any_busy = False
        any_open = False
        for a in range(m):
            any_busy = any_busy or busy[b, a]
            idle = not (busy[b, a] or waiting[b, a] or done[b])
            below = hi[b, a - 1] if a > 0 else -inf
            above = lo[b, a + 1] if a < m - 1 else inf
            mg = margin[b]
            for j in range(n):
                z = tz[b, j]
                ok = idle and not claimed[b, j] and z - below > mg and above - z > mg
                legal[b, a, j] = ok
                if ok and open_ended and not blocked[b, a, j]:
                    any_open = True
        if open_ended and (any_open or any_busy):  # refused targets stay shut
            for a in range(m):
                for j in range(n):
                    legal[b, a, j] = legal[b, a, j] and not blocked[b, a, j]
        if retry_at_once:  # docs/rules.md §8: a failed grasp is retried by its arm, at once
            for a in range(m):
                if miss[b, a] == MISSED and current[b, a] < n:
                    j0 = current[b, a]
                    for j in range(n):
                        if j != j0:
                            legal[b, a, j] = False
                    for c in range(m):
                        if c != a:
                            legal[b, c, j0] = False
        count = 0
        for a in range(m):
            ready = False
            for j in range(n):
                ready = ready or legal[b, a, j]
            wait_ok[b, a] = ready  # kept for the second pass
            count += busy[b, a] or ready
        for a in range(m):
            ready = wait_ok[b, a]
            idle = not (busy[b, a] or waiting[b, a] or done[b])
            others = count - (busy[b, a] or ready) > 0
            must_retry = retry_at_once and ready and miss[b, a] == MISSED
            wait_ok[b, a] = idle and (not ready or others) and not must_retry
            yield_z[b, a] = np.nan
        if count == 0 and not done[b] and margin[b] > 0:  # a stall: nobody can move
            _make_room(arms, waiting, claimed, tz, step[b], rail_lo, rail_hi, b, yield_z)


@njit(cache=True)
def _advance(
    arms, waiting, pending, now, actor, done, truncated, n_left, open_ended, b, active,
    rtol, one,
):  # fmt: skip  # pragma: no cover - compiled
    """End row b's instant once no idle arm is undecided; the arms that waited wake up.

    Actions ending within ``rtol`` of the next instant end *at* it, so float rounding does
    not decide who is idle at the same instant. Pending moves (open-ended) end only through
    :func:`finish`, so they hold time still. A row where nothing can ever happen again (no arm
    busy, every idle arm waited, no yield possible) is truncated: margin > 0 only, and only
    for an instance no yield can complete.
    """
    m = arms.shape[1]
    inf = np.inf
    finished = n_left[b] == 0
    tmin = inf
    any_pending = False
    for a in range(m):
        asleep = waiting[b, a] or (open_ended and pending[b, a])
        any_pending = any_pending or pending[b, a]
        c = inf if asleep else arms[b, a, 5]
        if c < tmin:
            tmin = c
    advance = tmin > now[b] and active and not finished
    never = tmin == inf
    stuck = advance and never and not (open_ended and any_pending)
    go = advance and not never
    if go:
        now[b] = tmin
    t = now[b]
    near = t + rtol * (abs(t) + one)
    best = inf
    k = 0
    for a in range(m):
        asleep = waiting[b, a] or (open_ended and pending[b, a])
        woke = waiting[b, a] and go
        arrive = go and (woke or arms[b, a, 5] <= near)
        if arrive and not (open_ended and pending[b, a]):
            arms[b, a, 5] = t
        if woke:
            waiting[b, a] = False
        c = inf if asleep and not woke else arms[b, a, 5]
        if c < best:  # argmin: the first of the earliest
            best = c
            k = a
    actor[b] = k
    if stuck:
        truncated[b] = True
    if finished or stuck:
        done[b] = True


@njit(cache=True)
def step(
    targets, velocity, grasp_time, action, arm, rows, duration, failed, yield_z,
    has_rows, has_duration, has_failed, open_ended, t, rtol, one_rtol, one, reward,
    has_outcomes, outcome_failed, outcome_factor,
    arms, current, waiting, claimed, done, truncated, n_left, now, makespan, actor,
    pending, origin, pending_col, log_arm, log_action, log_time, log_z,
    attempts, miss, shown, log_end, log_missed,
):  # fmt: skip  # pragma: no cover - compiled
    """Apply one decision per row (see :meth:`HarvestSim.step`): ``action[b]`` (a target, or
    WAIT = n) of arm ``arm[b]``; rows that are done, or where ``has_rows`` and not ``rows[b]``,
    are left as they are. WAIT of an arm with a finite ``yield_z[b, arm]`` is a yield to that
    height (logged as ``YIELD = 2n + 1``, its height in ``log_z``). Writes the reward (minus
    the growth of the makespan) into ``reward`` and the decision into column ``t`` of the log.

    With ``has_outcomes`` (docs/rules.md §8) a pick's attempt ``attempts[b, a]`` on its apple
    takes ``outcome_factor`` times its nominal duration and fails where ``outcome_failed`` says
    so: the arm ends at the apple, which stays claimed until the attempt ends (:func:`_release`)
    and is not counted as picked. ``shown`` gets the nominal end (what observations show),
    ``log_end`` the realised one, ``log_missed`` the failure.

    Returns -1, or the first active row whose action or arm is out of range (nothing is written
    then).
    """
    attempts_drawn = outcome_failed.shape[2]
    B, m, _ = arms.shape
    n = claimed.shape[1]
    for b in range(B):
        if not done[b] and (not has_rows or rows[b]):
            if not (0 <= action[b] <= n and 0 <= arm[b] < m):
                return b
    for b in range(B):
        active = not done[b] and (not has_rows or rows[b])
        a = action[b]
        k = arm[b]
        t0 = now[b]
        log_time[b, t] = t0
        reward[b] = makespan[b] - makespan[b]
        if not active:
            log_arm[b, t] = -1
            log_action[b, t] = -1
        elif a == n and np.isnan(yield_z[b, k]):  # WAIT
            waiting[b, k] = True
            log_arm[b, t] = k
            log_action[b, t] = a
        else:
            slide = a == n  # a yield: along the rail, no grasp
            px, py, pz = arms[b, k, 0], arms[b, k, 1], arms[b, k, 2]
            if slide:
                qx, qy, qz = px, py, yield_z[b, k]
                log_z[b, t] = qz
            else:
                qx, qy, qz = targets[b, a, 0], targets[b, a, 1], targets[b, a, 2]
            if has_duration:
                end = t0 + duration[b]
            elif slide:
                end = t0 + yield_time(qz - pz, velocity[b])
            else:
                dx, dy, dz = qx - px, qy - py, qz - pz
                end = action_end(t0, np.sqrt(dx * dx + dy * dy + dz * dz), velocity[b],
                                 grasp_time[b])  # fmt: skip
            bad = has_failed and failed[b]
            shown[b, k] = end
            missed = False
            if has_outcomes and not (slide or bad):
                at = attempts[b, a]
                attempts[b, a] = at + 1
                if at < attempts_drawn:
                    end = t0 + (end - t0) * outcome_factor[b, a, at]
                    missed = outcome_failed[b, a, at]
            miss[b, k] = FAILING if missed else 0
            log_end[b, t] = end
            log_missed[b, t] = missed
            if bad:  # a rejected move ends where it began
                qx, qy = px, py
            arms[b, k, 0], arms[b, k, 1] = qx, qy
            arms[b, k, 2] = pz if bad else qz
            arms[b, k, 3] = min(pz, qz)
            arms[b, k, 4] = max(pz, qz)
            arms[b, k, 5] = end
            current[b, k] = a  # n for a yield: no target
            log_arm[b, t] = k
            code = n + 1 + n if slide else a
            log_action[b, t] = code + n + 1 if bad else code
            if open_ended:
                # The move's outcome is the physics' to tell (finish()); ``end`` is only the
                # analytic estimate that observations show as "busy until".
                pending[b, k] = True
                origin[b, k, 0], origin[b, k, 1], origin[b, k, 2] = px, py, pz
                pending_col[b, k] = t
                if not slide:
                    claimed[b, a] = True
            else:
                # A zero-duration action is "the next moment some arm finishes an action" for
                # the arms already waiting at this instant: they wake and decide again.
                if end <= t0 * one_rtol + rtol:
                    for j in range(m):
                        waiting[b, j] = False
                if not (bad or slide):
                    claimed[b, a] = True
                    if not missed:
                        n_left[b] -= 1
                ms = makespan[b]
                new_ms = ms if ms >= end else end
                reward[b] = ms - new_ms
                makespan[b] = new_ms
        _advance(arms, waiting, pending, now, actor, done, truncated, n_left, open_ended, b,
                 active, rtol, one)  # fmt: skip
        if has_outcomes:
            _release(arms, now, pending, miss, current, claimed, b)
    return -1


@njit(cache=True)
def _release(arms, now, pending, miss, current, claimed, b):  # pragma: no cover - compiled
    """Row b: every arm whose failing attempt has ended lets its apple go (docs/rules.md §8)."""
    n = claimed.shape[1]
    for a in range(arms.shape[1]):
        if miss[b, a] == FAILING and not pending[b, a] and arms[b, a, 5] <= now[b]:
            if current[b, a] < n:
                claimed[b, current[b, a]] = False
            miss[b, a] = MISSED


@njit(cache=True)
def finish(
    end, failed, rtol, one_rtol, one, reward,
    arms, current, waiting, claimed, blocked, done, truncated, n_left, now, makespan, actor,
    pending, origin, pending_col, log_action, attempts, miss, shown, log_end, log_missed,
):  # fmt: skip  # pragma: no cover - compiled
    """End open-ended moves (see :meth:`HarvestSim.finish`): ``end[b, a]`` is when arm a's
    pending move ended (inf: still going), ``failed[b, a]`` whether the physics rejected it (the
    arm is back where it began, its target free again and blocked for that arm until some move
    of the row succeeds, and the log marks it ``n + 1 + target``). Then time advances."""
    B, m, _ = arms.shape
    n = claimed.shape[1]
    for b in range(B):
        ms = makespan[b]
        new_ms = ms
        success = False
        instant = False
        t0 = now[b]
        for a in range(m):
            if not (pending[b, a] and np.isfinite(end[b, a])):
                continue
            e = end[b, a]
            arms[b, a, 5] = e
            shown[b, a] = e
            pending[b, a] = False
            col = pending_col[b, a]
            logged = 0 <= col < log_action.shape[1]  # (a log compacted since: not there)
            if logged:
                log_end[b, col] = e
            if e > new_ms:
                new_ms = e
            if e <= t0 * one_rtol + rtol:
                instant = True
            if failed[b, a]:
                arms[b, a, 0], arms[b, a, 1], arms[b, a, 2] = (
                    origin[b, a, 0],
                    origin[b, a, 1],
                    origin[b, a, 2],
                )
                j = current[b, a]
                if j < n:
                    claimed[b, j] = False
                    blocked[b, a, j] = True
                    if attempts[b, j] > 0:  # drawn at the start: the grasp never happened
                        attempts[b, j] -= 1
                miss[b, a] = 0
                if logged:
                    log_action[b, col] += n + 1
                    log_missed[b, col] = False
            elif miss[b, a] == FAILING:  # it got there, and the grasp failed (§8)
                success = True
                if current[b, a] < n:
                    claimed[b, current[b, a]] = False
                miss[b, a] = MISSED
            else:
                success = True
                if current[b, a] < n:  # not a yield
                    n_left[b] -= 1
        if success:  # the world has changed: refused targets may be tried again
            for a in range(m):
                for j in range(n):
                    blocked[b, a, j] = False
            for a in range(m):  # ...except those refused just now
                if failed[b, a] and np.isfinite(end[b, a]) and current[b, a] < n:
                    blocked[b, a, current[b, a]] = True
        reward[b] = ms - new_ms
        makespan[b] = new_ms
        if instant:  # a move ended at this very instant: the arms that waited decide again
            for a in range(m):
                waiting[b, a] = False
        _advance(arms, waiting, pending, now, actor, done, truncated, n_left, True, b,
                 not done[b], rtol, one)  # fmt: skip


@njit(cache=True)
def features(
    arms, now, pending, open_ended, claimed, current, shown, obs,
    at_targets, target_width, free_at, picking_at, picked_at,
    at_arms, arm_width, xyz_at, zone_low_at, zone_high_at, busy_until_at, at_now,
):  # fmt: skip  # pragma: no cover - compiled
    """Write the dynamic columns of the observations ``obs`` (B, m, obs_dim): each target's
    free / being picked / picked flags, each arm's position, zone and busy-until, and the time,
    the same values in every arm's row (the layout's offsets come from
    :mod:`marl_harvest.sim.features`; the static columns are written once by the caller)."""
    B, m, _ = obs.shape
    n = claimed.shape[1]
    picking = np.zeros(n, dtype=np.bool_)
    for b in range(B):
        t = now[b]
        picking[:] = False
        for a in range(m):
            busy, lo, hi = _zone(arms, now, pending, open_ended, b, a)
            if busy and current[b, a] < n:
                picking[current[b, a]] = True
            c = shown[b, a]  # the nominal end: a realised one is not known in advance (§8)
            c = c if busy and c > t else t
            for r in range(m):
                at = at_arms + a * arm_width
                obs[b, r, at + xyz_at] = arms[b, a, 0]
                obs[b, r, at + xyz_at + 1] = arms[b, a, 1]
                obs[b, r, at + xyz_at + 2] = arms[b, a, 2]
                obs[b, r, at + zone_low_at] = lo
                obs[b, r, at + zone_high_at] = hi
                obs[b, r, at + busy_until_at] = c
        for j in range(n):
            at = at_targets + j * target_width
            cl = claimed[b, j]
            pk = picking[j]
            for r in range(m):
                obs[b, r, at + free_at] = 0.0 if cl else 1.0
                obs[b, r, at + picking_at] = 1.0 if pk else 0.0
                obs[b, r, at + picked_at] = 1.0 if cl and not pk else 0.0
        for r in range(m):
            obs[b, r, at_now] = t
