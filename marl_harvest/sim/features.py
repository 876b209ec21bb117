"""The observation and state layout, named once: every writer and reader indexes through here.

A policy's weights are tied to the positions of its inputs, so the layout is versioned:
``OBSERVATION_LAYOUT_VERSION`` is saved in every policy file and checked when one is loaded.
Change any group, field or order below and bump it; policies trained on the old layout are
then refused instead of silently reading the wrong features.

Observation of one arm (the same layout for every arm), flat, in this order:

* ``targets`` (n, TARGET_FEATURES): x, y, z, free, being picked, picked;
* ``arms`` (m, ARM_FEATURES), in index order: x, y, z, zone low, zone high, busy until;
* ``me`` (m): a one-hot of the observing arm;
* ``now`` (1): the current time;
* ``margin`` (1): the instance's margin (layout 2 on), so one policy plans at any margin.

State (for centralised critics and the single policy): ``targets`` and ``arms`` as in the
observation, then ``waiting`` (m, 1 = the arm chose WAIT at this instant), ``actor`` (m, a
one-hot of the arm that decides now), ``now`` (1) and ``margin`` (1).

Layouts: 1, without ``margin``; 2, with it (``policies.model.upgrade_policy`` turns a layout-1
policy into a layout-2 one that decides the same, its margin input weights at zero).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

#: Bump on any change below; saved in every policy file (see ``policies.model.load_policy``).
OBSERVATION_LAYOUT_VERSION = 2

# ---------------------------------------------------------------- per target
TARGET_FIELDS = ("x", "y", "z", "free", "being_picked", "picked")
TARGET_FEATURES = len(TARGET_FIELDS)
TARGET_XYZ = slice(0, 3)  # static coordinates, what the encoder embeds
TARGET_FREE = 3  # not yet started by any arm
TARGET_BEING_PICKED = 4  # started, and its arm is still busy with it
TARGET_PICKED = 5  # started, its arm is done with it
TARGET_STATUS = slice(3, 6)  # free, being picked, picked

# ---------------------------------------------------------------- per arm
ARM_FIELDS = ("x", "y", "z", "zone_low", "zone_high", "busy_until")
ARM_FEATURES = len(ARM_FIELDS)
ARM_XYZ = slice(0, 3)  # where the arm is, or will be when its current action ends
ARM_ZONE_LOW = 3  # the heights it occupies: its action's interval while busy, else a point
ARM_ZONE_HIGH = 4
ARM_BUSY_UNTIL = 5  # when it is next idle (now, for an idle arm)

# ---------------------------------------------------------------- inside an xyz group
HORIZONTAL = slice(0, 2)  # x, y
HEIGHT = slice(2, 3)  # z, kept as a trailing axis of width 1

#: The flat blocks in order: (name, rows per instance as "n", "m" or 1, features per row).
OBSERVATION_BLOCKS = (
    ("targets", "n", TARGET_FEATURES),
    ("arms", "m", ARM_FEATURES),
    ("me", "m", 1),
    ("now", 1, 1),
    ("margin", 1, 1),
)
STATE_BLOCKS = (
    ("targets", "n", TARGET_FEATURES),
    ("arms", "m", ARM_FEATURES),
    ("waiting", "m", 1),
    ("actor", "m", 1),
    ("now", 1, 1),
    ("margin", 1, 1),
)


def width(group: slice) -> int:
    """The number of features a group slice (e.g. ``TARGET_XYZ``) covers."""
    return group.stop - group.start


@lru_cache(maxsize=256)  # decoders ask once per decision
def _slices(blocks: tuple, n: int, m: int) -> tuple[tuple[str, slice], ...]:
    out, at = [], 0
    for name, rows, per in blocks:
        size = {"n": n, "m": m}.get(rows, rows) * per
        out.append((name, slice(at, at + size)))
        at += size
    return tuple(out)


def observation_slices(n: int, m: int) -> dict[str, slice]:
    """Where each block of an observation of n targets and m arms lies in the flat vector."""
    return dict(_slices(OBSERVATION_BLOCKS, n, m))


def state_slices(n: int, m: int) -> dict[str, slice]:
    """Where each block of a state of n targets and m arms lies in the flat vector."""
    return dict(_slices(STATE_BLOCKS, n, m))


def observation_dim(n: int, m: int) -> int:
    """The length of one arm's observation."""
    return _slices(OBSERVATION_BLOCKS, n, m)[-1][1].stop


def state_dim(n: int, m: int) -> int:
    """The length of one state."""
    return _slices(STATE_BLOCKS, n, m)[-1][1].stop


@lru_cache(maxsize=256)
def shared_prefix(n: int, m: int) -> tuple[slice, tuple[str, ...]]:
    """The leading blocks that the state copies from the observation (its targets and arms), as
    one slice of both, and the names of the state's blocks after it."""
    k = 0
    while k < len(STATE_BLOCKS) - 1 and OBSERVATION_BLOCKS[k] == STATE_BLOCKS[k]:
        k += 1
    stop = _slices(STATE_BLOCKS, n, m)[k][1].start
    return slice(0, stop), tuple(name for name, _, _ in STATE_BLOCKS[k:])


@lru_cache(maxsize=256)
def arms_in_observation(dim: int, n: int) -> int:
    """The number of arms m whose observation of n targets has length ``dim``.

    Observations do not carry m; a policy infers it from the width (ValueError if none fits).
    """
    base = observation_dim(n, 0)
    per_arm = observation_dim(n, 1) - base
    m = (dim - base) // per_arm
    if m < 0 or observation_dim(n, m) != dim:
        raise ValueError(f"observation of size {dim} does not fit {n} targets")
    return m


def _split(x: Any, blocks: tuple, n: int, m: int) -> dict[str, Any]:
    lead = x.shape[:-1]
    rows = {"n": n, "m": m}
    out = {}
    for (name, r, per), (_, s) in zip(blocks, _slices(blocks, n, m), strict=True):
        part = x[..., s]
        out[name] = part.reshape(*lead, rows[r], per) if per > 1 else part
    return out


def split_observation(obs: Any, n: int, m: int) -> dict[str, Any]:
    """The named blocks of observations (..., observation_dim), the inverse of writing them.

    ``targets`` (..., n, TARGET_FEATURES), ``arms`` (..., m, ARM_FEATURES), ``me`` (..., m)
    one-hot, ``now`` (..., 1).
    """
    return _split(obs, OBSERVATION_BLOCKS, n, m)


def split_state(state: Any, n: int, m: int) -> dict[str, Any]:
    """The named blocks of states (..., state_dim): ``targets``, ``arms`` (as in
    :func:`split_observation`), ``waiting`` (..., m), ``actor`` (..., m one-hot), ``now``."""
    return _split(state, STATE_BLOCKS, n, m)
