"""The thesis's own network: Nazari et al.'s (2018) pointer network with a GRU decoder.

``Architecture(decoder="gru", encoder="nazari", formulation="single")``: the thesis's section
5.2 and Figure 4 (an adaptation of Matthew Veres's ``drl4vrp``), over the project's action
space, (arm, target) pairs and WAIT, masked by ``HarvestSim.pair_mask()``.

* **Embedding** e_i = W_e x_i + b of each target's coordinates (the 1-d convolution with
  kernel 1 of the thesis: the project's ``Encoder`` with ``encoder="nazari"``). The arms'
  current positions go through the same layer (the thesis embeds the m homes and the n
  targets with one layer, its e_1 .. e_{m+n}).
* **GRU decoder**, one layer of width ``hidden_dim`` (= ``embed_dim``). Its initial hidden
  state is the mean of the target embeddings (thesis: "we use the embeddings as the initial
  hidden state"; one vector must stand for the set, and the mean keeps the order invariance).
  Its input at each decision is, as in Nazari et al. and drl4vrp, the previously chosen
  target's coordinates through the decoder's own 1-d convolution (drl4vrp's ``decoder``);
  a learned start vector at the first decision and after a WAIT. *The thesis is silent on
  the decoder input; this follows Nazari et al.*
* **Attention** (Nazari et al.'s): a_i = softmax_i(v_a . tanh(W_a [e_i ; h_t])) over the n
  targets (unmasked, as theirs), context c_t = sum_i a_i e_i.
* **Pointer** over the pairs: u_{k,i} = v_p . tanh(W_p [e_i ; c_t ; g_k]) where g_k is arm
  k's embedding; WAIT is pointed at like a target, with a learned embedding in place of e_i
  and the arms' mean embedding in place of g_k. No tanh clipping (Nazari et al. use none).
  *The thesis is silent on how the arm enters and on WAIT (its arms never wait); this
  extends Nazari's pointer by the arm's embedding, the one change the pair action needs.*
* **Critic** (Nazari et al.'s): its own 1-d convolution embedding of the free targets and
  the arms, an attention-weighted sum of them (weights softmax_j(v_c . tanh(W_c e_j))), then
  two dense layers to V(s). The fraction of targets still free joins the sum (a weighted mean
  cannot count them).

**Weights** (embed = hidden = 128, as Table 4): the thesis's 165,888 are exactly drl4vrp's
actor without its dynamic features: the embedding (512), the decoder-input convolution
(512), the GRU (99,072), the attention's v_a and W_a (128 + 32,768) and the pointer's v_p
and the target and context columns of W_p (128 + 32,768). The pairs add W_p's arm columns
(16,384), the start vector (128) and the WAIT embedding (128): the actor has 182,528. The
critic has 50,305 (its embedding 512, attention 16,512, dense layers 16,640 + 16,512 + 129).
``weight_counts`` computes these.

**Recurrence.** The hidden state depends on the decisions taken, so decoding carries a
:class:`Carry` (the hidden state before a decision and the previous target) from step to
step: ``HarvestPolicy.initial_carry``, ``single_logits(..., carry=)`` and ``advance``. For
learning, the trajectory records each decision's carry and the loss re-evaluates one GRU
step from the stored hidden state, with gradients through that step only (truncated
backpropagation through time of one step). With A2C's one gradient step per update the
weights are the rollout's, so the re-evaluated logits are the rollout's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (torch's own spelling)

from marl_harvest.sim import features as feat
from marl_harvest.sim import split_state

Tensor = torch.Tensor

#: The thesis's weight count (its section 7.3), next to ``weight_counts(...)["thesis_core"]``.
THESIS_WEIGHTS = 165_888


def check_config(cfg: Any) -> None:
    """ValueError (one line) for a ``PolicyConfig`` the GRU decoder cannot have."""
    if cfg.formulation != "single":
        raise ValueError("decoder 'gru' is the thesis's single policy: needs formulation 'single'")
    if cfg.encoder != "nazari":
        raise ValueError("decoder 'gru' embeds with the thesis's 1-d convolution: needs encoder "
                         "'nazari'")  # fmt: skip
    if cfg.hidden_dim != cfg.embed_dim:
        raise ValueError("decoder 'gru' starts its hidden state from the embeddings: needs "
                         "hidden_dim == embed_dim")  # fmt: skip


@dataclass
class Carry:
    """The GRU decoder's state before a decision, one row per episode."""

    hidden: Tensor  # (B, H): the GRU's hidden state before this decision
    prev: Tensor  # (B,) long: the target chosen last (its input to the GRU); -1: the start vector

    def rows(self, row: Tensor | None) -> Carry:
        return self if row is None else Carry(self.hidden[row], self.prev[row])


def _uniform(d: int) -> nn.Parameter:
    return nn.Parameter(torch.empty(d).uniform_(-1 / math.sqrt(d), 1 / math.sqrt(d)))


class ThesisDecoder(nn.Module):
    """GRU decoder, Nazari's attention and the pair pointer (see the module docstring).

    It works on the ``Encoded`` of ``HarvestPolicy.encode``: the target embeddings ``emb``
    (B, n, d) and the static ``keys`` that :meth:`encode` makes."""

    def __init__(self, cfg: Any) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.d = d
        self.dec_embed = nn.Linear(feat.width(feat.TARGET_XYZ), d)  # drl4vrp's `decoder` conv
        self.start = _uniform(d)
        self.gru = nn.GRUCell(d, d)
        self.att_v, self.att_w = _uniform(d), nn.Linear(2 * d, d, bias=False)  # [e_i ; h_t]
        self.ptr_v, self.ptr_w = _uniform(d), nn.Linear(3 * d, d, bias=False)  # [e_i ; c_t ; g_k]
        self.wait = _uniform(d)  # WAIT's embedding, in place of a target's e_i

    def encode(self, emb: Tensor, xyz: Tensor) -> list[Tensor]:
        """The static parts, once per instance: W_a e_i, W_p e_i and the decoder inputs."""
        d = self.d
        att_keys = F.linear(emb, self.att_w.weight[:, :d])
        ptr_keys = F.linear(emb, self.ptr_w.weight[:, :d])
        return [att_keys, ptr_keys, self.dec_embed(xyz)]

    def initial_carry(self, enc: Any) -> Carry:
        B = enc.emb.shape[0]
        prev = torch.full((B,), -1, dtype=torch.long, device=enc.emb.device)
        return Carry(enc.emb.mean(1), prev)

    def _step(self, enc: Any, carry: Carry) -> Tensor:
        """h_t: one GRU step from the carry (the input: the previous target, or the start)."""
        dec_in = enc.keys[2]
        B = dec_in.shape[0]
        prev = carry.prev
        picked = dec_in[torch.arange(B, device=prev.device), prev.clamp(min=0)]
        x = torch.where((prev >= 0)[:, None], picked, self.start.expand(B, -1))
        return self.gru(x, carry.hidden)

    def logits(
        self, enc: Any, embed: nn.Module, state: Tensor, mask: Tensor, carry: Carry
    ) -> Tensor:
        """Logits (B, m * n + 1) over (arm, target) pairs and WAIT; illegal ones -inf."""
        emb = enc.emb
        att_keys, ptr_keys, _ = enc.keys
        B, n, d = emb.shape
        m = (mask.shape[-1] - 1) // n
        h = self._step(enc, carry)
        # Attention over the targets: a_i = softmax(v_a . tanh(W_a [e_i ; h_t])).
        ah = F.linear(h, self.att_w.weight[:, d:])
        a = (torch.tanh(att_keys + ah[:, None, :]) @ self.att_v).softmax(1)  # (B, n)
        ctx = torch.bmm(a[:, None, :], emb)[:, 0]  # c_t (B, d)
        # Pointer over the pairs: v_p . tanh(W_p [e_i ; c_t ; g_k]).
        arms = embed(split_state(state, n, m)["arms"][..., feat.ARM_XYZ])  # (B, m, d)
        wc, wg = self.ptr_w.weight[:, d : 2 * d], self.ptr_w.weight[:, 2 * d :]
        pc, pg = F.linear(ctx, wc), F.linear(arms, wg)  # (B, d), (B, m, d)
        q = pc[:, None, None, :] + pg[:, :, None, :]  # (B, m, 1, d)
        u = torch.tanh(ptr_keys[:, None, :, :] + q) @ self.ptr_v  # (B, m, n)
        wait_key = F.linear(self.wait, self.ptr_w.weight[:, :d])
        uw = torch.tanh(wait_key + pc + pg.mean(1)) @ self.ptr_v  # (B,)
        out = torch.cat([u.reshape(B, m * n), uw[:, None]], 1)
        return out.masked_fill(~mask, -math.inf)

    def advance(self, enc: Any, carry: Carry, action: Tensor, m: int) -> Carry:
        """The carry after ``action``: h_t (recomputed, the same operation on the same
        inputs) and the chosen target (-1 after WAIT: the start vector is the next input)."""
        n = enc.emb.shape[1]
        h = self._step(enc, carry)
        action = action.to(carry.prev.device)
        prev = torch.where(action < m * n, action % n, torch.full_like(action, -1))
        return Carry(h, prev)


class ThesisCritic(nn.Module):
    """Nazari et al.'s critic: attention-weighted sum of embeddings, two dense layers: V(s)."""

    def __init__(self, cfg: Any) -> None:
        super().__init__()
        d, h = cfg.embed_dim, cfg.hidden_dim
        self.embed = nn.Linear(feat.width(feat.TARGET_XYZ), d)
        self.att_v, self.att_w = _uniform(h), nn.Linear(d, h, bias=False)
        self.head = nn.Sequential(nn.Linear(d + 1, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                                  nn.Linear(h, 1))  # fmt: skip

    def forward(self, state: Tensor, n: int, m: int) -> Tensor:
        s = split_state(state, n, m)
        free = s["targets"][..., feat.TARGET_FREE]  # (B, n)
        xyz = torch.cat([s["targets"][..., feat.TARGET_XYZ], s["arms"][..., feat.ARM_XYZ]], 1)
        e = self.embed(xyz)  # (B, n + m, d)
        keep = torch.cat([free > 0.5, torch.ones_like(free[:, :m], dtype=torch.bool)], 1)
        w = (torch.tanh(self.att_w(e)) @ self.att_v).masked_fill(~keep, -math.inf).softmax(1)
        pooled = torch.bmm(w[:, None, :], e)[:, 0]
        x = torch.cat([pooled, free.sum(1, keepdim=True) / n], 1)
        return self.head(x).squeeze(-1)


def weight_counts(policy: Any) -> dict[str, int]:
    """Weights of a gru-decoder ``HarvestPolicy``: all, the actor, the critic, and the
    thesis-comparable core (the actor less what the pair action adds: W_p's arm columns, the
    start vector and the WAIT embedding), which is 165,888 at Table 4's sizes."""
    th = policy.thesis
    actor = sum(p.numel() for p in policy.encoder.parameters())
    actor += sum(p.numel() for p in th.parameters())
    critic = sum(p.numel() for p in policy.critic.parameters())
    pair_extra = th.ptr_w.weight[:, 2 * th.d :].numel() + th.start.numel() + th.wait.numel()
    total = sum(p.numel() for p in policy.parameters())
    return {"total": total, "actor": actor, "critic": critic, "thesis_core": actor - pair_extra}
