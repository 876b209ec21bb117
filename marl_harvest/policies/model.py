"""Pointer-network policies over the simulator's observations.

The models read only what the environments give an agent: the flat observation of one
arm (``HarvestSim.observations``, split by :func:`split_observation`) and its
``action_mask``, or the global state for critics and the single policy. So the same
weights act in the batched trainer and inside ``harvest_v0.env()`` (decentralised
execution).

* **Encoder** over the targets' static coordinates, computed once per episode:
  ``nazari`` (a per-node 1-d convolution, i.e. one shared linear map, as in Nazari et
  al. 2018 and the thesis) or ``attention`` (multi-head self-attention layers as in
  Kool et al. 2019).
* **Actor decoders** (multi-agent): one per arm, or one shared with an arm-id embedding
  (``share_decoders``), or one shared with a relative arm context and no arm ids
  (``arm_context="relative"``: the arm's role on the rail, alone, top, bottom or between two,
  its rail position and the free band of heights between its neighbours; it serves any arm
  count). A decoder forms a query from its arm's own state, its two neighbours on the rail
  (the only arms that can block it) and the mean embedding of the free targets, then points
  at targets whose keys add dynamic features (free, being picked, legal for me, height and
  distance from me) to the static embedding; WAIT has a learned key. The dynamic part of
  the scores is computed as (q W) . features, never as (states, n, d) keys.
* **Critic**: one network for all arms, reading the global ``state()``: V(s). The default
  (``critic="pointer"``) is a pointer-network critic: an encoder of the actors' architecture
  over the targets (its own copy, or the actors' own with ``pointer_shared``), whose
  embeddings carry each target's status, and attention glimpses over them from a query built
  from every arm's state and which arm decides. It is permutation-invariant in the targets and
  runs on any n and m. It predicts in normalised units (:class:`ValueNorm`, MAPPO's value
  normalisation), whose running statistics are saved with the weights. ``pooled`` is the
  earlier critic (pooled MLP features), kept so older policy files load.
* **Single policy** (the thesis's formulation): one shared decoder queried for every arm;
  it points at (arm, target) pairs or WAIT, with its own critic. With ``decoder="gru"`` the
  thesis's own network instead (Nazari et al.'s GRU decoder and critic,
  :mod:`marl_harvest.policies.thesis`), whose recurrent state decoding carries along.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal, cast, get_args, get_origin, get_type_hints

import torch
from torch import nn

from marl_harvest.fields import knob
from marl_harvest.policies import thesis
from marl_harvest.policies.thesis import Carry
from marl_harvest.problem import HarvestError
from marl_harvest.scenario import MAX_ARMS
from marl_harvest.sim import features as feat
from marl_harvest.sim import split_observation, split_state

Tensor = torch.Tensor


#: The choices of the architecture's fields, defined once: the configs check them with
#: :func:`choice_problem` and the command line lists them (``fields.add_dataclass_arguments``).
FormulationKind = Literal["multi", "single"]
EncoderKind = Literal["attention", "nazari"]
ArmContext = Literal["id", "relative"]
CriticKind = Literal["pointer", "pointer_shared", "pooled"]
DecoderKind = Literal["pointer", "gru"]


def choice_problem(value: object, kind: object) -> str | None:
    """None when ``value`` is one of the ``Literal`` type ``kind``'s choices, else what is
    wrong ("must be one of (...), got ...")."""
    ok = get_args(kind)
    if isinstance(value, str) and value in ok:
        return None
    return f"must be one of {ok}, got {value!r}"


@dataclass
class Architecture:
    """The network's shape, defined once: :class:`PolicyConfig` (saved in every policy file)
    and the training config both inherit these fields."""

    formulation: FormulationKind = knob(
        "multi",
        "multi: per-arm actors on their own observation | single: the thesis's one "
        "pointer network over (arm, target) pairs",
    )
    encoder: EncoderKind = knob(
        "attention", "attention (Kool et al.) | nazari (1-d conv embedding)"
    )
    share_decoders: bool = knob(False, "one decoder with an arm-id embedding, for every arm")
    arm_context: ArmContext = knob(
        "id",
        "id: a shared decoder adds an arm-id embedding | relative: no arm id, but where the arm "
        "is on the rail and the free band of heights between its neighbours (any arm count; "
        "needs share_decoders)",
    )
    embed_dim: int = knob(128, "width of the target and arm embeddings")
    hidden_dim: int = knob(128, "width of the feed-forward layers")
    n_layers: int = knob(3, "attention layers of the encoder")
    critic: CriticKind = knob(
        "pointer",
        "pointer (attention glimpses over its own encoder's target embeddings) | "
        "pointer_shared (over the actors' encoder) | pooled (the earlier MLP critic)",
    )
    decoder: DecoderKind = knob(
        "pointer",
        "pointer (the project's) | gru (the thesis's: Nazari et al.'s GRU decoder; single only)",
    )


@dataclass
class PolicyConfig(Architecture):
    """Architecture of a policy. Saved with its weights so a file is self-describing."""

    n_heads: int = 8
    n_arms: int = 2  # decoders built when not shared
    max_arms: int = 8  # size of the arm-id embedding table
    tanh_clip: float = 10.0

    def __post_init__(self) -> None:
        for key in (*SIZE_LIMITS, "tanh_clip"):  # before anything divides by a size or builds
            problem = size_problem(key, getattr(self, key))
            if problem:
                raise ValueError(f"{key}: {problem}")
        check_choices(self, ValueError)
        if self.embed_dim % self.n_heads:
            raise ValueError("embed_dim must be a multiple of n_heads")
        if self.decoder == "gru":
            thesis.check_config(self)
        if self.arm_context == "relative" and not formulation_of(self).one_decoder(self):
            raise ValueError("arm_context 'relative' needs share_decoders (one decoder, any arm)")


@functools.cache
def _choice_fields(cls: type) -> tuple[tuple[str, object], ...]:
    """The fields of ``cls`` typed with a ``Literal``, with their types (resolved once)."""
    return tuple((k, t) for k, t in get_type_hints(cls).items() if get_origin(t) is Literal)


def check_choices(cfg: object, error: type[Exception], flag: bool = False) -> None:
    """``error`` (one line) for the first field of the dataclass ``cfg`` typed with a
    ``Literal`` whose value is not one of its choices (the ``--flag`` name when ``flag``)."""
    for key, kind in _choice_fields(cast(Any, type(cfg))):
        problem = choice_problem(getattr(cfg, key), kind)
        if problem:
            raise error(f"--{key.replace('_', '-')}: {problem}" if flag else f"{key} {problem}")


#: The documented range (inclusive) of every size of a policy: a config beyond them (a policy
#: file's, a training run's) is refused before any module is built, so none can take minutes or
#: GiB to build (the largest, 64 per-arm decoders, has 39 M weights, 150 MiB, and builds in
#: under a second; the shipped policies are 128 wide with 3 layers).
SIZE_LIMITS = {"embed_dim": (1, 256), "hidden_dim": (1, 512), "n_layers": (0, 6),
               "n_heads": (1, 64), "n_arms": (1, MAX_ARMS), "max_arms": (1, MAX_ARMS)}  # fmt: skip
#: ``tanh_clip`` lies in (0, TANH_CLIP_MAX]: the logits stay far from float32's overflow.
TANH_CLIP_MAX = 100.0


def size_problem(key: str, value: object) -> str | None:
    """What is wrong with ``value`` for the size or the clip ``key`` (None: nothing). A bool, a
    float or a tensor where an int belongs is wrong, whatever its value."""
    if key == "tanh_clip":
        number = isinstance(value, int | float) and not isinstance(value, bool)
        v = cast(float, value)
        if not (number and math.isfinite(v) and 0 < v <= TANH_CLIP_MAX):
            return f"must be a finite number in (0, {TANH_CLIP_MAX:g}], got {value!r:.40}"
        return None
    lo, hi = SIZE_LIMITS[key]
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        return f"must be an integer in {lo}..{hi}, got {value!r:.40}"
    return None


#: The critic architectures (``Architecture.critic``).
CRITICS = get_args(CriticKind)
#: How a decoder knows which arm it decides for (``Architecture.arm_context``).
ARM_CONTEXTS = get_args(ArmContext)


class Encoder(nn.Module):
    """Static target embeddings (B, n, d) from coordinates (B, n, 3)."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        xyz = feat.width(feat.TARGET_XYZ)
        self.embed = nn.Linear(xyz, d)  # == Conv1d(xyz, d, kernel_size=1)
        self.layers = nn.ModuleList()
        if cfg.encoder == "attention":
            for _ in range(cfg.n_layers):
                self.layers.append(
                    nn.TransformerEncoderLayer(
                        d,
                        cfg.n_heads,
                        dim_feedforward=4 * cfg.hidden_dim,
                        dropout=0.0,
                        batch_first=True,
                    )  # fmt: skip
                )

    def forward(self, xyz: Tensor) -> Tensor:
        h = self.embed(xyz)
        for layer in self.layers:
            h = layer(h)
        return h


#: Own features, then the neighbour below and above (features + a present flag), then the
#: margin (observation layout 2 on).
ARM_IN = feat.ARM_FEATURES + 2 * (feat.ARM_FEATURES + 1) + 1
#: Where layout 1's arm context ended: the margin's column is inserted there on upgrade.
_ARM_IN_LAYOUT_1 = ARM_IN - 1
#: The relative arm context's rail features (see :func:`rail_context`).
RAIL_IN = 4
#: The target's status (free, being picked, picked), legal, dz, horizontal distance, distance.
DYN_IN = feat.width(feat.TARGET_STATUS) + 4


def _arm_context(arms: Tensor, k: Tensor, now: Tensor, margin: Tensor) -> Tensor:
    """(B, ARM_IN): arm k's features and its neighbours', times relative to now, and the
    margin (B,)."""
    B, m, _ = arms.shape
    rel = arms.clone()
    busy = feat.ARM_BUSY_UNTIL
    rel[..., busy] = rel[..., busy] - now[:, None]  # busy until -> remaining busy time
    ar = torch.arange(B, device=arms.device)
    own = rel[ar, k]
    parts = [own]
    for off in (-1, 1):
        j = k + off
        ok = (j >= 0) & (j < m)
        nb = rel[ar, j.clamp(0, m - 1)] * ok[:, None]
        parts += [nb, ok[:, None].to(arms.dtype)]
    parts.append(margin[:, None].to(arms.dtype))
    return torch.cat(parts, 1)


def rail_context(arms: Tensor, targets: Tensor, k: Tensor) -> Tensor:
    """(B, RAIL_IN): where arm k is on the rail, with no arm id, so one decoder serves any m.

    Its rail position (k + 0.5) / m (its home height in the default scenario, in (0, 1) for
    every m); the free band of heights between its neighbours' zones (the floor and ceiling of
    the targets where it has none), as offsets from its own height; and the share of the free
    targets inside that band, the ones only it can reach now."""
    B, m, _ = arms.shape
    ar = torch.arange(B, device=arms.device)
    z = arms[ar, k, feat.ARM_XYZ.start + 2]
    tz = targets[..., feat.TARGET_XYZ.start + 2]
    free = targets[..., feat.TARGET_FREE]
    floor = torch.minimum(tz.amin(1), z)
    ceiling = torch.maximum(tz.amax(1), z)
    below, above = k - 1, k + 1
    low = torch.where(below >= 0, arms[ar, below.clamp(0, m - 1), feat.ARM_ZONE_HIGH], floor)
    high = torch.where(above < m, arms[ar, above.clamp(0, m - 1), feat.ARM_ZONE_LOW], ceiling)
    # A neighbour's zone bounds the band exclusively (clear means not touching), the targets'
    # floor and ceiling inclusively.
    above_low = torch.where((below >= 0)[:, None], tz > low[:, None], tz >= low[:, None])
    below_high = torch.where((above < m)[:, None], tz < high[:, None], tz <= high[:, None])
    inside = (above_low & below_high).to(free.dtype) * free
    share = inside.sum(1) / free.sum(1).clamp(min=1.0)
    pos = (k.to(arms.dtype) + 0.5) / m
    return torch.stack([pos, low - z, high - z, share], 1)


#: Roles on the rail (:func:`arm_role`): alone, top, bottom, between two neighbours.
ROLES = 4


def arm_role(k: Tensor, m: int) -> Tensor:
    """Each arm's role among m: 0 alone, 1 top (a neighbour below only), 2 bottom (one above
    only), 3 between two. For two arms these are the arm ids; more arms add middle ones."""
    return (k > 0).long() + 2 * (k < m - 1).long()


class RowGroups:
    """Rows of many states over few instances (``row[i]``: the instance of state i), laid out
    as (instances, L) with L the most states of one instance, so a product with per-instance
    tensors (B, n, d) is one batched matmul instead of a gather of (N, n, d) copies.

    The products are the same sums as with the gathered copies, in the same order per entry."""

    def __init__(self, row: Tensor, instances: int) -> None:
        N = row.shape[0]
        counts = torch.bincount(row, minlength=instances)
        order = torch.argsort(row, stable=True)
        starts = counts.cumsum(0) - counts
        pos = torch.empty_like(row)
        pos[order] = torch.arange(N, device=row.device) - starts[row[order]]
        self.row, self.pos, self.instances = row, pos, instances
        self.width = int(counts.max()) if N else 0  # the layout's L, once per loss call

    def pad(self, x: Tensor) -> Tensor:
        """(N, ...) -> (instances, L, ...), zeros where an instance has fewer states."""
        out = x.new_zeros(self.instances, self.width, *x.shape[1:])
        return out.index_put((self.row, self.pos), x)

    def take(self, y: Tensor) -> Tensor:
        """(instances, L, ...) -> (N, ...): each state's entry."""
        return y[self.row, self.pos]


def _per_row(x: Tensor, per_instance: Tensor, groups: RowGroups | None) -> Tensor:
    """x (N, n) times per_instance (B, n, d) of each row's instance -> (N, d)."""
    if groups is None:
        return torch.bmm(x[:, None, :], per_instance)[:, 0]
    return groups.take(torch.bmm(groups.pad(x), per_instance))


def _per_row_t(q: Tensor, per_instance: Tensor, groups: RowGroups | None) -> Tensor:
    """q (N, d) dotted with per_instance (B, n, d) of each row's instance -> (N, n)."""
    if groups is None:
        return torch.bmm(per_instance, q[:, :, None])[..., 0]
    return groups.take(torch.bmm(groups.pad(q), per_instance.transpose(1, 2)))


def _dynamic(targets: Tensor, me: Tensor, legal: Tensor) -> Tensor:
    """(B, n, DYN_IN) per-target features as seen from an arm at ``me`` (B, 3)."""
    diff = targets[..., feat.TARGET_XYZ] - me[:, None, :]
    return torch.cat(
        [
            targets[..., feat.TARGET_STATUS],
            legal[..., None].to(targets.dtype),
            diff[..., feat.HEIGHT],
            diff[..., feat.HORIZONTAL].norm(dim=-1, keepdim=True),
            diff.norm(dim=-1, keepdim=True),
        ],
        -1,
    )


class Decoder(nn.Module):
    """Points from one arm's context at the targets and WAIT: logits (B, n + 1).

    A target's key is its static key (once per instance) plus a linear map of its dynamic
    features, so q . key = q . static + (q W) . dynamic + q . b: computed in that order, the
    (states, n, d) keys are never built (they dominated training's time and memory)."""

    def __init__(self, cfg: PolicyConfig, with_arm_id: bool) -> None:
        super().__init__()
        d = cfg.embed_dim
        extra = RAIL_IN if cfg.arm_context == "relative" else 0
        self.ctx = nn.Sequential(nn.Linear(ARM_IN + extra + d, cfg.hidden_dim), nn.ReLU(),
                                 nn.Linear(cfg.hidden_dim, d))  # fmt: skip
        with_arm_id = with_arm_id and cfg.arm_context == "id"
        self.arm_id = nn.Embedding(cfg.max_arms, d) if with_arm_id else None
        # The relative context's counterpart of the arm id: the arm's role on the rail
        # (alone, top, bottom, between two), which every arm count has (see arm_role).
        self.role = nn.Embedding(ROLES, d) if cfg.arm_context == "relative" else None
        self.dyn = nn.Linear(DYN_IN, d)  # dynamic part of the keys
        self.key = nn.Linear(d, d, bias=False)  # static part, computed once per instance
        self.wait_key = nn.Parameter(torch.randn(d) / math.sqrt(d))
        self.clip = cfg.tanh_clip
        self.scale = 1 / math.sqrt(d)

    def query(
        self,
        emb: Tensor,
        arm_ctx: Tensor,
        free: Tensor,
        k: Tensor,
        m: int,
        groups: RowGroups | None = None,
    ) -> Tensor:
        """The query (N, d) of arms ``k`` (N,) of ``m``; ``emb`` (B, n, d) per instance,
        ``groups``: the instance of each row (None: row i is instance i)."""
        graph = _per_row(free, emb, groups) / free.sum(1, keepdim=True).clamp(min=1.0)
        q = self.ctx(torch.cat([arm_ctx, graph], 1))
        if self.arm_id is not None:
            q = q + self.arm_id(k)
        if self.role is not None:
            q = q + self.role(arm_role(k, m))
        return q

    def logits(
        self, q: Tensor, static_keys: Tensor, dyn: Tensor, groups: RowGroups | None = None
    ) -> Tensor:
        return pointer_logits(q, static_keys, dyn, self.dyn.weight, self.dyn.bias,
                              self.wait_key, self.scale, self.clip, groups)  # fmt: skip


def pointer_logits(
    q: Tensor,
    static_keys: Tensor,
    dyn: Tensor,
    w_dyn: Tensor,
    b_dyn: Tensor,
    wait_key: Tensor,
    scale: float,
    clip: float,
    groups: RowGroups | None = None,
) -> Tensor:
    """:meth:`Decoder.logits` on its weights (also what the batch-of-one fast path calls):
    clipped scores (N, n + 1) of the targets' keys ``static_keys`` (B, n, d) plus
    ``dyn`` (N, n, DYN_IN) @ ``w_dyn``.T + ``b_dyn``, and of WAIT's key."""
    u = _per_row_t(q, static_keys, groups)
    u = u + torch.bmm(dyn, (q @ w_dyn)[:, :, None])[..., 0]
    u = (u + (q @ b_dyn)[:, None]) * scale
    uw = (q @ wait_key)[:, None] * scale
    return clip * torch.tanh(torch.cat([u, uw], 1))


def masked_logits(logits: Tensor, mask: Tensor) -> Tensor:
    """``logits`` with every action ``mask`` forbids at -inf and every legal one finite: NaN
    and -inf become the lowest finite number, +inf the highest. So whatever the weights, an
    argmax or a sample over a row that has a legal action picks a legal one (the decoders
    check their picks all the same, see ``decoding.check_picks``). Finite logits are unchanged,
    bit for bit."""
    info = torch.finfo(logits.dtype)
    legal = torch.nan_to_num(logits, nan=info.min, posinf=info.max, neginf=info.min)
    return legal.masked_fill(~mask, -math.inf)


class Critic(nn.Module):
    """V(s) from the global state: pooled target and arm features."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d, h = cfg.embed_dim, cfg.hidden_dim
        self.target = nn.Sequential(nn.Linear(feat.TARGET_FEATURES, h), nn.ReLU(), nn.Linear(h, d))
        # An arm's features, then its waiting flag and whether it is the actor.
        self.arm = nn.Sequential(nn.Linear(feat.ARM_FEATURES + 2, h), nn.ReLU(), nn.Linear(h, d))
        self.head = nn.Sequential(nn.Linear(3 * d + 1, h), nn.ReLU(), nn.Linear(h, 1))

    def forward(self, state: Tensor, n: int, m: int) -> Tensor:
        s = split_state(state, n, m)
        t = self.target(s["targets"])
        free = s["targets"][..., feat.TARGET_FREE, None]
        pooled_t = (t * free).sum(1) / free.sum(1).clamp(min=1.0)
        arms = s["arms"].clone()
        busy = feat.ARM_BUSY_UNTIL
        arms[..., busy] = arms[..., busy] - s["now"]
        a = self.arm(torch.cat([arms, s["waiting"][..., None], s["actor"][..., None]], -1))
        x = torch.cat([pooled_t, a.mean(1), a.amax(1), free.sum(1) / n], 1)
        return self.head(x).squeeze(-1)


class ValueNorm(nn.Module):
    mean: Tensor  # buffers (register_buffer below)
    mean_sq: Tensor
    debias: Tensor

    """Running mean and variance of the critic's targets (MAPPO's value normalisation): the
    critic learns targets of unit scale whatever the makespans' scale, and its outputs are
    mapped back to makespan units for the advantages. Debiased exponential averages, saved
    as buffers, so a resumed run continues with the same statistics."""

    def __init__(self, beta: float = 0.99) -> None:
        super().__init__()
        self.beta = beta
        for name in ("mean", "mean_sq", "debias"):
            self.register_buffer(name, torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Fold a batch of targets into the statistics."""
        x = x.detach().to(torch.float64)
        b = self.beta
        self.mean.mul_(b).add_((1 - b) * x.mean())
        self.mean_sq.mul_(b).add_((1 - b) * x.pow(2).mean())
        self.debias.mul_(b).add_(1 - b)

    def stats(self) -> tuple[Tensor, Tensor]:
        """(mean, std); (0, 1) before the first update."""
        d = self.debias.clamp(min=1e-5)
        mean = self.mean / d
        var = (self.mean_sq / d - mean.pow(2)).clamp(min=1e-4)
        started = self.debias > 0
        return torch.where(started, mean, 0.0), torch.where(started, var.sqrt(), 1.0)

    def normalize(self, x: Tensor) -> Tensor:
        mean, std = self.stats()
        return ((x - mean) / std).to(x.dtype)

    def denormalize(self, x: Tensor) -> Tensor:
        mean, std = self.stats()
        return (x * std + mean).to(x.dtype)


class Glimpse(nn.Module):
    """Multi-head attention of one query per state over the targets, whose keys and values add
    a per-instance part (projected once per instance) and a per-state part (their status).

    The same function as attention over ``emb + status`` embeddings; split so that a batch of
    many states of few instances pays the d x d projections once per instance."""

    def __init__(self, d: int, heads: int, dyn: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(d, d, bias=False)
        self.k, self.v = nn.Linear(d, d), nn.Linear(d, d)
        self.k_dyn = nn.Linear(dyn, d, bias=False)
        self.v_dyn = nn.Linear(dyn, d, bias=False)
        self.out = nn.Linear(d, d)

    def forward(self, q: Tensor, emb: Tensor, dyn: Tensor, row: Tensor | None) -> Tensor:
        """q (N, d), emb (B, n, d) per instance, dyn (N, n, dyn) per state -> (N, d)."""
        ks, vs = self.k(emb), self.v(emb)
        if row is not None:
            ks, vs = ks[row], vs[row]
        keys, vals = ks + self.k_dyn(dyn), vs + self.v_dyn(dyn)
        N, n, d = keys.shape
        h = self.heads
        qh = self.q(q).view(N, h, 1, d // h)
        kh = keys.view(N, n, h, d // h).transpose(1, 2)
        vh = vals.view(N, n, h, d // h).transpose(1, 2)
        att = (qh @ kh.transpose(-1, -2) / math.sqrt(d // h)).softmax(-1)  # (N, h, 1, n)
        return self.out((att @ vh).reshape(N, d))


class PointerCritic(nn.Module):
    """V(s) for every arm from the global state, by attention over the targets.

    Target embeddings: the static encoding of their coordinates (an encoder of the actors'
    architecture, or the actors' own) plus their status (free, being picked, picked). Query:
    the deciding arm's embedding with the mean and max of all arms' (position, zone,
    remaining busy time, waiting flag, deciding flag), the share of free targets and the time
    already committed beyond now. Two multi-head glimpses over the targets refine it; a small
    head maps it to the value in normalised units."""

    def __init__(self, cfg: PolicyConfig, own_encoder: bool) -> None:
        super().__init__()
        d, h = cfg.embed_dim, cfg.hidden_dim
        self.encoder = Encoder(cfg) if own_encoder else None
        self.arm = nn.Sequential(nn.Linear(feat.ARM_FEATURES + 2, h), nn.ReLU(), nn.Linear(h, d))
        self.query = nn.Sequential(nn.Linear(3 * d + 2, h), nn.ReLU(), nn.Linear(h, d))
        status = feat.width(feat.TARGET_STATUS)
        self.glimpses = nn.ModuleList(Glimpse(d, cfg.n_heads, status) for _ in range(2))
        self.head = nn.Sequential(nn.Linear(2 * d, h), nn.ReLU(), nn.Linear(h, 1))
        self.norm = ValueNorm()

    def forward(
        self, state: Tensor, n: int, m: int, emb: Tensor, row: Tensor | None = None
    ) -> Tensor:
        """Normalised values (N,) of states (N, S). ``emb`` (B, n, d): the static embeddings
        of the instances; ``row[i]``: the instance of state i (None: the same index)."""
        s = split_state(state, n, m)
        status = s["targets"][..., feat.TARGET_STATUS]
        arms = s["arms"].clone()
        busy = feat.ARM_BUSY_UNTIL
        arms[..., busy] = arms[..., busy] - s["now"]
        a = self.arm(torch.cat([arms, s["waiting"][..., None], s["actor"][..., None]], -1))
        actor = torch.einsum("bm,bmd->bd", s["actor"], a)
        free = s["targets"][..., feat.TARGET_FREE].mean(1, keepdim=True)
        ahead = arms[..., busy].amax(1, keepdim=True)  # committed time beyond now
        q = self.query(torch.cat([actor, a.mean(1), a.amax(1), free, ahead], 1))
        for glimpse in self.glimpses:
            q = q + glimpse(q, emb, status, row)
        return self.head(torch.cat([q, actor], 1)).squeeze(-1)


@dataclass
class Encoded:
    """Per-instance encodings: embeddings (B, n, d) and each decoder's static keys."""

    emb: Tensor
    keys: list[Tensor]

    def detached(self) -> Encoded:
        """The same encodings without their graph (for decoding under no_grad)."""
        return Encoded(self.emb.detach(), [k.detach() for k in self.keys])

    def rows(self, row: Tensor | None) -> Encoded:
        """The encodings of the instances ``row`` (one per input row); None: as they are."""
        if row is None:
            return self
        return Encoded(self.emb[row], [k[row] for k in self.keys])


class HarvestPolicy(nn.Module):
    critic: nn.Module
    thesis: thesis.ThesisDecoder | None
    wait_head: nn.Linear | None

    """Actor(s) and critic of either formulation; see the module docstring."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.thesis = None  # the thesis's GRU decoder (policies/thesis.py) when decoder == gru
        if cfg.decoder == "gru":
            self.thesis, self.critic = thesis.ThesisDecoder(cfg), thesis.ThesisCritic(cfg)
            self.decoders, self.wait_head = nn.ModuleList(), None
            return
        form = formulation_of(cfg)
        shared = form.one_decoder(cfg)
        n_dec = 1 if shared else cfg.n_arms
        self.decoders = nn.ModuleList(Decoder(cfg, with_arm_id=shared) for _ in range(n_dec))
        if cfg.critic == "pooled":
            self.critic = Critic(cfg)
        else:
            self.critic = PointerCritic(cfg, own_encoder=cfg.critic == "pointer")
        self.wait_head = nn.Linear(cfg.embed_dim, 1) if form.wait_head else None

    @property
    def decoder_list(self) -> list[Decoder]:
        """The decoders, typed (a ModuleList's items are plain Modules to a type checker)."""
        return cast("list[Decoder]", list(self.decoders))

    def encode(self, xyz: Tensor) -> Encoded:
        """Static target embeddings and keys; compute once per episode (per instance)."""
        emb = self.encoder(xyz)
        if self.thesis is not None:
            return Encoded(emb, self.thesis.encode(emb, xyz))
        return Encoded(emb, [dec.key(emb) for dec in self.decoder_list])

    def actor_logits(
        self, enc: Encoded, obs: Tensor, mask: Tensor, row: Tensor | None = None
    ) -> Tensor:
        """Multi-agent: logits (B, n + 1) of the arm whose observation ``obs`` (B, D) is.

        ``row[i]``: which encoded instance input i belongs to (None: the same index)."""
        B = obs.shape[0]
        n = enc.emb.shape[1]
        m = self._arms_in(obs.shape[-1], n)
        o = split_observation(obs, n, m)
        k = o["me"].argmax(-1)
        if len(self.decoders) > 1 and m != len(self.decoders):
            raise ValueError(
                f"this policy has {len(self.decoders)} per-arm decoders; the observation is "
                f"of {m} arms (train with share_decoders to serve any arm count)"
            )
        out = torch.empty(B, n + 1, dtype=enc.emb.dtype, device=enc.emb.device)
        r = torch.arange(B, device=obs.device) if row is None else row
        relative = self.cfg.arm_context == "relative"
        for j, dec in enumerate(self.decoder_list):  # m is small; each row uses its own
            sel = (k == j).nonzero().squeeze(1) if len(self.decoders) > 1 else None
            oj = o if sel is None else {key: v[sel] for key, v in o.items()}
            kj, rj = (k, r) if sel is None else (k[sel], r[sel])
            groups = None if row is None else RowGroups(rj, enc.emb.shape[0])
            arm_ctx = _arm_context(oj["arms"], kj, oj["now"][:, 0], oj["margin"][:, 0])
            if relative:
                arm_ctx = torch.cat([arm_ctx, rail_context(oj["arms"], oj["targets"], kj)], 1)
            me = oj["arms"][torch.arange(len(kj)), kj, feat.ARM_XYZ]
            mj = mask if sel is None else mask[sel]
            dyn = _dynamic(oj["targets"], me, mj[:, :n])
            if groups is None and sel is not None:  # one state per instance: its rows
                emb, keys = enc.emb[rj], enc.keys[j][rj]
            else:
                emb, keys = enc.emb, enc.keys[j]
            q = dec.query(emb, arm_ctx, oj["targets"][..., feat.TARGET_FREE], kj, m, groups)
            lj = dec.logits(q, keys, dyn, groups)
            if sel is None:
                out = lj
            else:
                out[sel] = lj
        return masked_logits(out, mask)

    def single_logits(
        self,
        enc: Encoded,
        state: Tensor,
        mask: Tensor,
        row: Tensor | None = None,
        carry: Carry | None = None,
    ) -> Tensor:
        """Single policy: logits (B, m * n + 1) over (arm, target) pairs and WAIT.

        ``carry``: the GRU decoder's recurrent state (see :meth:`initial_carry`); the pointer
        decoder has none (None)."""
        enc = enc.rows(row)
        if self.thesis is not None:
            if carry is None:
                raise ValueError("a gru-decoder policy needs its carry (initial_carry, advance)")
            return masked_logits(self.thesis.logits(enc, self.encoder.embed, state, mask, carry),
                                 mask)  # fmt: skip
        emb, keys = enc.emb, enc.keys[0]
        B, n, _ = emb.shape
        m = (mask.shape[-1] - 1) // n
        s = split_state(state, n, m)
        dec = self.decoder_list[0]
        free = s["targets"][..., feat.TARGET_FREE]
        pair = mask[:, : m * n].view(B, m, n)
        out, qs = [], []
        for k in range(m):
            kk = torch.full((B,), k, dtype=torch.long, device=emb.device)
            arm_ctx = _arm_context(s["arms"], kk, s["now"][:, 0], s["margin"][:, 0])
            if self.cfg.arm_context == "relative":
                arm_ctx = torch.cat([arm_ctx, rail_context(s["arms"], s["targets"], kk)], 1)
            q = dec.query(emb, arm_ctx, free, kk, m)
            dyn = _dynamic(s["targets"], s["arms"][:, k, feat.ARM_XYZ], pair[:, k])
            out.append(dec.logits(q, keys, dyn)[:, :n])
            qs.append(q)
        assert self.wait_head is not None  # the single formulation has one
        wait = dec.clip * torch.tanh(self.wait_head(torch.stack(qs, 1).mean(1)))
        return masked_logits(torch.cat(out + [wait], 1), mask)

    @property
    def value_norm(self) -> ValueNorm | None:
        """The critic's target normaliser (None for the pooled and the thesis's critics, which
        predict in makespan units)."""
        return getattr(self.critic, "norm", None)

    def critic_embeddings(self, xyz: Tensor, enc: Encoded | None = None) -> Tensor | None:
        """The static target embeddings (B, n, d) the critic attends over, once per instance;
        ``enc``: the actors' encoding, reused when the critic shares their encoder."""
        if not isinstance(self.critic, PointerCritic):
            return None  # the pooled and the thesis's critics read the state alone
        if self.critic.encoder is not None:
            return self.critic.encoder(xyz)
        return (enc if enc is not None else self.encode(xyz)).emb

    def critic_output(
        self, state: Tensor, n: int, m: int, emb: Tensor | None = None, row: Tensor | None = None
    ) -> Tensor:
        """The critic's raw output (B,): normalised units for a pointer critic. ``emb``: from
        :meth:`critic_embeddings` (computed from the state's coordinates when None);
        ``row[i]``: which instance of ``emb`` state i belongs to (None: the same index)."""
        if not isinstance(self.critic, PointerCritic):
            return self.critic(state, n, m)
        if emb is None:
            xyz = split_state(state, n, m)["targets"][..., feat.TARGET_XYZ]
            emb = self.critic_embeddings(xyz)
        return self.critic(state, n, m, emb, row)

    def value(
        self, state: Tensor, n: int, m: int, emb: Tensor | None = None, row: Tensor | None = None
    ) -> Tensor:
        """V(s) (B,) in makespan units (minus the expected growth of the makespan)."""
        out = self.critic_output(state, n, m, emb, row)
        norm = self.value_norm
        return out if norm is None else norm.denormalize(out)

    def initial_carry(self, enc: Encoded) -> Carry | None:
        """The decoder's recurrent state before an episode's first decision (one per encoded
        instance); None for the pointer decoder, which has no recurrence."""
        return None if self.thesis is None else self.thesis.initial_carry(enc)

    def advance(self, enc: Encoded, carry: Carry | None, action: Tensor, m: int) -> Carry | None:
        """The carry after ``action`` (B,) of m arms was taken from ``carry`` (None stays None)."""
        if carry is None or self.thesis is None:
            return None
        return self.thesis.advance(enc, carry, action, m)

    @staticmethod
    def _arms_in(obs_dim: int, n: int) -> int:
        return feat.arms_in_observation(obs_dim, n)


@dataclass(frozen=True)
class Formulation:
    """What differs between the two formulations (see the module docstring), chosen once from
    a config's ``formulation`` by :func:`formulation_of`."""

    name: str
    #: One decoder queried for every arm, whatever ``share_decoders`` says (the single policy).
    always_one_decoder: bool
    #: A learned logit for waiting (the single policy's wait head).
    wait_head: bool
    #: The network's logits of a batch of recorded decisions: (policy, enc, inputs, mask, row,
    #: carry) -> (B, actions); ``inputs`` is an arm's observation (multi) or the state (single).
    logits: Callable[..., Tensor]

    def one_decoder(self, cfg: Architecture) -> bool:
        """One decoder serves every arm (an arm-id or relative context tells them apart)."""
        return self.always_one_decoder or cfg.share_decoders


FORMULATIONS = {
    "multi": Formulation(
        "multi", False, False,
        lambda policy, enc, inputs, mask, row, carry=None: policy.actor_logits(
            enc, inputs, mask, row
        ),
    ),
    "single": Formulation(
        "single", True, True,
        lambda policy, enc, inputs, mask, row, carry=None: policy.single_logits(
            enc, inputs, mask, row, carry=carry
        ),
    ),
}  # fmt: skip


def formulation_of(cfg: Architecture) -> Formulation:
    """The :class:`Formulation` a config names."""
    return FORMULATIONS[cfg.formulation]


def widen_to_relative(weights: dict[str, Tensor], trained_arms: int) -> dict[str, Tensor]:
    """Weights of an ``arm_context="id"`` shared-decoder policy trained on ``trained_arms`` arms
    for the same policy with ``"relative"``: each role embedding starts as the arm id that had
    the role (bottom: arm 0, top: the last arm, between: the mean of the middle ones, alone:
    arm 0), the rail features' input weights at 0. A warm start for ``train --init``."""
    out = {}
    m = max(trained_arms, 1)
    for k, v in weights.items():
        if k.startswith("decoders.") and k.endswith(".arm_id.weight"):
            middle = v[1 : m - 1].mean(0) if m > 2 else v[: min(m, 2)].mean(0)
            out[k.replace(".arm_id.", ".role.")] = torch.stack([v[0], v[m - 1], v[0], middle])
            continue
        if k.startswith("decoders.") and k.endswith(".ctx.0.weight"):
            zeros = v.new_zeros(v.shape[0], RAIL_IN)
            v = torch.cat([v[:, :ARM_IN], zeros, v[:, ARM_IN:]], 1)
        out[k] = v
    return out


def upgrade_policy(blob: dict, path: object = "policy") -> dict:
    """A layout-1 policy file's content (before the margin feature, marl_harvest/sim/features.py)
    as layout 2: the margin's input weight of every decoder's context starts at zero, so the
    upgraded policy decides exactly as before and can be fine-tuned over margins. Other layouts
    raise HarvestError."""
    layout = blob.get("observation_layout", 1)
    if layout == feat.OBSERVATION_LAYOUT_VERSION:
        return blob
    if layout != 1:
        raise HarvestError(f"{path}: observation layout {layout!r:.40}: only layout 1 upgrades")
    weights = {}
    for k, v in blob["state_dict"].items():
        if (
            k.startswith("decoders.")
            and k.endswith(".ctx.0.weight")
            and isinstance(v, Tensor)
            and v.dim() == 2
        ):
            at = _ARM_IN_LAYOUT_1
            v = torch.cat([v[:, :at], v.new_zeros(v.shape[0], 1), v[:, at:]], 1)
        weights[k] = v
    out: dict[str, Any] = {**blob, "state_dict": weights}
    out["observation_layout"] = feat.OBSERVATION_LAYOUT_VERSION
    return out


def save_policy(path, policy: HarvestPolicy, extra: dict | None = None) -> None:
    """Weights and config in one small file, loadable with ``torch.load(weights_only=True)``.

    The file records the observation layout the weights were trained on (see ``load_policy``).
    """
    from marl_harvest.atomic import atomic_torch_save

    blob: dict[str, Any] = {"config": asdict(policy.cfg), "state_dict": policy.state_dict(),
                            "extra": extra or {}}  # fmt: skip
    blob["observation_layout"] = feat.OBSERVATION_LAYOUT_VERSION
    atomic_torch_save(path, blob)


def load_policy(path, map_location: str = "cpu", upgrade: bool = False) -> HarvestPolicy:
    """A policy file's model, in eval mode; a file that does not fit raises one-line HarvestError.

    One schema, checked by content: the config field by field (types, and the documented
    ranges of :data:`SIZE_LIMITS` and ``tanh_clip``) before any module is built, then every
    weight against the config's model (:func:`check_weights`: names, shapes,
    dense floating-point CPU tensors, finite), so a hostile file cannot allocate a huge model,
    end in a traceback, or load weights that decode to NaN. The checked model then moves to
    ``map_location``. ``upgrade``: accept a layout-1 file (:func:`upgrade_policy`), as
    ``train --init`` and ``upgrade-policy`` do; elsewhere it is refused, naming the fix."""
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)  # checked there
    except FileNotFoundError:
        raise HarvestError(f"{path}: policy file not found") from None
    except Exception as e:  # noqa: BLE001 (any unpickling failure is a bad file)
        raise HarvestError(f"{path}: not a policy file ({_first_line(e)})") from None
    if not isinstance(blob, dict) or "config" not in blob or "state_dict" not in blob:
        raise HarvestError(f"{path}: not a policy file (needs 'config' and 'state_dict')")
    layout = blob.get("observation_layout", 1)  # files from before the version was saved: 1
    if isinstance(layout, bool) or not isinstance(layout, int):
        raise HarvestError(
            f"{path}: key 'observation_layout': expected an int, got observation layout "
            f"{layout!r:.60} ({type(layout).__name__}); this code has layout "
            f"{feat.OBSERVATION_LAYOUT_VERSION}"
        )
    if layout == 1 and upgrade:
        blob = upgrade_policy(blob, path)
    elif layout == 1:
        raise HarvestError(
            f"{path}: made before the margin feature (observation layout 1, this code has "
            f"{feat.OBSERVATION_LAYOUT_VERSION}), so it cannot see the margin: upgrade it with "
            f"'marl-harvest upgrade-policy {path}' (the same decisions, margin weights at zero) "
            "or retrain it"
        )
    elif layout != feat.OBSERVATION_LAYOUT_VERSION:
        raise HarvestError(
            f"{path}: trained on observation layout {layout!r}, this code has layout "
            f"{feat.OBSERVATION_LAYOUT_VERSION} (see marl_harvest/sim/features.py): retrain it"
        )
    cfg = _config_from_file(path, blob["config"])
    # Its sizes are bounded, so the model itself is small and quick to build (a model on the
    # meta device would cost seconds: its first use in a process imports torch's references).
    policy = HarvestPolicy(cfg)
    weights = check_weights(f"{path}: key 'state_dict'", blob["state_dict"], policy.state_dict())
    try:
        policy.load_state_dict(weights)
    except (RuntimeError, TypeError) as e:  # kept for safety: check_weights refuses these
        raise HarvestError(f"{path}: its weights do not load ({_first_line(e)})") from None
    policy.eval()
    return policy if torch.device(map_location).type == "cpu" else policy.to(map_location)


def check_weights(where: str, weights: object, expected: dict[str, Tensor]) -> dict[str, Tensor]:
    """``weights`` (a file's state dict) checked by content against ``expected`` (a model's
    state dict, on any device: only names, shapes and dtypes are read): the same names, each
    a dense strided CPU tensor (not sparse, meta or quantized) of exactly the expected shape,
    floating-point where a float belongs (any float dtype: it is cast as it loads) and of the
    same dtype otherwise, and finite once cast. Returns the weights cast to the expected
    dtypes; HarvestError naming ``where`` and the key otherwise."""
    if not isinstance(weights, dict) or not all(isinstance(k, str) for k in weights):
        raise HarvestError(f"{where}: expected a mapping of names to tensors")
    missing = sorted(set(expected) - set(weights))
    extra = sorted(set(weights) - set(expected))
    if missing or extra:
        which = f"missing {missing[0]!r}" if missing else f"unexpected {extra[0][:60]!r}"
        raise HarvestError(f"{where}: the weights do not fit the config ({which}; "
                           f"{len(missing)} missing, {len(extra)} unexpected)")  # fmt: skip
    out = {}
    for k, want in expected.items():
        v = weights[k]
        head = f"{where}: weight {k!r}"
        if not isinstance(v, Tensor):
            raise HarvestError(f"{head}: expected a tensor, got {type(v).__name__}")
        if v.layout != torch.strided:
            raise HarvestError(f"{head}: a sparse tensor ({v.layout}); expected a dense one")
        if v.is_quantized:
            raise HarvestError(f"{head}: a quantized tensor ({v.dtype}); expected floats")
        if v.device.type != "cpu":
            raise HarvestError(f"{head}: a tensor on the {v.device.type} device; expected one "
                               "with its values (on the CPU)")  # fmt: skip
        if tuple(v.shape) != tuple(want.shape):
            raise HarvestError(
                f"{head} has shape {list(v.shape)}, its config needs {list(want.shape)}"
            )
        if want.is_floating_point() != v.is_floating_point() or (
            not want.is_floating_point() and v.dtype != want.dtype
        ):
            raise HarvestError(f"{head}: dtype {str(v.dtype).removeprefix('torch.')}, expected "
                               f"{str(want.dtype).removeprefix('torch.')}")  # fmt: skip
        v = v.detach().to(want.dtype)
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise HarvestError(f"{head} holds NaN or infinity (as {want.dtype})")
        out[k] = v
    return out


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    if text and text[0].startswith("Weights only load failed"):  # torch's advice is unsafe here
        return "not a torch file of plain tensors and values; nothing in it was run"
    return text[0][:200] if text else type(e).__name__


def _config_from_file(path, raw) -> PolicyConfig:
    """PolicyConfig from a file's dict: unknown keys, wrong types and bad values refused, the
    sizes within :data:`SIZE_LIMITS` (checked before anything is built)."""
    from dataclasses import fields

    if not isinstance(raw, dict):
        raise HarvestError(f"{path}: key 'config': expected a mapping, got {type(raw).__name__}")
    hints = get_type_hints(PolicyConfig)
    kinds = {f.name: hints[f.name] for f in fields(PolicyConfig)}
    for key, value in raw.items():
        if key not in kinds:
            raise HarvestError(f"{path}: config key {str(key)[:40]!r}: unknown (allowed: "
                               f"{', '.join(kinds)})")  # fmt: skip
        kind = kinds[key]
        if get_origin(kind) is Literal:  # a choice: a string, one of them
            if choice_problem(value, kind):
                alts = " or ".join(map(repr, get_args(kind)))
                raise HarvestError(f"{path}: config: {key} must be {alts}, got {value!r:.40}")
            continue
        ok = {
            str: isinstance(value, str),
            bool: isinstance(value, bool),
            int: isinstance(value, int) and not isinstance(value, bool),
            float: isinstance(value, int | float) and not isinstance(value, bool),
        }.get(kind, False)
        if not ok:
            name = getattr(kind, "__name__", str(kind))
            raise HarvestError(f"{path}: config key {key!r}: expected {name}, got {value!r:.40}")
        problem = size_problem(key, value) if key in (*SIZE_LIMITS, "tanh_clip") else None
        if problem:
            raise HarvestError(f"{path}: config key {key!r}: {problem}")
    raw = {"critic": "pooled", **raw}  # files from before the pointer critic have the pooled one
    try:
        return PolicyConfig(**raw)
    except ValueError as e:  # PolicyConfig's own checks (formulation, encoder, heads)
        raise HarvestError(f"{path}: config: {e}") from None
